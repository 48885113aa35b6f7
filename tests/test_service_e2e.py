"""The service end to end, with the real pipeline: ``pointmill serve`` as a subprocess (uvicorn
on a free loopback port, a LocalCluster of 2 worker processes), driven over HTTP by the
Python client. One small synthetic scene (120 m x 120 m, 9 LAZ files) cut into 36 chunks of
20 m; its reference mosaic is made once by ``pointmill run`` on the same spec.

Covers: submit and finish (mosaic == ``pointmill run``), SIGKILL halfway and resume (done
chunks not recomputed, mosaic == clean run), cancel, partial failure on a file corrupted
after the scan, auth, validation, and a scheduled rescan + incremental job.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pointmill.service.auth import hash_token
from pointmill.service.client import Client, Forbidden, SpecRejected, Unauthorized

pytestmark = pytest.mark.cluster

TOKEN = "pm_e2e_submit_and_read_0123456789abcdefghijk"
READER = "pm_e2e_read_only_0123456789abcdefghijklmnop"
LAYERS = ("dsm", "dtm", "chm")
X0, Y0 = 500000.0, 5700000.0
AREA = [X0, Y0, X0 + 120.0, Y0 + 120.0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def job_spec(catalog, output, **kw) -> dict:
    d = {"catalog": str(catalog), "output": str(output), "crs": "EPSG:25832", "area": AREA, "tile": 20.0,
         "cell": 1.0, "buffer": 10.0,
         "allow_seams": True}
    d.update(kw)
    return d


def mosaic(path) -> dict[str, np.ndarray]:
    import zarr

    g = zarr.open_group(str(path), mode="r")
    return {k: np.asarray(g[k][...]) for k in LAYERS}


def tile_of(layout_tiles, key, arr):
    """The cells of chunk ``key`` ("t_TI_TJ") in a mosaic array."""
    ti0, tj0, ti1, tj1 = layout_tiles
    _, ti, tj = key.split("_")
    n = 20
    r0, c0 = (tj1 - int(tj)) * n, (int(ti) - ti0) * n
    return arr[r0:r0 + n, c0:c0 + n]


class Server:
    """``pointmill serve`` in its own session; joins ``scheduler``, or starts its own LocalCluster."""

    def __init__(self, root: Path, store: Path, *, scheduler: str | None = None, schedules: str = "",
                 roots: Path | None = None):
        self.port = free_port()
        self.root = root
        cfg = root / f"service-{self.port}.toml"
        cfg.write_text(f"""
store = "{store}"
host = "127.0.0.1"
port = {self.port}
input_roots = ["{roots or root}"]
output_roots = ["{roots or root}"]
n_workers = 2
{f'scheduler = "{scheduler}"' if scheduler else ""}
max_in_flight = 2
retry_delay = 0.2
poll_interval = 0.2
log_level = "warning"

[[tokens]]
name = "e2e"
hash = "{hash_token(TOKEN)}"
scopes = ["read", "submit"]

