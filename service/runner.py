"""The job driver: a thin Dask shell around :class:`service.machine.JobMachine`.

:func:`run_job` streams a prepared job's chunks through a Dask client (at most a window of
futures in flight, tasks pulled from the plan only as slots free up), feeds each completion
back to the machine as an event, and records the ledger: a chunk is ``done`` only after its
task returned, which is only after its tile was written. Chunks the ledger already holds as
complete with the same input fingerprint are skipped (resume). Jobs normally start from
:func:`pointmill.service.jobs.run`, which also stores the report.
"""
from __future__ import annotations

import contextlib
import logging
import threading
import time
import uuid
from collections import Counter, deque
from typing import Any, Callable, Iterator

from .cluster import connect, default_window
from .machine import (Abort, Cancel, CancelChunks, ChunkDone, ChunkFailed, ChunkState, FinishJob, Halt,
                      JobMachine, JobState, MarkChunk, RequestTasks, Resize, Retry, RetryPolicy, Shutdown,
                      Start, Submit, TasksFed, Tick)
from .outcome import execute_chunk, result_fields
from .progress import Progress
from .report import MAX_REPORTED_FAILURES, MAX_REPORTED_WARNINGS, JobReport
from .store import Ledger, MemoryLedger

log = logging.getLogger(__name__)

_FEED_BATCH = 512  # tasks pulled (and looked up in the ledger) at a time


def _identity(x):
    return x


def _input_paths(task, limit: int = 20) -> list[str]:
    files = getattr(task, "files", None) or ()
    return [str(getattr(f, "path", f)) for f in list(files)[:limit]]


