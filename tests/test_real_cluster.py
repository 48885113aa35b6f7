"""A real Dask cluster: ``dask scheduler`` and two ``dask worker`` processes started from their
command-line programs on 127.0.0.1 (free ports, no nanny: a killed worker stays dead), and
``pointmill serve`` (a subprocess) driving it. The job is the 36-chunk scene of
``tests/test_service_e2e.py``; its reference is a clean serial run of the same spec.

- SIGKILL one worker while it runs a chunk: the job succeeds, the mosaic equals the clean
  run array by array, and the ledger and the report count the attempt the worker took with
  it (Dask reran it without telling anyone; the report used to say ``retries: 0``).
- SIGKILL the scheduler: the job ends ``failed`` within a minute naming the scheduler, the
  service stays up, and the job resumed on a new cluster finishes the mosaic, equal to the
  clean run, without recomputing the chunks done before the kill.
- ``pointmill run --scheduler``: the same, from the command line (it used to hang).
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.test_service_e2e import AREA, Server, free_port, job_spec, wait_until

pytestmark = pytest.mark.cluster


class DaskCLI:
    """A scheduler and ``n`` workers, each its own process, from the ``dask`` command line."""

    def __init__(self, root: Path, n: int = 2, port: int | None = None, worker_args: dict | None = None):
        self.port = port or free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.root = root
        self.procs = []
        self.scheduler = self._start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                                   "--no-dashboard"])
        deadline = time.monotonic() + 60
        while True:  # the scheduler listens
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline and self.scheduler.poll() is None, self.log("scheduler")
                time.sleep(0.1)
        self.workers = [self._start(f"worker{i}", ["worker", self.address, "--host", "127.0.0.1", "--nthreads", "1",
                                                   "--no-nanny", "--no-dashboard", "--name", f"w{i}",
                                                   "--death-timeout", "120",
                                                   *(worker_args or {}).get(i, ())])
                        for i in range(n)]
        from distributed import Client

        with Client(self.address, timeout="30s", set_as_default=False) as c:
            c.wait_for_workers(n, timeout=90)
            self.worker_addresses = {v["name"]: k for k, v in c.scheduler_info()["workers"].items()}

    def _start(self, name, args):
        log = open(self.root / f"dask-{name}-{self.port}.log", "w")
        p = subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True)
        self.procs.append(p)
        return p

    def log(self, name) -> str:
        return (self.root / f"dask-{name}-{self.port}.log").read_text()

    def kill(self, p) -> None:
        with_pid = p.pid
        try:
            os.kill(with_pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(30)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                self.kill(p)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The scene, its catalogue and the reference mosaic (a serial run: no Dask)."""
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.job import run_serial
    from pointmill.service.spec import JobSpec
    from pointmill.testing.synthetic import write_scene

    root = tmp_path_factory.mktemp("real_cluster")
    write_scene(root / "laz", seed=3, bounds=tuple(AREA), density=6, tile=40)
    with Catalog(root / "cat.sqlite") as c:
        scan(c, [root / "laz"])
    run_serial(JobSpec.parse(job_spec(root / "cat.sqlite", root / "reference.zarr")))
    return root


def common(*paths) -> Path:
    return Path(os.path.commonpath([str(p) for p in paths]))


def arrays(path) -> dict[str, np.ndarray]:
    import zarr

    out = {}

    def walk(g, prefix):
        for name, a in g.arrays():
            out[prefix + name] = np.asarray(a[...])
        for name, sub in g.groups():
            if name != "pointmill_ledger":
                walk(sub, f"{prefix}{name}/")

    walk(zarr.open_group(str(path), mode="r"), "")
    return out


def assert_same_mosaic(a, b):
    a, b = arrays(a), arrays(b)
    assert sorted(a) == sorted(b) and any("overviews" in k for k in a)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# a Dask worker preload (a hook of Dask's, not of pointmill): every chunk this worker runs first
# holds it for some seconds, so that a SIGKILL sent as one starts always lands mid-chunk
SLOW_PRELOAD = """
import time
import pointmill.workers.pipeline as pipeline

# Dask may import a preload twice (it reloads the module): wrap the original function once
_real = pipeline.__dict__.setdefault("_run_chunk_unslowed", pipeline.run_chunk)


def run_chunk(*args, **kwargs):
    time.sleep({seconds})
    return _real(*args, **kwargs)


pipeline.run_chunk = run_chunk  # the chunk function is pickled by reference: this worker resolves it here
"""


