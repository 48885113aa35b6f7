"""The Python client against the real app and service (store, runner threads, scheduler),
with the pipeline replaced by the fake chunk tasks of test_runner on an in-process cluster:
submit/wait/progress, typed errors, cancel, stop-and-resume, scheduled jobs."""
from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from pointmill.service.api import create_app
from pointmill.service.auth import hash_token
from pointmill.service.client import Client, Conflict, Forbidden, NotFound, SpecRejected, Unauthorized
from pointmill.service.config import load_settings
from pointmill.service.machine import JobState
from pointmill.service.schedules import ScheduleSpec
from pointmill.service.server import Service
from pointmill.service.sqlstore import SQLiteStore
try:  # tests/ is a package
    from tests.test_runner import FakePrepared, fake_chunk, tasks_for
except ModuleNotFoundError:  # tests/ on sys.path (rootdir-less runs)
    from test_runner import FakePrepared, fake_chunk, tasks_for

pytestmark = pytest.mark.cluster  # every test runs on the module's in-process Dask cluster

TOKEN = "pm_client_tests_token_0123456789abcdefghijklm"
READER = "pm_client_tests_reader_0123456789abcdefghijk"


@pytest.fixture(scope="module")
def dask_client():
    from distributed import Client as DaskClient, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None)
    c = DaskClient(cluster)
    yield c
    c.close()
    cluster.close()