class _Driver:
    def __init__(self, *, prepared, client, ledger: Ledger, chunk_fn, machine: JobMachine, progress,
                 cancel, stop, progress_interval, clock, resize):
        self.prepared = prepared
        self.client = client
        self.ledger = ledger
        self.chunk_fn = chunk_fn
        self.m = machine
        self.progress = progress
        self.cancel = cancel
        self.stop = stop
        self.progress_interval = progress_interval
        self.clock = clock
        self.resize = resize
        self.token = uuid.uuid4().hex[:8]
        self.tasks: dict[str, Any] = {}  # live chunks: key -> task
        self.futures: dict[str, Any] = {}  # chunk key -> future in flight
        self.by_future: dict[str, str] = {}  # future key -> chunk key
        self.outcomes: dict[str, dict] = {}  # chunk key -> last outcome, until recorded
        self.source: Iterator = iter(prepared.tasks())
        self.source_done = False
        self.buffer: deque = deque()
        self.final: FinishJob | None = None
        self.halted = False
        self.failures: list[dict] = []
        self.skipped_files: list[dict] = []
        self.warnings: list[dict] = []
        self.timings: Counter = Counter()
        self.workers: Counter = Counter()
        self.t0 = clock()
        self.points_now = 0
        self.chunks_now = 0
        self.prepass = None  # service.prepass.Prepass: each file decoded once (see attach_prepass)
        self.pass_extras = False  # whether chunk_fn takes bins= and skip= (run_chunk does)
        self.bad_files: dict[str, str] = {}  # path -> reason: files that could not be read at run time
        self.lacking: dict[str, list[str]] = {}  # path -> chunks computed without it
        self.peak_rss: dict[str, float] = {}  # worker -> its peak memory (MiB) seen after a chunk

    # -- main loop ------------------------------------------------------------------------
    def run(self):
        from distributed import as_completed

        # The context is a task, not scattered data: should every worker holding it die (a
        # corrupt file can abort a worker process), the scheduler recomputes it instead of
        # cancelling every chunk that depends on it.
        self.ctx = self.client.submit(_identity, self.prepared.context, key=f"pointmill-context-{self.token}",
                                      pure=False)
        self.ac = as_completed([], with_results=True, raise_errors=False)
        last_progress = -1e9
        last_resize = self.clock()
        self.apply(self.m.handle(Start(self.clock())))
        while not self.m.finished:
            if self.cancel is not None and self.cancel.is_set():
                self.apply(self.m.handle(Cancel(self.clock(), "cancelled by request")))
                break
            if self.stop is not None and self.stop.is_set():
                self.apply(self.m.handle(Shutdown(self.clock())))
                break
            now = self.clock()
            deadline = self.m.next_deadline()
            timeout = 0.2 if deadline is None else min(0.2, max(0.0, deadline - now))
            for future, result in self._next_batch(timeout):
                self.on_completed(future, result)
                if self.m.finished:
                    break
            now = self.clock()
            self.apply(self.m.handle(Tick(now)))
            if self.resize and now - last_resize > 5.0:
                last_resize = now
                w = default_window(self.client)
                if w != self.m.window:
                    self.apply(self.m.handle(Resize(now, w)))
            if self.progress is not None and now - last_progress >= self.progress_interval:
                last_progress = now
                self.progress(self.snapshot())
        if self.progress is not None:
            self.progress(self.snapshot())

    def _next_batch(self, timeout: float):
        ac = self.ac
        with ac.thread_condition:
            if not ac.has_ready() and timeout > 0:
                ac.thread_condition.wait(timeout)
        return ac.next_batch(block=False)

    # -- events from Dask ---------------------------------------------------------------------
    def on_completed(self, future, result):
        key = self.by_future.pop(future.key, None)
        if key is None or self.futures.get(key) is not future:
            return  # cancelled or superseded
        del self.futures[key]
        now = self.clock()
        if future.status == "finished" and isinstance(result, dict) and "ok" in result:
            outcome = result
        elif future.status == "error":
            exc = result[1] if isinstance(result, tuple) and len(result) == 3 else result
            outcome = {"ok": False, "worker": None, "seconds": None, "error": f"{type(exc).__name__}: {exc}",
                       "error_type": type(exc).__name__, "retryable": True, "path": None}
        else:
            outcome = {"ok": False, "worker": None, "seconds": None, "error": f"future {future.status}",
                       "error_type": "CancelledError", "retryable": True, "path": None}
        if not outcome["ok"]:
            outcome = self.explain_loss(key, future, outcome)
        self.outcomes[key] = outcome
        if outcome["ok"]:
            f = result_fields(outcome["result"])
            outcome["fields"] = f
            self.apply(self.m.handle(ChunkDone(key, now, f["points"], empty=f["status"] == "empty")))
        else:
            self.apply(self.m.handle(ChunkFailed(key, now, outcome["error"], bool(outcome["retryable"]))))

    # -- actions ---------------------------------------------------------------------------
    def apply(self, actions):
        queue = deque(actions)
        while queue:
            a = queue.popleft()
            if isinstance(a, Submit):
                self.submit(a)
            elif isinstance(a, RequestTasks):
                queue.extend(self.m.handle(self.feed(a.n)))
            elif isinstance(a, MarkChunk):
                self.mark(a)
            elif isinstance(a, Retry):
                o = self.outcomes.pop(a.key, {})
                self.ledger.finish(a.key, ChunkState.RETRYING, worker=o.get("worker"),
                                   seconds=o.get("seconds"), error=a.error)
                log.info("chunk %s failed (%s); retry %d at +%.1fs", a.key, a.error, a.attempt,
                         a.at - self.clock())
            elif isinstance(a, CancelChunks):
                futs = [self.futures.pop(k) for k in a.keys if k in self.futures]
                for f in futs:
                    self.by_future.pop(f.key, None)
                if futs:
                    self.client.cancel(futs)
            elif isinstance(a, FinishJob):
                self.final = a
            elif isinstance(a, Halt):
                self.halted = True

    def feed(self, n: int) -> TasksFed:
        skipped = 0
        while len(self.buffer) < n and not self.source_done:
            batch = []
            for task in self.source:
                batch.append(task)
                if len(batch) >= _FEED_BATCH:
                    break
            else:
                self.source_done = True
            if not batch:
                break
            known = self.ledger.lookup([t.key for t in batch])
            for t in batch:
                rec = known.get(t.key)
                if rec is not None and rec.state.complete and rec.fingerprint == getattr(t, "fingerprint", None):
                    skipped += 1
                else:
                    self.buffer.append(t)
        keys = []
        while self.buffer and len(keys) < n:
            t = self.buffer.popleft()
            self.tasks[t.key] = t
            keys.append(t.key)
        return TasksFed(self.clock(), tuple(keys), skipped, exhausted=self.source_done and not self.buffer)

    def submit(self, a: Submit):
        task = self.tasks[a.key]
        self.ledger.start(a.key, getattr(task, "fingerprint", None))
        extra = self.chunk_extra(task)
        fut = self.client.submit(execute_chunk, self.chunk_fn, task, self.ctx, *((extra,) if extra else ()),
                                 key=f"pointmill-{self.token}-{a.key}-{a.attempt}", pure=False, retries=0)
        self.futures[a.key] = fut
        self.by_future[fut.key] = a.key
        self.ac.add(fut)

    def mark(self, a: MarkChunk):
        o = self.outcomes.pop(a.key, {})
        if a.state in (ChunkState.DONE, ChunkState.EMPTY, ChunkState.FAILED):
            self.chunk_finished(a.key, o)
        if a.state in (ChunkState.DONE, ChunkState.EMPTY):
            f = o.get("fields", {})
            self.ledger.finish(a.key, a.state, worker=o.get("worker"), points=f.get("points", 0),
                               seconds=f.get("seconds") or o.get("seconds"), timings=f.get("timings"))
            self.points_now += f.get("points", 0)
            self.chunks_now += 1
            self.workers[o.get("worker") or "?"] += 1
            for stage, s in (f.get("timings") or {}).items():
                if isinstance(s, (int, float)):
                    self.timings[stage] += float(s)
            for w in f.get("warnings", []):
                if len(self.warnings) < MAX_REPORTED_WARNINGS:
                    self.warnings.append({"chunk": a.key, "message": str(w)})
            for item in f.get("skipped_files", []):
                path, reason = (item if isinstance(item, (tuple, list)) else (item, ""))
                self.skipped_files.append({"chunk": a.key, "path": str(path), "reason": str(reason)})
        elif a.state is ChunkState.FAILED:
            self.ledger.finish(a.key, a.state, worker=o.get("worker"), seconds=o.get("seconds"), error=a.error)
            self.chunks_now += 1
            if len(self.failures) < MAX_REPORTED_FAILURES:
                self.failures.append({"key": a.key, "error": a.error, "type": o.get("error_type"),
                                      "attempts": a.attempt, "worker": o.get("worker"), "file": o.get("path"),
                                      "inputs": _input_paths(self.tasks.get(a.key)),
                                      "traceback": o.get("traceback")})
        else:
            self.ledger.mark(a.key, a.state)
        if a.state is not ChunkState.PENDING:
            self.tasks.pop(a.key, None)

    # -- reading: the scratch store, files unreadable at run time, memory --------------------
    def chunk_extra(self, task) -> dict | None:
        """What the chunk task gets besides (task, context): the bin results of its files read from
        the scratch store, and the files already found unreadable (left out without trying)."""
        if not self.pass_extras:
            return None
        extra = {}
        if self.prepass is not None:
            bins = self.prepass.inputs(task)
            if bins:
                extra["bins"] = bins
        skip = {f.path: self.bad_files[f.path] for f in getattr(task, "files", ()) if f.path in self.bad_files}
        if skip:
            extra["skip"] = skip
        return extra or None

    def chunk_finished(self, key: str, outcome: dict) -> None:
        task = self.tasks.get(key)
        if self.prepass is not None and task is not None:
            self.prepass.finished(task)
        worker, peak = outcome.get("worker"), outcome.get("peak_rss_mb")
        if worker and peak:
            self.peak_rss[worker] = max(self.peak_rss.get(worker, 0.0), float(peak))
        for item in (outcome.get("fields") or {}).get("unreadable", []):
            path, reason = (item if isinstance(item, (tuple, list)) else (item, ""))
            self.bad_files.setdefault(str(path), str(reason))
            self.lacking.setdefault(str(path), []).append(key)

    def explain_loss(self, key: str, future, outcome: dict) -> dict:
        """A chunk whose worker died: if a nanny killed that worker for memory, say so, naming the
        chunk and the limit (and do not retry it: it would need as much memory again)."""
        if outcome.get("error_type") not in ("KilledWorker", "CommClosedError", "CancelledError"):
            return outcome
        from .cluster import memory_kills

        last = None
        try:
            exc = future.exception(timeout=0)
            last = getattr(getattr(exc, "last_worker", None), "address", None)
        except Exception:  # noqa: BLE001
            pass
        for k in memory_kills(self.client):
            if future.key in k.get("keys", ()) or (last is not None and k.get("worker") == last):
                rss, limit = k.get("rss"), k.get("limit")
                what = (f"{rss / 2**20:.0f} MiB" if rss else "its memory") + (
                    f" of a {limit / 2**20:.0f} MiB limit" if limit else "")
                return {**outcome, "retryable": False, "error_type": "MemoryError",
                        "error": f"chunk {key}: its worker {k.get('worker')} was killed for memory ({what}) while "
                                 f"computing it; a lower chunk_points processes it in smaller sub-windows "
                                 f"({outcome.get('error')})"}
        return outcome

    def reading_report(self, report: JobReport) -> None:
        """Files unreadable at run time make a succeeded job partial, naming them and the tiles
        computed without them; the scratch store's figures and the workers' peak memory go to extras."""
        if self.lacking:
            report.extras["unreadable_files"] = [
                {"path": p, "reason": self.bad_files.get(p, ""), "tiles": sorted(keys)}
                for p, keys in sorted(self.lacking.items())]
            if report.state is JobState.SUCCEEDED:
                n = sum(len(v) for v in self.lacking.values())
                report.state = JobState.PARTIAL
                report.error = (f"{len(self.lacking)} input file(s) could not be read and were left out of the "
                                f"{n} tile(s) they feed: " + "; ".join(
                                    f"{p} ({self.bad_files.get(p, '')})" for p in sorted(self.lacking))[:2000])
        if self.prepass is not None:
            report.extras["scratch"] = self.prepass.summary()
        if self.peak_rss:
            report.extras["worker_peak_mb"] = {w: round(v, 1) for w, v in sorted(self.peak_rss.items())}
        from .cluster import memory_kills

        kills = memory_kills(self.client)
        if kills:
            report.extras["memory_kills"] = [
                {"worker": k.get("worker"), "rss_mb": round((k.get("rss") or 0) / 2**20),
                 "limit_mb": round(k["limit"] / 2**20) if k.get("limit") else None,
                 "chunks": sorted({_chunk_of(key) for key in k.get("keys", ()) if _chunk_of(key)})}
                for k in kills]

    # -- reporting -------------------------------------------------------------------------
    def snapshot(self) -> Progress:
        c = self.m.counts()
        elapsed = max(1e-9, self.clock() - self.t0)
        cps = self.chunks_now / elapsed
        remaining = None if c.total is None else max(0, c.total - c.finished)
        eta = None
        if remaining is not None and (cps > 0 or remaining == 0):
            eta = remaining / cps if remaining else 0.0
        return Progress(state=self.m.state.value, total=c.total, done=c.complete, failed=c.failed,
                        running=c.running, retrying=c.retrying, skipped=c.skipped, points=c.points,
                        elapsed=elapsed, points_per_s=c.points / elapsed, chunks_per_s=cps, eta_s=eta)

    def report(self) -> JobReport:
        c = self.m.counts()
        elapsed = self.clock() - self.t0
        state = self.final.state if self.final else self.m.state
        error = self.final.error if self.final else self.m.error
        return JobReport(state=state, error=error, total=c.total or 0, done=c.done, empty=c.empty,
                         skipped=c.skipped, failed=c.failed, points=c.points, elapsed=elapsed,
                         points_per_s=c.points / elapsed if elapsed > 0 else 0.0, retries=c.retries,
                         failures=self.failures, skipped_files=self.skipped_files, warnings=self.warnings,
                         timings=dict(self.timings), workers=dict(self.workers),
                         extras=dict(getattr(self.prepared, "report_extras", {}) or {}))


