"""The Dask driver, against a fake prepared job whose chunk tasks write a known value into
a small .npy file. One in-process cluster (threads) for the module; one real multi-process
LocalCluster test."""
from __future__ import annotations

import io
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pointmill.catalog.errors import UnreadableFileError
from pointmill.service import runner as runner_mod
from pointmill.service.machine import ChunkState, JobState, RetryPolicy
from pointmill.service.outcome import execute_chunk
from pointmill.service.progress import Progress, ProgressDisplay
from pointmill.service.retry import is_retryable
from pointmill.service.runner import run_job
from pointmill.service.store import MemoryLedger


@dataclass(frozen=True)
class FakeTask:
    key: str
    fingerprint: str
    value: float
    fail: int = 0  # the first `fail` attempts raise a retryable OSError
    fatal: str | None = None  # path of an "unreadable" input
    sleep: float = 0.0
    empty: bool = False
    crash: int = 0  # the first `crash` executions kill the worker process (like a native abort)
    skip: str | None = None  # an input file the chunk left out (reported in skipped_files)
    warn: str | None = None  # a chunk warning


@dataclass(frozen=True)
class FakeContext:
    out: str


@dataclass
class FakeResult:
    key: str
    points: int
    seconds: float
    status: str
    timings: dict
    warnings: list
    skipped_files: list


def fake_chunk(task: FakeTask, ctx: FakeContext) -> FakeResult:
    out = Path(ctx.out)
    with open(out / f"{task.key}.runs", "a") as f:
        f.write(f"{time.time()}\n")
    attempt = len((out / f"{task.key}.runs").read_text().splitlines())
    t0 = time.time()
    if attempt <= task.crash:
        os._exit(70)
    if task.sleep:
        time.sleep(task.sleep)
    if attempt <= task.fail:
        raise OSError("flaky disk")
    if task.fatal:
        raise UnreadableFileError(task.fatal, "LAZ decompression failed")
    if not task.empty:
        np.save(out / f"{task.key}.npy", np.full((4, 4), task.value, dtype=np.float32))
    with open(out / f"{task.key}.spans", "a") as f:
        f.write(f"{t0} {time.time()}\n")
    return FakeResult(task.key, 0 if task.empty else 16, time.time() - t0, "empty" if task.empty else "done",
                      {"read": 0.01, "dtm": 0.02}, [task.warn] if task.warn else [],
                      [(task.skip, "no CRS")] if task.skip else [])


class FakePrepared:
    def __init__(self, tasks, out, fail_after: int | None = None):
        self.context = FakeContext(str(out))
        self.total = len(tasks)
        self._tasks = list(tasks)
        self.report_extras = {"transform_ops": ["noop"]}
        self.pulled = 0
        self.fail_after = fail_after

    def tasks(self):
        for t in self._tasks:
            if self.fail_after is not None and self.pulled >= self.fail_after:
                raise RuntimeError("catalogue went away")
            self.pulled += 1
            yield t


def tasks_for(n, **kw):
    return [FakeTask(f"t_{i % 6}_{i // 6}", f"fp{i}", float(i), **kw) for i in range(n)]


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=2, processes=False, dashboard_address=None)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


FAST = RetryPolicy(max_attempts=3, base_delay=0.05, factor=2.0)


def run(prepared, client, spec=None, **kw):
    kw.setdefault("policy", FAST)
    return run_job(spec, prepared=prepared, client=client, chunk_fn=fake_chunk, **kw)