def slow_preload(tmp_path, seconds: float = 5.0) -> list[str]:
    path = tmp_path / "slow_chunks.py"
    path.write_text(SLOW_PRELOAD.format(seconds=seconds))
    return ["--preload", str(path)]


def slow_chunk(task, ctx, **kwargs):
    """The chunk function, one second slower (a test's chunk_fn: chunks stay in flight)."""
    from pointmill.workers.pipeline import run_chunk

    time.sleep(1.0)
    return run_chunk(task, ctx, **kwargs)


class Starts:
    """The chunk attempts starting on the cluster, as pointmill's workers announce them."""

    def __init__(self, address):
        from distributed import Client

        from pointmill.service.runner import ATTEMPT_TOPIC

        # not this process's default client: closed while the runner's client is open, a default one
        # leaves dask's config naming the distributed scheduler when the runner's closes (it puts
        # back what it found) and every later dask.compute in the process fails "no Client active"
        self.client = Client(address, timeout="30s", set_as_default=False)
        self.events = []
        self.cv = threading.Condition()
        self.client.subscribe_topic(ATTEMPT_TOPIC, self._on)

    def _on(self, event):
        with self.cv:
            self.events.append(event[1])
            self.cv.notify_all()

    def wait_on(self, worker: str, after: int, timeout: float = 120) -> dict:
        """The first attempt starting on ``worker`` after the first ``after`` attempts of all."""
        deadline = time.monotonic() + timeout
        with self.cv:
            while True:
                hits = [e for e in self.events[after:] if e["worker"] == worker]
                if hits:
                    return hits[0]
                assert time.monotonic() < deadline, "no attempt started on the worker"
                self.cv.wait(0.5)

    def close(self):
        self.client.close()


def test_a_killed_worker_costs_one_attempt_counted_and_nothing_else(scene, tmp_path):
    root = scene
    # the victim's chunks each take 5 s more (a Dask preload), so the kill always lands mid-chunk
    # (a 20 m chunk takes a few tens of ms: it could finish before the SIGKILL landed, 1 run in 12)
    dask = DaskCLI(tmp_path, worker_args={1: slow_preload(tmp_path)})
    server = Server(root, tmp_path / "svc.sqlite", scheduler=dask.address, roots=common(root, tmp_path))
    starts = Starts(dask.address)
    try:
        job = server.client.submit(job_spec(root / "cat.sqlite", tmp_path / "killed_worker.zarr"))
        victim = dask.worker_addresses["w1"]
        # w1's first chunk is running (for 5 s at least: the other worker does the rest meanwhile);
        # killed at once
        started = starts.wait_on(victim, after=0)
        t_kill = time.time()
        dask.kill(dask.workers[1])
        st = job.wait(poll=0.2, timeout=240)
        assert st.state == "succeeded", st.data
        rep = job.report()
        assert rep["done"] + rep["empty"] == 36 and rep["failed"] == 0
        assert rep["lost_attempts"] == 1 and rep["retries"] >= 1
        assert 0.0 < rep["lost_seconds"] < time.time() - t_kill + 5
        # the ledger: the chunk the worker took with it has two attempts, every other one
        chunks = server.client._request("GET", f"/jobs/{job.id}/chunks")["chunks"]
        attempts = {c["key"]: c["attempts"] for c in chunks}
        killed = started["key"].split("-")[2]  # pointmill-TOKEN-t_I_J-ATTEMPT
        assert attempts[killed] == 2, attempts
        assert sum(attempts.values()) == 36 + rep["retries"]
        assert {c["state"] for c in chunks} <= {"done", "empty"}
        assert victim not in {c["worker"] for c in chunks if c["key"] == killed}
        print(f"\nkilled worker: {rep['lost_attempts']} attempt lost ({rep['lost_seconds']:.2f} s of work), "
              f"{rep['retries']} retries, job {rep['elapsed']:.1f} s")
        assert_same_mosaic(tmp_path / "killed_worker.zarr", root / "reference.zarr")
    finally:
        starts.close()
        server.stop()
        dask.close()