def run_job(spec, *, prepared=None, client=None, scheduler: str | None = None, ledger: Ledger | None = None,
            progress: Callable[[Progress], None] | None = None, cancel: threading.Event | None = None,
            stop: threading.Event | None = None, max_in_flight: int | None = None, max_attempts: int = 3,
            policy: RetryPolicy | None = None, chunk_fn: Callable | None = None, n_workers: int | None = None,
            progress_interval: float = 0.5, clock: Callable[[], float] = time.monotonic, scratch: bool = True,
            scratch_bytes: float | None = None, local: bool = True, memory_limit=None) -> JobReport:
    """Run one job to its end on Dask and return its report.

    ``prepared`` defaults to ``service.job.prepare_job(spec)`` and ``chunk_fn`` to
    ``workers.pipeline.run_chunk``. With neither ``client`` nor ``scheduler`` a LocalCluster
    of ``n_workers`` (default: one per core) single-threaded processes is started and closed;
    a small job (``service.cluster.SMALL_JOB_POINTS``) runs on ``n_workers`` threads of this
    process instead, unless ``local`` is false. ``memory_limit`` (bytes or "2GiB") is the
    LocalCluster's per-worker limit (Dask's default: the machine's memory shared out); a worker
    killed for memory is reported naming its chunk.
    ``cancel`` ends the job as ``cancelled``; ``stop`` halts it without a final state (the
    report's state stays ``running``) so that it can be resumed from ``ledger``. With ``scratch``
    (and the default ``chunk_fn``, and an output on a file system), each file feeding several
    chunks is decoded once into a scratch store beside the output (:mod:`service.prepass`),
    holding at most ``scratch_bytes`` of blocks waiting to be read.
    """
    if prepared is None:
        from .job import prepare_job

        prepared = prepare_job(spec)
    default_fn = chunk_fn is None
    if chunk_fn is None:
        from pointmill.workers.pipeline import run_chunk as chunk_fn
    if policy is None:
        policy = RetryPolicy(max_attempts=max_attempts)
    ledger = ledger if ledger is not None else MemoryLedger()

    from .lock import output_lock

    with output_lock(getattr(spec, "output", None)), contextlib.ExitStack() as cleanup:
        if client is None:
            from .cluster import local_options

            opts = local_options(prepared, n_workers) if scheduler is None and local else {}
            if memory_limit is not None and scheduler is None:
                opts["memory_limit"] = memory_limit
            client = connect(cleanup, scheduler, n_workers, **opts)
        from .cluster import watch_memory_kills

        watch_memory_kills(client)
        window = max_in_flight or default_window(client)
        total = getattr(prepared, "total", None)
        machine = JobMachine(window=window, policy=policy, total=total)
        drv = _Driver(prepared=prepared, client=client, ledger=ledger, chunk_fn=chunk_fn, machine=machine,
                      progress=progress, cancel=cancel, stop=stop, progress_interval=progress_interval,
                      clock=clock, resize=max_in_flight is None)
        attach_prepass(drv, prepared, cleanup, enabled=default_fn and scratch, budget=scratch_bytes)
        try:
            drv.run()
        except Exception as exc:  # the task stream or the cluster failed: the job fails, in-flight work stops
            log.exception("job aborted")
            if not machine.finished:
                try:
                    drv.apply(machine.handle(Abort(clock(), f"{type(exc).__name__}: {exc}")))
                except Exception:  # noqa: BLE001 - the cluster may be gone; the state is decided anyway
                    log.exception("while aborting")
                    drv.final = FinishJob(JobState.FAILED, f"{type(exc).__name__}: {exc}")
        report = drv.report()
        drv.reading_report(report)
        finish = getattr(prepared, "finish", None)  # the mosaic's overviews, after every tile is written
        if finish is not None and report.state in (JobState.SUCCEEDED, JobState.PARTIAL):
            try:
                report.extras["overviews"] = finish(client)
            except Exception as exc:  # noqa: BLE001 - the tiles are written; the job fails naming the step
                log.exception("overviews failed")
                report.state, report.error = JobState.FAILED, f"overviews: {type(exc).__name__}: {exc}"
        return report