[[tokens]]
name = "reader"
hash = "{hash_token(READER)}"
scopes = ["read"]
{schedules}
""")
        self.log = open(root / f"server-{self.port}.log", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "pointmill.service.cli", "serve", "--config", str(cfg)],
                                     stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True, cwd=root)
        self.url = f"http://127.0.0.1:{self.port}"
        self.client = Client(self.url, TOKEN, timeout=30)
        deadline = time.monotonic() + 90
        while True:
            try:
                if self.client.health()["status"] == "ok":
                    break
            except Exception:  # noqa: BLE001 - not up yet
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"server did not start:\n{(root / f'server-{self.port}.log').read_text()}")
            time.sleep(0.2)

    def kill(self):
        """SIGKILL the service and, with it, every process of its session (its Dask workers)."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(30)
        self.client.close()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                pass
        self.kill()
        self.log.close()


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 worker processes shared by the module (its workers warm up once)."""
    from distributed import Client as DaskClient

    from pointmill.service.cluster import make_local_cluster

    c = make_local_cluster(2)
    dc = DaskClient(c)
    yield c.scheduler_address, dc
    dc.close()
    c.close()


@pytest.fixture(scope="module")
def scene(tmp_path_factory, cluster):
    """The scene, its catalogue and the reference mosaic made by ``pointmill run``."""
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.testing.synthetic import write_scene

    root = tmp_path_factory.mktemp("e2e")
    write_scene(root / "laz", seed=3, bounds=tuple(AREA), density=6, tile=40)
    with Catalog(root / "cat.sqlite") as c:
        scan(c, [root / "laz"])
    spec = job_spec(root / "cat.sqlite", root / "reference.zarr")
    job = root / "reference.toml"
    job.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in spec.items()) + "\n")
    r = subprocess.run([sys.executable, "-m", "pointmill.service.cli", "run", str(job), "--scheduler", cluster[0], "--quiet"],
                       capture_output=True, text=True, timeout=300, cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    ref = mosaic(root / "reference.zarr")
    assert all(np.isfinite(ref[k]).mean() > 0.99 for k in LAYERS)
    return root, ref


@pytest.fixture(scope="module")
def server(scene, cluster):
    root, _ = scene
    s = Server(root, root / "service.sqlite", scheduler=cluster[0])
    yield s
    s.stop()


def wait_until(fn, timeout=120, poll=0.05):
    deadline = time.monotonic() + timeout
    while True:
        v = fn()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError("condition not reached")
        time.sleep(poll)


def test_submit_and_finish_equals_pointmill_run(scene, server, cluster):
    root, ref = scene
    job = server.client.submit(job_spec(root / "cat.sqlite", root / "served.zarr", name="served"))
    st = job.wait(poll=0.2, timeout=240)
    assert st.state == "succeeded", st.data
    assert st.chunks == {"done": 36} and st.progress["total"] == 36 and st.progress["points"] > 50_000
    got = mosaic(root / "served.zarr")
    for k in LAYERS:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
    rep = job.report()
    assert rep["state"] == "succeeded" and rep["done"] == 36 and rep["failed"] == 0
    assert {"read", "ground", "dtm", "write"} <= set(rep["timings"])
    assert sum(rep["workers"].values()) == 36
    assert set(rep["workers"]) == set(cluster[1].scheduler_info()["workers"])  # both workers of the cluster
    # a served job takes the one job path: the mosaic carries the same report, with the job's id
    import zarr

    stored = zarr.open_group(str(root / "served.zarr"), mode="r").attrs["pointmill:report"]
    assert stored["job_id"] == job.id and stored["done"] == 36 and stored["workers"] == rep["workers"]


def test_auth_over_http(scene, server):
    root, _ = scene
    spec = job_spec(root / "cat.sqlite", root / "auth.zarr")
    with pytest.raises(Unauthorized):
        Client(server.url, None).submit(spec)
    with pytest.raises(Unauthorized):
        Client(server.url, TOKEN[:-1] + "X").jobs()
    with pytest.raises(Forbidden):
        Client(server.url, READER).submit(spec)
    assert isinstance(Client(server.url, READER).jobs(), list)
    # the store on disk holds no token in clear
    raw = (root / "service.sqlite").read_bytes() + b"".join(p.read_bytes() for p in root.glob("service-*.toml"))
    assert TOKEN.encode() not in raw and READER.encode() not in raw


@pytest.mark.parametrize("change, field", [
    ({"products": ["dsm", "volume"]}, "products"),
    ({"cell": -0.5}, "cell"),
    ({"crs": "EPSG:123456"}, "crs"),
    ({"area": [X0 + 50_000, Y0, X0 + 50_100, Y0 + 100]}, "area"),
])
def test_validation_over_http(scene, server, change, field):
    root, _ = scene
    with pytest.raises(SpecRejected) as ei:
        server.client.submit(job_spec(root / "cat.sqlite", root / "bad.zarr", **change))
    assert ei.value.status == 422 and field in ei.value.fields


def test_cancel_stops_within_seconds(scene, server):
    root, ref = scene
    job = server.client.submit(job_spec(root / "cat.sqlite", root / "cancelled.zarr"))
    wait_until(lambda: job.status().chunks.get("done", 0) >= 3)
    t0 = time.monotonic()
    job.cancel()
    st = job.wait(poll=0.1, timeout=30)
    took = time.monotonic() - t0
    assert st.state == "cancelled" and took < 5.0
    done = [c["key"] for c in job.chunks("done")]
    assert 3 <= len(done) < 36
    got = mosaic(root / "cancelled.zarr")
    layout = _layout_tiles(root / "cancelled.zarr")
    for key in done:  # every chunk recorded done is intact
        for k in LAYERS:
            np.testing.assert_array_equal(tile_of(layout, key, got[k]), tile_of(layout, key, ref[k]))
    time.sleep(1.0)  # and nothing else is recorded after the cancel
    assert len(job.chunks("done")) == len(done)


def _layout_tiles(path):
    import zarr

    return zarr.open_group(str(path), mode="r").attrs["pointmill:layout"]["tiles"]


def _corrupt(path: Path):
    """Cut the file short, as an interrupted copy would: the header is intact, the points are not."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])