def test_a_killed_scheduler_fails_the_job_within_a_minute_and_it_resumes_on_a_new_cluster(scene, tmp_path):
    root = scene
    dask = DaskCLI(tmp_path)
    port = dask.port
    server = Server(root, tmp_path / "svc.sqlite", scheduler=dask.address, roots=common(root, tmp_path))
    out = tmp_path / "killed_scheduler.zarr"
    spec = job_spec(root / "cat.sqlite", out)
    try:
        job = server.client.submit(spec)
        wait_until(lambda: job.status().progress.get("done", 0) >= 8, timeout=180)
        t_kill = time.monotonic()
        dask.kill(dask.scheduler)
        st = wait_until(lambda: (s := job.status()).done and s, timeout=90)
        lost_after = time.monotonic() - t_kill
        assert st.state == "failed" and lost_after < 60, (st.state, lost_after)
        assert f"lost the Dask scheduler tcp://127.0.0.1:{port}" in st.error, st.error
        assert "mode = 'resume'" in st.error
        assert server.client.health()["status"] == "ok"  # the service is alive
        done_before = st.progress["done"]
        print(f"\nkilled scheduler: job failed {lost_after:.1f} s later, {done_before} of 36 chunks done")
        dask.close()
        # a new cluster at the same address; the job resumed on it finishes the mosaic
        dask = DaskCLI(tmp_path, port=port)
        job2 = server.client.submit({**spec, "mode": "resume"})
        st2 = job2.wait(poll=0.2, timeout=240)
        assert st2.state == "succeeded", st2.data
        rep = job2.report()
        assert rep["skipped"] >= done_before and rep["skipped"] + rep["done"] + rep["empty"] == 36
        assert_same_mosaic(out, root / "reference.zarr")
    finally:
        server.stop()
        dask.close()


def test_attempts_lost_with_the_scheduler_are_not_chunk_failures(scene, tmp_path):
    """The defect behind the intermittent failure below (about 1 run in 3): when the scheduler dies, the
    client cancels every future in flight and, once closed, refuses submissions; the runner counted
    these as chunk failures (retries, then failed chunks: a job ending 'partial'), and asked the lost
    scheduler why (a call that blocked 30 s). Deterministic: chunks held in flight for a second, the
    scheduler killed while they run, every retry allowed none (max_attempts 1)."""
    from pointmill.service.runner import run_job
    from pointmill.service.spec import JobSpec
    from pointmill.service.store import ChunkState, MemoryLedger

    root = scene
    dask = DaskCLI(tmp_path)
    spec = JobSpec.parse(job_spec(root / "cat.sqlite", tmp_path / "lost.zarr"))
    ledger = MemoryLedger()
    starts = Starts(dask.address)
    out = {}
    runner = threading.Thread(target=lambda: out.update(rep=run_job(
        spec, scheduler=dask.address, ledger=ledger, chunk_fn=slow_chunk, max_attempts=1, scheduler_grace=5.0)))
    try:
        runner.start()
        starts.wait_on(dask.worker_addresses["w0"], after=2)
        starts.close()
        t_kill = time.monotonic()
        dask.kill(dask.scheduler)
        runner.join(90)
        took = time.monotonic() - t_kill
        assert not runner.is_alive() and took < 60, took
        rep = out["rep"]
        assert rep.state.value == "failed" and f"lost the Dask scheduler {dask.address}" in rep.error, rep.error
        assert rep.failed == 0 and rep.retries == 0 and not rep.failures, (rep.failed, rep.retries, rep.failures)
        # the chunks in flight are recorded cancelled (a resume computes them), none failed
        states = {r.state for r in ledger.lookup(list(ledger._rows)).values()}
        assert ChunkState.FAILED not in states and ChunkState.CANCELLED in states, states
        print(f"\nscheduler killed with chunks in flight: job failed {took:.1f} s later, no chunk failed, "
              f"{rep.done + rep.empty} done")
    finally:
        dask.close()
        runner.join(30)


def test_pointmill_run_stops_with_a_clear_error_when_the_scheduler_dies(scene, tmp_path):
    root = scene
    dask = DaskCLI(tmp_path)
    jobfile = tmp_path / "job.toml"
    spec = job_spec(root / "cat.sqlite", tmp_path / "cli.zarr")
    jobfile.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in spec.items()) + "\n")
    log = open(tmp_path / "run.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "pointmill.service.cli", "run", str(jobfile), "--scheduler",
                             dask.address], stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path)
    try:
        starts = Starts(dask.address)
        starts.wait_on(dask.worker_addresses["w0"], after=4)
        starts.close()
        t_kill = time.monotonic()
        dask.kill(dask.scheduler)
        rc = proc.wait(90)
        took = time.monotonic() - t_kill
        text = (tmp_path / "run.log").read_text()
        assert rc == 1 and took < 60, (rc, took, text[-2000:])
        assert "state: failed" in text and f"lost the Dask scheduler {dask.address}" in text
        # one line says it (a traceback only with -v), and no claim that points were withheld by their files
        assert "Traceback" not in text and "CancelledError" not in text and "not in the mosaic" not in text, text
        print(f"\npointmill run: exited {took:.1f} s after the scheduler was killed")
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
        dask.close()