def attach_prepass(drv: _Driver, prepared, cleanup: contextlib.ExitStack, *, enabled: bool = True,
                   budget: float | None = None) -> None:
    """Give the driver its scratch store (when ``enabled`` and the job's output is on a file system),
    removed by ``cleanup``; chunk tasks of the default chunk function then get ``bins`` and ``skip``."""
    drv.pass_extras = enabled
    if not enabled or getattr(prepared, "plan", None) is None:
        return
    from .prepass import Prepass, remove_stale, scratch_root

    output = prepared.spec.output
    if scratch_root(output, drv.token) is None:
        return
    try:
        remove_stale(output)
        drv.prepass = Prepass(prepared, drv.client, drv.token, ledger=drv.ledger, budget=budget)
    except OSError as exc:  # no room beside the output: every chunk reads its files itself
        log.warning("no scratch store beside %s (%s): files feeding several chunks are decoded by each", output, exc)
        return
    cleanup.callback(drv.prepass.close)


def _chunk_of(task_key: str) -> str | None:
    """The chunk key (``t_I_J``) inside a chunk task's Dask key ``pointmill-TOKEN-t_I_J-ATTEMPT``."""
    import re

    m = re.match(r"^pointmill-[0-9a-f]+-(t_-?\d+_-?\d+)-\d+$", str(task_key))
    return m.group(1) if m else None