@pytest.mark.cluster
def test_all_chunks_written_and_recorded(client, tmp_path):
    from dataclasses import replace

    tasks = tasks_for(12)
    tasks[3] = replace(tasks[3], warn="few ground points")
    tasks[4] = replace(tasks[4], skip="/data/x.laz")
    led = MemoryLedger()
    rep = run(FakePrepared(tasks, tmp_path), client, ledger=led, max_in_flight=3)
    # one chunk left a file out: every tile is written, but not plainly "succeeded"
    assert rep.state is JobState.SUCCEEDED_WITH_WARNINGS
    assert rep.error.startswith("every tile was written, but 1 input file(s) lost points, e.g. /data/x.laz")
    assert rep.lost_files == [{"path": "/data/x.laz", "stage": "read", "kind": "skipped", "points": 0,
                               "reason": "left out of the chunk: no CRS", "chunks": 1, "first_chunk": tasks[4].key,
                               "tiles": [tasks[4].key]}]
    assert (rep.total, rep.done, rep.failed, rep.skipped, rep.points) == (12, 12, 0, 0, 192)
    for t in tasks:
        assert np.all(np.load(tmp_path / f"{t.key}.npy") == t.value)
    rows = led.chunks()
    assert len(rows) == 12
    assert all(r.state is ChunkState.DONE and r.attempts == 1 and r.points == 16 for r in rows)
    assert {r.fingerprint for r in rows} == {t.fingerprint for t in tasks}
    assert all(r.worker and r.worker.startswith("inproc://") for r in rows)
    assert rep.timings == pytest.approx({"read": 0.12, "dtm": 0.24})
    assert sum(rep.workers.values()) == 12
    assert rep.warnings == [{"chunk": tasks[3].key, "message": "few ground points"}]
    assert rep.skipped_files == [{"chunk": tasks[4].key, "path": "/data/x.laz", "reason": "no CRS"}]
    peaks = rep.extras.pop("worker_peak_mb")  # each worker's peak memory, from its chunks' outcomes
    assert set(peaks) == set(rep.workers) and all(50 < v < 100_000 for v in peaks.values())
    assert rep.extras == {"transform_ops": ["noop"]}
    d = rep.to_dict()
    assert d["state"] == "succeeded_with_warnings" and type(rep).from_dict(d) == rep


@pytest.mark.cluster
def test_in_flight_is_bounded_on_the_workers(client, tmp_path):
    tasks = tasks_for(10, sleep=0.15)
    rep = run(FakePrepared(tasks, tmp_path), client, max_in_flight=2)  # the cluster has 4 threads
    assert rep.state is JobState.SUCCEEDED
    spans = []
    for t in tasks:
        a, b = map(float, (tmp_path / f"{t.key}.spans").read_text().split())
        spans.append((a, b))
    # the most tasks running at any instant
    events = sorted([(a, 1) for a, _ in spans] + [(b, -1) for _, b in spans])
    live = peak = 0
    for _, d in events:
        live += d
        peak = max(peak, live)
    assert peak == 2


@pytest.mark.cluster
def test_tasks_are_pulled_as_a_bounded_stream(client, tmp_path, monkeypatch):
    monkeypatch.setattr(runner_mod, "_FEED_BATCH", 8)
    prep = FakePrepared(tasks_for(120), tmp_path)
    gap = []
    led = MemoryLedger()

    def watch(p: Progress):
        gap.append(prep.pulled - p.done - p.failed)

    rep = run(prep, client, ledger=led, max_in_flight=3, progress=watch, progress_interval=0.0)
    assert rep.state is JobState.SUCCEEDED and rep.done == 120
    assert max(gap) <= 8 + 3  # one feed batch plus the window, never the whole job
    assert len(gap) > 10


@pytest.mark.cluster
def test_retryable_failure_is_retried_with_backoff(client, tmp_path):
    tasks = tasks_for(4)
    tasks[1] = FakeTask(tasks[1].key, "fpx", 42.0, fail=2)
    led = MemoryLedger()
    rep = run(FakePrepared(tasks, tmp_path), client, ledger=led, max_in_flight=2)
    assert rep.state is JobState.SUCCEEDED and rep.retries == 2
    rec = led.lookup([tasks[1].key])[tasks[1].key]
    assert rec.state is ChunkState.DONE and rec.attempts == 3
    runs = [float(x) for x in (tmp_path / f"{tasks[1].key}.runs").read_text().split()]
    assert runs[1] - runs[0] >= 0.05 - 0.01 and runs[2] - runs[1] >= 0.10 - 0.01  # exponential backoff
    assert np.all(np.load(tmp_path / f"{tasks[1].key}.npy") == 42.0)