def test_partial_failure_names_the_file(scene, server):
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.job import prepare_job
    from pointmill.service.spec import JobSpec

    root, ref = scene
    work = root / "partial"
    shutil.copytree(root / "laz", work / "laz")
    with Catalog(work / "cat.sqlite") as c:
        scan(c, [work / "laz"])
    bad = sorted((work / "laz").glob("*.laz"))[4]  # the middle file of 3 x 3
    _corrupt(bad)  # after the scan: the catalogue and the plan still list it as usable
    spec = job_spec(work / "cat.sqlite", work / "partial.zarr")
    plan = prepare_job(JobSpec.parse(spec), create_output=False)
    hit = {t.key for t in plan.tasks() if any(f.path == str(bad) for f in t.files)}
    assert 0 < len(hit) < 36

    job = server.client.submit(spec)
    st = job.wait(poll=0.2, timeout=240)
    # one bad file never costs good tiles (issue #13.2): quarantined when first read, left out of
    # every chunk that needed it, named in lost_files with those tiles; nothing failed
    assert st.state == "succeeded_with_warnings", st.data
    rep = job.report()
    assert rep["failures"] == [] and rep["done"] + rep["empty"] == 36
    (lost,) = rep["lost_files"]
    assert lost["path"] == str(bad) and lost["stage"] == "read" and bad.name in lost["reason"]
    assert set(lost["tiles"]) == hit
    got = mosaic(work / "partial.zarr")
    layout = _layout_tiles(work / "partial.zarr")
    for key in {c["key"] for c in job.chunks("done")} - hit:  # the tiles that never needed it: exact
        for k in LAYERS:
            np.testing.assert_array_equal(tile_of(layout, key, got[k]), tile_of(layout, key, ref[k]))
    # the tiles that needed it lack its points
    assert any(not np.array_equal(tile_of(layout, key, got["dsm"]), tile_of(layout, key, ref["dsm"]),
                                  equal_nan=True) for key in hit)


def _ledger(store: Path, job_id: str) -> dict[str, tuple[str, int]]:
    con = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
    try:
        return {k: (s, a) for k, s, a in con.execute("SELECT key, state, attempts FROM chunks WHERE job_id = ?",
                                                       (job_id,))}
    finally:
        con.close()


def test_sigkill_halfway_then_resume(scene, cluster):
    """The first service owns its LocalCluster, so the kill takes its workers down too; the
    restarted one joins the module's cluster."""
    root, ref = scene
    work = root / "crash"
    work.mkdir()
    store = work / "service.sqlite"
    a = Server(work, store, roots=root)
    try:
        job = a.client.submit(job_spec(root / "cat.sqlite", work / "crash.zarr"))
        wait_until(lambda: job.status().chunks.get("done", 0) >= 12, timeout=180, poll=0.02)
    finally:
        a.kill()
    before = _ledger(store, job.id)
    done_before = {k for k, (s, _) in before.items() if s == "done"}
    assert 12 <= len(done_before) < 36, before
    con = sqlite3.connect(store)
    assert con.execute("SELECT state FROM jobs WHERE id = ?", (job.id,)).fetchone()[0] == "running"
    con.close()

    b = Server(work, store, scheduler=cluster[0], roots=root)
    try:
        st = b.client.job(job.id).wait(poll=0.2, timeout=240)
        assert st.state == "succeeded", st.data
        assert st["runs"] == 2
        rep = b.client.job(job.id).report()
    finally:
        b.stop()
    after = _ledger(store, job.id)
    assert len(after) == 36 and all(s == "done" for s, _ in after.values())
    for k in done_before:  # not recomputed
        assert after[k][1] == 1, (k, after[k])
    assert rep["skipped"] == len(done_before) and rep["done"] == 36 - len(done_before)
    got = mosaic(work / "crash.zarr")
    for k in LAYERS:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)