def fake_prepare(spec):
    """name = "N" or "N:SLEEP" chunks; tiles written as .npy files beside the output (``fake_tiles``).

    The output itself is an empty Zarr group: files that are not Zarr's inside it would be
    listed (with a ZarrUserWarning each) when the job consolidates the mosaic's metadata."""
    n, _, sleep = (spec.name or "4").partition(":")
    out = Path(spec.output)
    out.mkdir(parents=True, exist_ok=True)
    # looks like a mosaic to the mode checks: writing into it again needs mode = resume or replace
    (out / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group", "attributes": {"pointmill:layout": {}}}')
    if spec.name == "broken":
        raise RuntimeError("catalogue is corrupt")
    return FakePrepared(tasks_for(int(n), sleep=float(sleep or 0)), fake_tiles(out))


def fake_tiles(output) -> Path:
    """Where :func:`fake_prepare`'s chunks write their tiles: a plain folder beside the mosaic."""
    out = Path(output)
    folder = out.with_name(out.name + ".tiles")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def make_service(tmp_path, dask_client, **kw):
    s = load_settings(None, store=str(tmp_path / "svc.sqlite"), poll_interval=0.05, retry_delay=0.05,
                      tokens=[{"name": "alice", "hash": hash_token(TOKEN), "scopes": ["read", "submit"]},
                              {"name": "bob", "hash": hash_token(READER), "scopes": ["read"]}],
                      input_roots=[str(tmp_path)], output_roots=[str(tmp_path)], **kw)
    return Service(s, client=dask_client, checker=lambda spec: None, prepare=fake_prepare, chunk_fn=fake_chunk)


def spec(tmp_path, name="4", out="out.zarr", **kw):
    return {"catalog": str(tmp_path / "unused.sqlite"), "output": str(tmp_path / out), "crs": "EPSG:25832",
            "name": name, **kw}


@pytest.fixture
def running(tmp_path, dask_client):
    svc = make_service(tmp_path, dask_client)
    with TestClient(create_app(svc)) as http:
        yield svc, Client("http://testserver", TOKEN, http=http), http


def test_submit_wait_with_progress_and_report(running, tmp_path):
    svc, c, _ = running
    job = c.submit(spec(tmp_path, "6:0.05"))
    assert job.state == "queued"
    buf = io.StringIO()
    st = job.wait(progress=True, poll=0.05, timeout=30, stream=buf)
    assert st.state == "succeeded" and st.chunks == {"done": 6}
    assert st.progress["done"] == 6 and st.progress["total"] == 6 and st.progress["points"] == 96
    assert f"{job.id} [##############################] 6/6" in buf.getvalue()
    rep = job.report()
    assert rep["state"] == "succeeded" and rep["done"] == 6 and rep["job_id"] == job.id
    for t in tasks_for(6):
        assert np.all(np.load(fake_tiles(tmp_path / "out.zarr") / f"{t.key}.npy") == t.value)
    assert [j.id for j in c.jobs()] == [job.id]
    assert [j.id for j in c.jobs(state="succeeded")] == [job.id] and c.jobs(state="running") == []
    assert all(ch["attempts"] == 1 and ch["state"] == "done" for ch in job.chunks())
    assert svc.store.get_job(job.id).owner == "alice"


def test_typed_errors_carry_the_server_message(running, tmp_path):
    _, c, http = running
    with pytest.raises(SpecRejected) as ei:
        c.submit({**spec(tmp_path), "cell": -2, "products": ["nope"]})
    assert set(ei.value.fields) >= {"cell", "products"} and ei.value.status == 422
    assert "greater than 0" in dict(ei.value.errors)["cell"]
    with pytest.raises(Unauthorized, match="invalid token"):
        Client("http://testserver", "pm_wrong", http=http).jobs()
    with pytest.raises(Unauthorized, match="missing bearer token"):
        Client("http://testserver", None, http=http).jobs()
    with pytest.raises(Forbidden, match="lacks the 'submit' scope"):
        Client("http://testserver", READER, http=http).submit(spec(tmp_path))
    with pytest.raises(NotFound, match="no job 'nope'"):
        c.job("nope")
    job = c.submit(spec(tmp_path, "1"))
    job.wait(poll=0.05, timeout=30)
    with pytest.raises(Conflict, match="already succeeded"):
        job.cancel()
    assert isinstance(ei.value, ValueError) and isinstance(Forbidden(403, "x"), PermissionError)


def test_submit_a_job_file(running, tmp_path):
    _, c, _ = running
    f = tmp_path / "job.toml"
    f.write_text('catalog = "cat.sqlite"\noutput = "rel.zarr"\ncrs = "EPSG:25832"\nname = "2"\n')
    job = c.submit(f)
    st = job.wait(poll=0.05, timeout=30)
    assert st.state == "succeeded" and st["output"] == str(tmp_path / "rel.zarr")


def test_cancel_a_running_job(running, tmp_path):
    svc, c, _ = running
    job = c.submit(spec(tmp_path, "40:0.2"))
    deadline = time.monotonic() + 20
    while job.status().state != "running" or not job.status().chunks.get("done"):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    t0 = time.monotonic()
    job.cancel()
    st = job.wait(poll=0.05, timeout=10)
    assert st.state == "cancelled" and time.monotonic() - t0 < 3.0
    done = [ch for ch in job.chunks("done")]
    assert 1 <= len(done) < 40
    for ch in done:  # the chunks written before the cancel are intact
        assert np.all(np.load(fake_tiles(tmp_path / "out.zarr") / f"{ch['key']}.npy") == float(ch["fingerprint"][2:]))
    # the output is free again (and, now that it exists, writing into it takes an explicit mode)
    with pytest.raises(SpecRejected, match="mode = 'full' writes a new one only"):
        c.submit(spec(tmp_path, "1"))
    assert c.submit(spec(tmp_path, "1", mode="resume")).wait(poll=0.05, timeout=30).state == "succeeded"


def test_a_job_that_cannot_be_prepared_fails_with_its_error(running, tmp_path):
    _, c, _ = running
    st = c.submit(spec(tmp_path, "broken")).wait(poll=0.05, timeout=30)
    assert st.state == "failed" and "catalogue is corrupt" in st.error


def test_stop_and_restart_resumes_without_recomputing(tmp_path, dask_client):
    svc = make_service(tmp_path, dask_client)
    job = svc.submit(spec(tmp_path, "12:0.1"))
    svc.start()
    deadline = time.monotonic() + 20
    while svc.store.ledger(job.id).counts().get("done", 0) < 4:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    svc.stop()
    assert svc.store.get_job(job.id).state is JobState.RUNNING
    done_before = {r.key for r in svc.store.ledger(job.id).chunks() if r.state.complete}
    assert 4 <= len(done_before) < 12
    svc.store.close()

    svc2 = make_service(tmp_path, dask_client)  # a new process would do the same
    svc2.start()
    try:
        deadline = time.monotonic() + 30
        while not svc2.store.get_job(job.id).state.terminal:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        svc2.stop()
    j = svc2.store.get_job(job.id)
    assert j.state is JobState.SUCCEEDED and j.runs == 2
    recs = {r.key: r for r in svc2.store.ledger(job.id).chunks()}
    assert len(recs) == 12 and all(r.state.complete for r in recs.values())
    for k in done_before:
        assert recs[k].attempts == 1
    assert j.report["skipped"] == len(done_before)


def test_scheduled_run_is_an_ordinary_job(running, tmp_path):
    svc, c, _ = running
    sched = ScheduleSpec(name="nightly", cron="0 2 * * *", spec=spec(tmp_path, "3", out="nightly.zarr"),
                         incremental=True)
    jid = svc.submit_scheduled(sched, 0.0)
    st = c.job(jid).wait(poll=0.05, timeout=30)
    assert st.state == "succeeded" and st["schedule"] == "nightly" and st["owner"] == "schedule:nightly"
    assert st["spec"]["mode"] == "incremental"
    assert jid in [j.id for j in c.jobs()]


def test_store_shared_across_service_instances_refuses_same_output(tmp_path, dask_client):
    svc = make_service(tmp_path, dask_client)
    svc.submit(spec(tmp_path, "1"))
    other = Service(svc.settings, store=SQLiteStore(tmp_path / "svc.sqlite"), client=dask_client,
                    checker=lambda s: None, prepare=fake_prepare, chunk_fn=fake_chunk)
    from pointmill.service.errors import OutputBusyError

    with pytest.raises(OutputBusyError):
        other.submit(spec(tmp_path, "1"))


def test_served_job_stores_its_report_in_the_mosaic(tmp_path, dask_client):
    """The service runs jobs through the one job path (pointmill.service.jobs.run): a served job's
    mosaic carries the report the store holds, job id included."""
    import zarr

    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.testing.synthetic import write_scene

    area = [500000.0, 5700000.0, 500040.0, 5700040.0]
    write_scene(tmp_path / "laz", seed=5, bounds=tuple(area), density=4, tile=40)
    with Catalog(tmp_path / "cat.sqlite") as cat:
        scan(cat, [tmp_path / "laz"])
    s = load_settings(None, store=str(tmp_path / "svc.sqlite"), poll_interval=0.05, retry_delay=0.05,
                      input_roots=[str(tmp_path)], output_roots=[str(tmp_path)])
    svc = Service(s, client=dask_client, checker=lambda spec: None)  # the real prepare_job and run_chunk
    job = svc.submit({"catalog": str(tmp_path / "cat.sqlite"), "output": str(tmp_path / "served.zarr"),
                      "crs": "EPSG:25832", "area": area, "tile": 20.0, "cell": 1.0, "buffer": 10.0, "allow_seams": True})
    claimed = svc.store.claim(job.id)
    assert svc.run_one(claimed) is JobState.SUCCEEDED
    stored = svc.store.get_job(job.id).report
    attr = zarr.open_group(str(tmp_path / "served.zarr"), mode="r").attrs["pointmill:report"]
    assert attr["job_id"] == job.id and attr["state"] == "succeeded" and attr["done"] == 4
    assert attr["points"] == stored["points"] > 0 and attr["extras"]["layout"] == stored["extras"]["layout"]


def test_job_status_knows_succeeded_with_warnings():
    from pointmill.service.client import TERMINAL, JobStatus

    w = JobStatus("j", "succeeded_with_warnings", {"error": "every tile was written, but 1 input file(s) lost points"})
    assert w.done and w.succeeded and w.warnings and "lost points" in w.error
    assert JobStatus("j", "succeeded").succeeded and not JobStatus("j", "succeeded").warnings
    assert not JobStatus("j", "partial").succeeded and JobStatus("j", "partial").done
    assert not JobStatus("j", "running").done
    assert set(TERMINAL) == {s.value for s in JobState if s.terminal}