@pytest.mark.cluster
def test_exhausted_retries_end_partial_with_the_error(client, tmp_path):
    tasks = tasks_for(5)
    tasks[2] = FakeTask(tasks[2].key, "fpy", 7.0, fail=99)
    led = MemoryLedger()
    rep = run(FakePrepared(tasks, tmp_path), client, ledger=led, policy=RetryPolicy(max_attempts=2, base_delay=0.01))
    assert rep.state is JobState.PARTIAL
    assert (rep.done, rep.failed) == (4, 1)
    (f,) = rep.failures
    assert f["key"] == tasks[2].key and f["error"] == "OSError: flaky disk" and f["attempts"] == 2
    rec = led.lookup([tasks[2].key])[tasks[2].key]
    assert rec.state is ChunkState.FAILED and rec.attempts == 2 and rec.error == "OSError: flaky disk"
    assert not (tmp_path / f"{tasks[2].key}.npy").exists()


@pytest.mark.cluster
def test_unreadable_file_fails_at_once_and_names_the_file(client, tmp_path):
    tasks = tasks_for(6)
    tasks[0] = FakeTask(tasks[0].key, "fpz", 0.0, fatal="/data/broken.laz")
    rep = run(FakePrepared(tasks, tmp_path), client)
    assert rep.state is JobState.PARTIAL and rep.retries == 0
    (f,) = rep.failures
    assert f["file"] == "/data/broken.laz" and "LAZ decompression failed" in f["error"]
    assert f["type"] == "UnreadableFileError" and "Traceback" in f["traceback"]
    for t in tasks[1:]:
        assert np.all(np.load(tmp_path / f"{t.key}.npy") == t.value)


@pytest.mark.cluster
def test_every_chunk_failing_is_failed(client, tmp_path):
    tasks = [FakeTask(f"k{i}", "f", 1.0, fatal="/x.laz") for i in range(3)]
    rep = run(FakePrepared(tasks, tmp_path), client)
    assert rep.state is JobState.FAILED and rep.failed == 3 and "all 3 chunks failed" in rep.error


@pytest.mark.cluster
def test_empty_chunks(client, tmp_path):
    tasks = tasks_for(3, empty=True)
    led = MemoryLedger()
    rep = run(FakePrepared(tasks, tmp_path), client, ledger=led)
    assert rep.state is JobState.SUCCEEDED and (rep.empty, rep.done, rep.points) == (3, 0, 0)
    assert led.counts() == {"empty": 3}


@pytest.mark.cluster
def test_stop_then_resume_does_not_recompute_done_chunks(client, tmp_path):
    tasks = tasks_for(16, sleep=0.05)
    led = MemoryLedger()
    stop = threading.Event()

    def halfway(p):
        if p.done >= 6:
            stop.set()

    rep1 = run(FakePrepared(tasks, tmp_path), client, ledger=led, stop=stop, progress=halfway,
               progress_interval=0.0, max_in_flight=2)
    assert rep1.state is JobState.RUNNING  # halted, not finished
    done1 = {r.key for r in led.chunks(ChunkState.DONE)}
    assert 6 <= len(done1) < 16
    # one done chunk's input changed: it must be recomputed
    changed = sorted(done1)[0]
    tasks2 = [FakeTask(t.key, t.fingerprint + ("-new" if t.key == changed else ""), t.value) for t in tasks]
    rep2 = run(FakePrepared(tasks2, tmp_path), client, ledger=led, max_in_flight=2)
    assert rep2.state is JobState.SUCCEEDED
    assert rep2.skipped == len(done1) - 1 and rep2.done == 16 - rep2.skipped
    recs = {r.key: r for r in led.chunks()}
    for k in done1 - {changed}:
        assert recs[k].attempts == 1
        assert len((tmp_path / f"{k}.runs").read_text().splitlines()) == 1  # ran once in all
    assert recs[changed].attempts == 2
    assert all(r.state is ChunkState.DONE for r in recs.values())