def test_scheduled_rescan_then_incremental_job(scene, cluster):
    """In process, under a controllable clock: the nightly schedule rescans the catalogue and
    submits an incremental job that recomputes only the tiles around the changed file."""
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.config import load_settings
    from pointmill.service.machine import JobState
    from pointmill.service.server import Service
    from pointmill.testing.synthetic import write_scene

    root, ref = scene
    work = root / "sched"
    shutil.copytree(root / "laz", work / "laz")
    with Catalog(work / "cat.sqlite") as c:
        scan(c, [work / "laz"])
    out = work / "nightly.zarr"
    shutil.copytree(root / "reference.zarr", out)  # last night's mosaic
    t = {"now": 1_700_000_000.0}  # 2023-11-14 22:13:20 UTC
    settings = load_settings(None, store=str(work / "svc.sqlite"), poll_interval=0.1, input_roots=[str(work)],
                             output_roots=[str(work)], schedules=[{
        "name": "nightly", "cron": "0 2 * * *", "rescan": [str(work / "laz")], "incremental": True,
        "spec": job_spec(work / "cat.sqlite", out)}])
    svc = Service(settings, client=cluster[1], clock=lambda: t["now"])
    assert svc.scheduler.tick() == []  # first sight
    # a file changes during the day: its points are replaced by another survey
    changed = sorted((work / "laz").glob("*.laz"))[0]
    tmp = work / "new"
    paths = write_scene(tmp, seed=11, bounds=tuple(AREA), density=6, tile=40)[1]
    shutil.copy(next(p for p in paths if p.name == changed.name), changed)
    t["now"] = 1_700_013_600.0 + 5  # 2023-11-15 02:00:05 UTC: on time
    (f,) = svc.scheduler.tick()
    assert f.outcome == "submitted" and not f.late
    job = svc.store.get_job(f.job_id)
    assert job.schedule == "nightly" and job.spec["mode"] == "incremental"
    svc.start()
    try:
        wait_until(lambda: svc.store.get_job(f.job_id).state.terminal, timeout=120)
    finally:
        svc.stop()
    job = svc.store.get_job(f.job_id)
    assert job.state is JobState.SUCCEEDED, job.error
    recomputed = {r.key for r in svc.store.ledger(job.id).chunks()}
    assert 0 < len(recomputed) < 36  # only the tiles the changed file touches
    got = mosaic(out)
    layout = _layout_tiles(out)
    for key in _all_keys(layout) - recomputed:
        np.testing.assert_array_equal(tile_of(layout, key, got["dsm"]), tile_of(layout, key, ref["dsm"]))
    changed_cells = sum(np.any(tile_of(layout, k, got["dsm"]) != tile_of(layout, k, ref["dsm"])) for k in recomputed)
    assert changed_cells > 0


def _all_keys(layout):
    ti0, tj0, ti1, tj1 = layout
    return {f"t_{i}_{j}" for i in range(ti0, ti1 + 1) for j in range(tj0, tj1 + 1)}


def test_cli_submit_wait_jobs_status_cancel(scene, server, monkeypatch, capsys):
    from pointmill.service.cli import main

    root, ref = scene
    monkeypatch.setenv("POINTMILL_URL", server.url)
    monkeypatch.setenv("POINTMILL_TOKEN", TOKEN)
    jobfile = root / "cli.toml"
    spec = job_spec(root / "cat.sqlite", root / "cli.zarr")
    jobfile.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in spec.items()) + "\n")
    assert main(["submit", str(jobfile), "--wait"]) == 0
    out = capsys.readouterr()
    jid = out.out.splitlines()[0]
    assert out.out.splitlines()[-2:] == [f"{jid}: succeeded; 36/36 chunks", f"mosaic: {root / 'cli.zarr'}"]
    assert f"{jid} [##############################] 36/36" in out.err  # the progress bar
    got = mosaic(root / "cli.zarr")
    np.testing.assert_array_equal(got["dtm"], ref["dtm"])
    assert main(["jobs", "--state", "succeeded"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["ID", "STATE", "CHUNKS", "CREATED", "OUTPUT"] and jid in lines[1]
    assert main(["status", jid]) == 0
    out = capsys.readouterr().out
    assert "succeeded" in out and "chunks: done 36" in out
    assert main(["status", jid, "--report"]) == 0
    assert json.loads(capsys.readouterr().out)["done"] == 36
    assert main(["cancel", jid]) == 2  # finished jobs cannot be cancelled: a clear error, exit code 2
    assert "already succeeded" in capsys.readouterr().err
    assert main(["status", "nope"]) == 2
    assert "no job 'nope'" in capsys.readouterr().err
    monkeypatch.setenv("POINTMILL_TOKEN", READER)
    assert main(["submit", str(jobfile)]) == 2
    assert "lacks the 'submit' scope" in capsys.readouterr().err