@pytest.mark.cluster
def test_cancel_stops_within_a_second_and_keeps_done_chunks(client, tmp_path):
    tasks = tasks_for(40, sleep=0.3)
    led = MemoryLedger()
    cancel = threading.Event()
    threading.Timer(0.8, cancel.set).start()
    t0 = time.monotonic()
    rep = run(FakePrepared(tasks, tmp_path), client, ledger=led, cancel=cancel, max_in_flight=2)
    took = time.monotonic() - t0
    assert rep.state is JobState.CANCELLED and took < 0.8 + 2.0
    counts = led.counts()
    assert counts.get("done", 0) < 40 and counts.get("cancelled", 0) >= 1
    time.sleep(0.5)  # nothing new starts after the cancel
    started = {p.stem for p in tmp_path.glob("*.runs")}
    assert len(started) <= counts.get("done", 0) + counts.get("cancelled", 0)
    for r in led.chunks(ChunkState.DONE):
        assert np.all(np.load(tmp_path / f"{r.key}.npy") == float(r.fingerprint[2:]))


@pytest.mark.cluster
def test_task_stream_error_fails_the_job(client, tmp_path):
    rep = run(FakePrepared(tasks_for(10), tmp_path, fail_after=3), client)
    assert rep.state is JobState.FAILED and "catalogue went away" in rep.error


def test_console_progress_prints_done_total_rate_and_eta():
    buf = io.StringIO()
    cp = ProgressDisplay(buf, interval=0.0)
    cp(Progress("running", 40, 10, 1, 2, 0, 0, 5_000_000, 10.0, 500_000.0, 1.1, 26.4))
    cp(Progress("succeeded", 40, 39, 1, 0, 0, 0, 20_000_000, 40.0, 500_000.0, 1.0, 0.0))
    lines = buf.getvalue().splitlines()
    assert lines[0] == "chunks 10/40  27.5%, 1 failed |   0.50 Mpts/s | elapsed 00:10 | left 00:26"
    assert lines[1].startswith("chunks 39/40 100.0%, 1 failed")


def test_retryable_classification_and_execute_outcome():
    assert is_retryable(OSError("disk")) and is_retryable(TimeoutError()) and is_retryable(MemoryError())
    assert not is_retryable(UnreadableFileError("a.laz", "bad"))
    assert not is_retryable(ValueError("x"))
    e = RuntimeError("x")
    e.retryable = False
    assert not is_retryable(e)
    o = execute_chunk(lambda t, c: 1 / 0, None, None)
    assert o["ok"] is False and o["error"] == "ZeroDivisionError: division by zero" and not o["retryable"]


@pytest.mark.cluster
def test_default_local_cluster_of_processes(tmp_path):
    tasks = tasks_for(4)
    led = MemoryLedger()
    rep = run_job(None, prepared=FakePrepared(tasks, tmp_path), chunk_fn=fake_chunk, n_workers=2, ledger=led)
    assert rep.state is JobState.SUCCEEDED and rep.done == 4
    workers = {r.worker for r in led.chunks()}
    assert all(w.startswith("tcp://127.0.0.1:") for w in workers)
    for t in tasks:
        assert np.all(np.load(tmp_path / f"{t.key}.npy") == t.value)


@pytest.mark.cluster
def test_a_chunk_that_kills_its_workers_does_not_sink_the_job(tmp_path):
    """Both workers die (one after the other) running the same chunk; the job context they
    held is recomputed, the chunk succeeds on a restarted worker, the others are unaffected."""
    from distributed import Client

    from pointmill.service.cluster import make_local_cluster

    tasks = tasks_for(6)
    tasks[2] = FakeTask(tasks[2].key, "fpk", 2.0, crash=2)
    led = MemoryLedger()
    with make_local_cluster(2) as cluster, Client(cluster) as client:
        rep = run_job(None, prepared=FakePrepared(tasks, tmp_path), chunk_fn=fake_chunk, client=client,
                      ledger=led, policy=FAST, max_in_flight=2)
    assert rep.state is JobState.SUCCEEDED, rep.failures
    assert len((tmp_path / f"{tasks[2].key}.runs").read_text().splitlines()) == 3
    # Dask ran it again twice by itself; the report and the ledger count those attempts too
    print(rep.retries, rep.lost_attempts, rep.lost_seconds, {r.key: r.attempts for r in led.chunks()})
    assert (rep.retries, rep.lost_attempts) == (2, 2)
    assert {r.key: r.attempts for r in led.chunks()} == {t.key: 3 if t is tasks[2] else 1 for t in tasks}
    for t in tasks:
        assert np.all(np.load(tmp_path / f"{t.key}.npy") == t.value)


@pytest.mark.cluster
def test_two_runs_on_one_output_are_refused(client, tmp_path):
    from types import SimpleNamespace

    from pointmill.service.errors import OutputBusyError
    from pointmill.service.lock import output_lock

    spec = SimpleNamespace(output=str(tmp_path))
    with output_lock(tmp_path):
        with pytest.raises(OutputBusyError, match=f"process {os.getpid()}"):
            run(FakePrepared(tasks_for(2), tmp_path), client, spec=spec)
    rep = run(FakePrepared(tasks_for(2), tmp_path), client, spec=spec)  # released: runs
    assert rep.state is JobState.SUCCEEDED


@pytest.mark.cluster
def test_output_lock_dies_with_its_process(tmp_path):
    import signal
    import subprocess
    import sys

    from pointmill.service.errors import OutputBusyError
    from pointmill.service.lock import output_lock

    code = (f"from service.lock import output_lock\nimport os, signal, sys\n"
            f"with output_lock({str(tmp_path)!r}):\n    print('locked', flush=True)\n    sys.stdin.readline()\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(OutputBusyError, match=f"process {p.pid}"):
            with output_lock(tmp_path):
                pass
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    with output_lock(tmp_path) as held:
        assert held == tmp_path.parent / f".{tmp_path.name}.lock"


@dataclass(frozen=True)
class SizedTask(FakeTask):
    points: float = 0.0  # the plan's estimate (catalog.plan.ChunkTask.points)


@pytest.mark.cluster
def test_chunks_start_largest_first(client, tmp_path):
    """The driver submits the chunks of a batch in decreasing order of their expected points (ties in
    plan order), so that the job does not end waiting on its biggest tile."""
    sizes = [5.0, 90.0, 20.0, 90.0, 0.0, 60.0]
    tasks = [SizedTask(f"t_{i}_0", f"fp{i}", float(i), points=p) for i, p in enumerate(sizes)]
    rep = run(FakePrepared(tasks, tmp_path), client, max_in_flight=1)
    assert rep.state is JobState.SUCCEEDED and rep.done == 6
    started = sorted(tasks, key=lambda t: float((tmp_path / f"{t.key}.runs").read_text().split()[0]))
    assert [t.key for t in started] == ["t_1_0", "t_3_0", "t_5_0", "t_2_0", "t_0_0", "t_4_0"]


def test_work_cancelled_with_the_scheduler_is_told_from_other_failures():
    """The overviews run after every tile is written: when the scheduler dies then, the job says
    it lost the scheduler (and resumes), not a bare FuturesCancelledError."""
    from distributed.client import CancelledFuturesGroup, FuturesCancelledError, FutureCancelledError

    from pointmill.service.runner import _lost_scheduler

    def cancelled(reason):
        return FuturesCancelledError([CancelledFuturesGroup([FutureCancelledError("k", reason)], reason)])

    assert _lost_scheduler(cancelled("scheduler-connection-lost"))
    assert _lost_scheduler(FutureCancelledError("k", "scheduler-restart"))
    assert not _lost_scheduler(cancelled("lost dependencies"))
    assert not _lost_scheduler(ValueError("a bad tile"))
