"""The job driver: a thin Dask shell around :class:`service.machine.JobMachine`.

:func:`run_job` streams a prepared job's chunks through a Dask client (at most a window of
futures in flight, tasks pulled from the plan only as slots free up), feeds each completion
back to the machine as an event, and records the ledger: a chunk is ``done`` only after its
task returned, which is only after its tile was written. Chunks the ledger already holds as
complete with the same input fingerprint are skipped (resume). Attempts that Dask reruns by
itself after a worker died are counted (:class:`_AttemptTracker`); a client that lost its
scheduler ends the job ``failed`` (:class:`_SchedulerWatch`). Jobs normally start from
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

from pointmill.errors import ClusterError

from .cluster import connect, default_window
from .machine import (Abort, Cancel, CancelChunks, ChunkDone, ChunkFailed, ChunkState, FinishJob, Halt,
                      JobMachine, JobState, MarkChunk, RequestTasks, Resize, Retry, RetryPolicy, Shutdown,
                      Start, Submit, TasksFed, Tick)
from .outcome import execute_chunk, result_fields
from .progress import Progress
from .report import MAX_REPORTED_FAILURES, MAX_REPORTED_LOST, MAX_REPORTED_WARNINGS, JobReport

MAX_REPORTED_TILES = 1000  # per lost_files entry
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
                 cancel, stop, progress_interval, clock, resize, scheduler_grace: float = 10.0):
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
        self.peak_rss: dict[str, float] = {}  # worker -> its peak memory (MiB) seen after a chunk
        self.lost_read: dict[tuple[str, str], dict] = {}  # (path, kind) -> lost_files entry (read stage)
        self.attempts = _AttemptTracker(client, f"pointmill-{self.token}-")
        self.watch = _SchedulerWatch(client, scheduler_grace, clock)
        # chunks whose attempt was lost with the scheduler (chunk key -> attempt): neither done nor
        # failed; submitted again if the client reconnects, else cancelled (a resume computes them)
        self.parked: dict[str, int] = {}
        self.resubmits = 0
        self.submitted = 0  # chunk submissions so far (their Dask priority: earlier first)
        # stage events from the workers (workers/events.py): chunk key -> stage, points read
        self.events_topic: str | None = f"pointmill-progress-{self.token}"
        self.live_stage: dict[str, str] = {}
        self.live_read: dict[str, int] = {}
        self.live_lock = threading.Lock()  # on_event runs on the client's event loop thread
        self.points_read_done = 0

    # -- main loop ------------------------------------------------------------------------
    def run(self):
        from distributed import as_completed

        # The context is a task, not scattered data: should every worker holding it die (a
        # corrupt file can abort a worker process), the scheduler recomputes it instead of
        # cancelling every chunk that depends on it.
        self.ctx = self.client.submit(_identity, self.prepared.context, key=f"pointmill-context-{self.token}",
                                      pure=False)
        self.ac = as_completed([], with_results=True, raise_errors=False)
        self._subscribe()
        try:
            self._loop()
        finally:
            self._unsubscribe()

    def _subscribe(self):
        try:
            self.client.subscribe_topic(self.events_topic, self.on_event)
        except Exception:  # noqa: BLE001 - progress by whole chunks only
            self.events_topic = None

    def _unsubscribe(self):
        if self.events_topic is not None:
            try:
                self.client.unsubscribe_topic(self.events_topic)
            except Exception:  # noqa: BLE001
                pass

    def on_event(self, event):
        """A stage event of a chunk in flight (called on the client's event loop thread)."""
        msg = event[1] if isinstance(event, (tuple, list)) and len(event) == 2 else event
        if not isinstance(msg, dict):
            return
        key = msg.get("key")
        if key not in self.futures:
            return  # finished, cancelled or from an earlier attempt
        with self.live_lock:
            self.live_stage[key] = str(msg.get("stage"))
            if isinstance(msg.get("points"), int):
                self.live_read[key] = msg["points"]

    def _loop(self):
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
            gone = self.watch.check()
            if gone is not None:  # the scheduler went away: stop now, the ledger resumes later
                raise ClusterError(gone)
            if self.watch.disconnected or not self.watch.connected():  # wait for it (within the grace)
                time.sleep(0.2)
                continue
            if self.parked:  # the client reconnected: the attempts lost with the scheduler go again
                self.resubmit_parked()
            self.count_lost_attempts()
            now = self.clock()
            deadline = self.m.next_deadline()
            timeout = 0.2 if deadline is None else min(0.2, max(0.0, deadline - now))
            for future, result in self._next_batch(timeout):
                self.on_completed(future, result)
                if self.m.finished:
                    break
            now = self.clock()
            self.apply(self.m.handle(Tick(now)))
            if self.resize and now - last_resize > 5.0 and self.watch.connected():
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
        self.count_lost_attempts()  # a worker's death is reported before the attempt that replaced it ends
        key = self.by_future.pop(future.key, None)
        self.attempts.forget(future.key)
        if key is None or self.futures.get(key) is not future:
            return  # cancelled or superseded
        del self.futures[key]
        now = self.clock()
        if not (future.status == "finished" and isinstance(result, dict) and result.get("ok")) \
                and self.watch.lost_with_scheduler(future):
            # not the chunk's failure: its attempt went with the scheduler (the client cancels every
            # future when the connection drops, and submissions fail once it has closed)
            self.park(key, "its attempt was lost with the Dask scheduler")
            return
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
            warned = len({e.get("path") for e in f["lost"]}) + len(f["skipped_files"])  # input points left out
            self.apply(self.m.handle(ChunkDone(key, now, f["points"], empty=f["status"] == "empty",
                                               warnings=warned)))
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
                if futs and self.client.status == "running":  # a lost scheduler cancelled them already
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
            todo = []
            for t in batch:
                rec = known.get(t.key)
                if rec is not None and rec.state.complete and rec.fingerprint == getattr(t, "fingerprint", None):
                    skipped += 1
                else:
                    todo.append(t)
            # largest first within the batch (the plan's point estimate): the last chunks to start are
            # the short ones, so the workers finish together instead of one waiting on the biggest tile
            todo.sort(key=lambda t: -float(getattr(t, "points", 0.0) or 0.0))
            self.buffer.extend(todo)
        keys = []
        while self.buffer and len(keys) < n:
            t = self.buffer.popleft()
            self.tasks[t.key] = t
            keys.append(t.key)
        return TasksFed(self.clock(), tuple(keys), skipped, exhausted=self.source_done and not self.buffer)

    def submit(self, a: Submit, suffix: str = ""):
        task = self.tasks[a.key]
        if self.parked or not self.watch.connected():  # the scheduler is away: it waits with the others
            self.park(a.key, "submitted while the Dask scheduler was away", a.attempt)
            return
        self.ledger.start(a.key, getattr(task, "fingerprint", None))
        with self.live_lock:
            self.live_stage.pop(a.key, None)
            self.live_read.pop(a.key, None)
        try:
            # Dask runs tasks in the order the driver submits them (largest chunks first, see feed),
            # each chunk with the bin and noise tasks it needs, rather than as they become ready
            self.submitted += 1
            if self.prepass is not None:
                self.prepass.priority = -self.submitted
            extra = self.chunk_extra(task)
            fut = self.client.submit(execute_announced, self.chunk_fn, task, self.ctx, self.events_topic,
                                     *((extra,) if extra else ()),
                                     key=f"pointmill-{self.token}-{a.key}-{a.attempt}{suffix}", pure=False,
                                     retries=0, priority=-self.submitted)
        except Exception as exc:  # noqa: BLE001 - the client closed under us ("can't send update-graph")
            if not self.watch.lost_with_scheduler():
                raise
            self.park(a.key, f"its submission failed with the Dask scheduler away ({type(exc).__name__})", a.attempt)
            return
        self.futures[a.key] = fut
        self.by_future[fut.key] = a.key
        self.ac.add(fut)

    def park(self, key: str, why: str, attempt: int | None = None) -> None:
        """Chunk ``key`` lost its attempt with the scheduler: it stays in flight for the job (neither
        done nor failed) until the client reconnects (:meth:`resubmit_parked`) or the job stops, when it
        is recorded cancelled, so that a resume computes it."""
        if key not in self.parked:
            log.info("chunk %s: %s; it waits for the scheduler", key, why)
        self.parked[key] = attempt if attempt is not None else self.m._attempts.get(key, 1)

    def resubmit_parked(self) -> None:
        """The client has its scheduler again: submit the parked chunks anew (same attempt, new key)."""
        parked, self.parked = self.parked, {}
        self.resubmits += 1
        for key, attempt in sorted(parked.items()):
            if key in self.m.in_flight:
                self.submit(Submit(key, attempt), suffix=f"r{self.resubmits}")

    def mark(self, a: MarkChunk):
        o = self.outcomes.pop(a.key, {})
        if a.state in (ChunkState.DONE, ChunkState.EMPTY, ChunkState.FAILED):
            self.chunk_finished(a.key, o)
        with self.live_lock:
            self.live_stage.pop(a.key, None)
            read = self.live_read.pop(a.key, 0)
        if a.state in (ChunkState.DONE, ChunkState.EMPTY):
            self.points_read_done += read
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
                self.record_lost(a.key, {"path": path, "kind": "skipped", "points": _file_points(
                    self.tasks.get(a.key), path), "reason": f"left out of the chunk: {reason}"})
            for e in f.get("lost", []):
                self.record_lost(a.key, e)
        elif a.state is ChunkState.FAILED:
            self.reset_tile(a.key)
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
        for item in (outcome.get("fields") or {}).get("skipped_files", []):
            # quarantined for the rest of the job: the chunks still to run leave it out without trying
            path, reason = (item if isinstance(item, (tuple, list)) else (item, ""))
            self.bad_files.setdefault(str(path), str(reason))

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
        """The scratch store's figures, the workers' peak memory and the workers killed for memory
        go to extras (files left out at run time are in ``lost_files``, with their tiles)."""
        if self.prepass is not None:
            report.extras["scratch"] = self.prepass.summary()
        if self.peak_rss:
            report.extras["worker_peak_mb"] = {w: round(v, 1) for w, v in sorted(self.peak_rss.items())}
        from .cluster import memory_kills

        # (a lost scheduler has nothing more to tell, and asking it blocks until the client gives up)
        kills = memory_kills(self.client) if self.watch.connected() else []
        if kills:
            report.extras["memory_kills"] = [
                {"worker": k.get("worker"), "rss_mb": round((k.get("rss") or 0) / 2**20),
                 "limit_mb": round(k["limit"] / 2**20) if k.get("limit") else None,
                 "chunks": sorted({_chunk_of(key) for key in k.get("keys", ()) if _chunk_of(key)})}
                for k in kills]

    # -- reporting -------------------------------------------------------------------------
    def snapshot(self) -> Progress:
        from .progress import stage_fractions

        c = self.m.counts()
        elapsed = max(1e-9, self.clock() - self.t0)
        cps = self.chunks_now / elapsed
        with self.live_lock:
            live = {k: s for k, s in self.live_stage.items() if k in self.futures}
            reading = sum(v for k, v in self.live_read.items() if k in self.futures)
        starts = stage_fractions(self.timings)
        partial = sum(starts.get(s, 0.0) for s in live.values())  # running chunks, by their stage
        remaining = None if c.total is None else max(0.0, c.total - c.finished - partial)
        worked = self.chunks_now + partial  # chunks' worth of work done by this run
        eta = None
        if remaining is not None and (worked > 0 or remaining == 0):
            eta = remaining * elapsed / worked if remaining else 0.0
        fraction = None
        if c.total:
            fraction = min(1.0, (c.finished + partial) / c.total)
        points_read = self.points_read_done + reading
        return Progress(state=self.m.state.value, total=c.total, done=c.complete, failed=c.failed,
                        running=c.running, retrying=c.retrying, skipped=c.skipped, points=c.points,
                        elapsed=elapsed, points_per_s=c.points / elapsed, chunks_per_s=cps, eta_s=eta,
                        stages=dict(Counter(live.values())), points_read=points_read, fraction=fraction)

    def report(self) -> JobReport:
        c = self.m.counts()
        elapsed = self.clock() - self.t0
        state = self.final.state if self.final else self.m.state
        error = self.final.error if self.final else self.m.error
        lost_files = [dict(e) for e in (getattr(self.prepared, "lost_files", None) or [])]
        lost_files += list(self.lost_read.values())
        if state is JobState.SUCCEEDED_WITH_WARNINGS:
            if lost_files:
                first = lost_files[0]
                error = (f"every tile was written, but {len(lost_files)} input file(s) lost points, e.g. "
                         f"{first.get('path')}: {first.get('reason')}")
        return JobReport(state=state, error=error, total=c.total or 0, done=c.done, empty=c.empty,
                         skipped=c.skipped, failed=c.failed, points=c.points, elapsed=elapsed,
                         points_per_s=c.points / elapsed if elapsed > 0 else 0.0,
                         retries=c.retries + self.attempts.lost, failures=self.failures,
                         skipped_files=self.skipped_files, warnings=self.warnings,
                         timings=dict(self.timings), workers=dict(self.workers),
                         extras=dict(getattr(self.prepared, "report_extras", {}) or {}),
                         lost_files=lost_files[:MAX_REPORTED_LOST], lost_attempts=self.attempts.lost,
                         lost_seconds=round(self.attempts.lost_seconds, 3))

    # -- attempts lost with workers, points lost in reading ------------------------------------------
    def count_lost_attempts(self) -> None:
        """Attempts that a dead worker took with it (Dask ran them again elsewhere): one more attempt each
        in the ledger and the report."""
        for fkey, _seconds in self.attempts.drain():
            key = self.by_future.get(fkey)
            if key is not None:
                log.warning("chunk %s: its worker died while running it; Dask runs it again", key)
                self.ledger.start(key, getattr(self.tasks.get(key), "fingerprint", None))

    def reset_tile(self, key: str) -> None:
        """A chunk failed for good: its tile goes back to nodata in every layer (an attempt killed
        halfway through its write left some layers written)."""
        clear = getattr(self.prepared, "clear_tile", None)
        if clear is None:
            return
        try:
            clear(key)
        except Exception as exc:  # noqa: BLE001 - recorded failed anyway; a resume rewrites it
            log.warning("chunk %s failed, and its tile could not be reset to nodata: %s", key, exc)

    def record_lost(self, chunk: str, e: dict) -> None:
        k = (str(e.get("path")), str(e.get("kind")))
        cur = self.lost_read.get(k)
        if cur is None:
            if len(self.lost_read) >= MAX_REPORTED_LOST:
                return
            self.lost_read[k] = {"path": k[0], "stage": "read", "kind": k[1], "points": int(e.get("points", 0)),
                                 "reason": str(e.get("reason", "")), "chunks": 1, "first_chunk": chunk,
                                 "tiles": [chunk]}
        else:
            cur["chunks"] += 1
            if len(cur["tiles"]) < MAX_REPORTED_TILES:
                cur["tiles"] = sorted(cur["tiles"] + [chunk])
            if int(e.get("points", 0)) > cur["points"]:
                cur["points"], cur["reason"] = int(e.get("points", 0)), str(e.get("reason", ""))


ATTEMPT_TOPIC = "pointmill-attempt"


def execute_announced(chunk_fn, task, context, events: str | None = None, extra: dict | None = None) -> dict:
    """:func:`~service.outcome.execute_chunk`, after telling the scheduler (an event on
    :data:`ATTEMPT_TOPIC`) that this worker starts this task: the driver counts an attempt lost
    when the worker dies before the task ends, which Dask itself retries without a trace."""
    try:
        from distributed import get_worker
        from distributed.utils import sync

        w = get_worker()
        msg = {"key": str(w.get_current_task()), "worker": w.address}
    except Exception:  # noqa: BLE001 - not on a worker (tests calling directly): nothing to count
        return execute_chunk(chunk_fn, task, context, events, extra)
    try:  # a round trip, so that the scheduler has it even if this process dies the next instant
        sync(w.loop, w.scheduler.log_event, topic=ATTEMPT_TOPIC, msg=msg, callback_timeout=10)
    except Exception:  # noqa: BLE001 - an old scheduler: the batched stream (may lose an instant death)
        w.log_event(ATTEMPT_TOPIC, msg)
    return execute_chunk(chunk_fn, task, context, events, extra)


class _EventHub:
    """One Dask event subscription per client and topic, shared by every driver on that client
    (``Client.subscribe_topic`` keeps a single handler per topic)."""

    _lock = threading.Lock()
    _listeners: dict[tuple[str, str], list] = {}

    @classmethod
    def listen(cls, client, topic: str, fn) -> None:
        key = (client.id, topic)
        with cls._lock:
            fns = cls._listeners.setdefault(key, [])
            fns.append(fn)
            if len(fns) == 1:
                client.subscribe_topic(topic, lambda event, key=key: cls._dispatch(key, event))

    @classmethod
    def unlisten(cls, client, topic: str, fn) -> None:
        key = (client.id, topic)
        with cls._lock:
            fns = cls._listeners.get(key, [])
            if fn in fns:
                fns.remove(fn)
            if not fns:
                cls._listeners.pop(key, None)
                with contextlib.suppress(Exception):
                    client.unsubscribe_topic(topic)

    @classmethod
    def _dispatch(cls, key, event) -> None:
        with cls._lock:
            fns = list(cls._listeners.get(key, ()))
        for fn in fns:
            fn(event)


class _AttemptTracker:
    """Counts the attempts lost with dead workers: a task that announced its start on a worker
    (:func:`execute_announced`) and was still processing there when the scheduler removed it.
    Events are queued on the client's thread and drained on the driver's."""

    def __init__(self, client, prefix: str):
        self.client = client
        self.prefix = prefix
        self.events: deque = deque()
        self.started: dict[str, dict[str, float]] = {}  # future key -> worker -> start (scheduler clock)
        self.lost = 0
        self.lost_seconds = 0.0
        self._on_start = lambda ev: self.events.append(("start", ev))
        self._on_all = lambda ev: self.events.append(("all", ev))
        self.subscribed = False
        try:
            _EventHub.listen(client, ATTEMPT_TOPIC, self._on_start)
            _EventHub.listen(client, "all", self._on_all)
            self.subscribed = True
        except Exception:  # noqa: BLE001 - a client without events (a test double): nothing is counted
            log.debug("no Dask events: attempts lost with workers are not counted", exc_info=True)

    def drain(self) -> list[tuple[str, float]]:
        """(future key, seconds it had run) of each attempt lost since the last call."""
        out = []
        while self.events:
            kind, (ts, msg) = self.events.popleft()
            if not isinstance(msg, dict):
                continue
            if kind == "start":
                key = str(msg.get("key", ""))
                if key.startswith(self.prefix):
                    self.started.setdefault(key, {})[str(msg.get("worker"))] = float(ts)
            elif msg.get("action") == "remove-worker" and not msg.get("expected"):
                worker = str(msg.get("worker"))
                for key in msg.get("processing-tasks") or ():
                    t0 = self.started.get(str(key), {}).pop(worker, None)
                    if t0 is not None:
                        self.lost += 1
                        self.lost_seconds += max(0.0, float(ts) - t0)
                        out.append((str(key), max(0.0, float(ts) - t0)))
        return out

    def forget(self, future_key: str) -> None:
        self.started.pop(future_key, None)

    def close(self) -> None:
        if self.subscribed:
            _EventHub.unlisten(self.client, ATTEMPT_TOPIC, self._on_start)
            _EventHub.unlisten(self.client, "all", self._on_all)
            self.subscribed = False


class _SchedulerWatch:
    """Whether the client still has its scheduler. Dask cancels every future when the connection
    drops and closes the client when it cannot reconnect; the job stops after ``grace`` seconds
    without a scheduler (or at once when the client closed)."""

    def __init__(self, client, grace: float, clock):
        self.client = client
        self.grace = float(grace)
        self.clock = clock
        self.since: float | None = None
        self.lost = False
        self.address = self._address()  # known now: a closed client has forgotten it

    @property
    def disconnected(self) -> bool:
        return self.since is not None

    def connected(self) -> bool:
        """Whether the client is connected to its scheduler right now (its status can still say
        ``running`` for an instant after the connection dropped: the stream's state says it first)."""
        if str(getattr(self.client, "status", "running")) not in ("running", "newly-created"):
            return False
        comm = getattr(self.client, "scheduler_comm", None)
        try:
            return not (comm is not None and comm.closed())
        except Exception:  # noqa: BLE001 - a test double
            return True

    def lost_with_scheduler(self, future=None) -> bool:
        """Whether a failed ``future`` (or submission) failed because the scheduler went away: the
        client cancelled it when the connection dropped or restarted, or is not connected now. The
        runner then never counts it as the chunk's failure."""
        exc = getattr(getattr(future, "_state", None), "exception", None)
        if getattr(exc, "reason", None) in ("scheduler-connection-lost", "scheduler-restart"):
            return True
        return not self.connected()

    def check(self) -> str | None:
        """None while the scheduler is there (or within the grace); else why the job must stop."""
        status = str(getattr(self.client, "status", "running"))
        if status in ("running", "newly-created") and self.connected():
            self.since = None
            return None
        if status in ("running", "newly-created"):
            status = "disconnected"
        now = self.clock()
        if self.since is None:
            self.since = now
            log.warning("lost the Dask scheduler %s (client %s); waiting up to %.0f s", self.address, status,
                        self.grace)
        if status in ("closing", "closed") or now - self.since >= self.grace:
            self.lost = True
            return (f"lost the Dask scheduler {self.address}: the client is {status} after "
                    f"{now - self.since:.0f} s without it; chunks in flight were not recorded as done and are "
                    f"computed when the job is resumed (mode = 'resume')")
        return None

    def _address(self) -> str:
        try:
            return str(self.client.scheduler.address)
        except Exception:  # noqa: BLE001 - a test double, or a client already closed
            return "(unknown address)"


def run_job(spec, *, prepared=None, client=None, scheduler: str | None = None, ledger: Ledger | None = None,
            progress: Callable[[Progress], None] | None = None, cancel: threading.Event | None = None,
            stop: threading.Event | None = None, max_in_flight: int | None = None, max_attempts: int = 3,
            policy: RetryPolicy | None = None, chunk_fn: Callable | None = None, n_workers: int | None = None,
            progress_interval: float = 0.5, clock: Callable[[], float] = time.monotonic,
            scheduler_grace: float = 10.0, scratch: bool = True, scratch_bytes: float | None = None,
            local: bool = True, memory_limit=None) -> JobReport:
    """Run one job to its end on Dask and return its report.

    ``prepared`` defaults to ``service.job.prepare_job(spec)`` and ``chunk_fn`` to
    ``workers.pipeline.run_chunk``. With neither ``client`` nor ``scheduler`` a LocalCluster
    of ``n_workers`` (default: one per core) single-threaded processes is started and closed;
    a small job (``service.cluster.SMALL_JOB_POINTS``) runs on ``n_workers`` threads of this
    process instead, unless ``local`` is false or ``memory_limit`` is given. ``memory_limit`` (bytes or "2GiB") is the
    LocalCluster's per-worker limit (Dask's default: the machine's memory shared out); a worker
    killed for memory is reported naming its chunk.
    ``cancel`` ends the job as ``cancelled``; ``stop`` halts it without a final state (the
    report's state stays ``running``) so that it can be resumed from ``ledger``. When the client
    loses its scheduler for ``scheduler_grace`` seconds (or closes), the job ends ``failed`` with a
    :class:`~pointmill.errors.ClusterError` naming the scheduler; chunks in flight are recorded
    cancelled, so the ledger resumes them later. With ``scratch`` (and the default ``chunk_fn``,
    and an output on a file system), each file feeding several chunks is decoded once into a
    scratch store beside the output (:mod:`service.prepass`), holding at most ``scratch_bytes``
    of blocks waiting to be read.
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

    made_here = None
    with output_lock(getattr(spec, "output", None)), contextlib.ExitStack() as cleanup:
        if client is None:
            from .cluster import local_options

            # a memory limit asks for worker processes a nanny restarts: never threads of this process
            opts = local_options(prepared, n_workers) if scheduler is None and local and memory_limit is None else {}
            if memory_limit is not None and scheduler is None:
                opts["memory_limit"] = memory_limit
            client = connect(cleanup, scheduler, opts.pop("n_workers", n_workers), **opts)
            if scheduler is None:
                from .cluster import describe_local

                made_here = describe_local(opts, n_workers)
        from .cluster import watch_memory_kills

        watch_memory_kills(client)
        window = max_in_flight or default_window(client)
        total = getattr(prepared, "total", None)
        machine = JobMachine(window=window, policy=policy, total=total,
                             warnings=len(getattr(prepared, "lost_files", None) or []))
        drv = _Driver(prepared=prepared, client=client, ledger=ledger, chunk_fn=chunk_fn, machine=machine,
                      progress=progress, cancel=cancel, stop=stop, progress_interval=progress_interval,
                      clock=clock, resize=max_in_flight is None, scheduler_grace=scheduler_grace)
        cleanup.callback(drv.attempts.close)
        attach_prepass(drv, prepared, cleanup, enabled=default_fn and scratch, budget=scratch_bytes)
        try:
            drv.run()
        except Exception as exc:  # the task stream or the cluster failed: the job fails, in-flight work stops
            if isinstance(exc, ClusterError):  # the scheduler went away: the message says it all (-v: traceback)
                log.error("job aborted: %s", exc, exc_info=log.isEnabledFor(logging.INFO))
            else:
                log.exception("job aborted")
            if not machine.finished:
                try:
                    drv.apply(machine.handle(Abort(clock(), f"{type(exc).__name__}: {exc}")))
                except Exception:  # noqa: BLE001 - the cluster may be gone; the state is decided anyway
                    log.exception("while aborting")
                    drv.final = FinishJob(JobState.FAILED, f"{type(exc).__name__}: {exc}")
        report = drv.report()
        drv.reading_report(report)
        if made_here is not None:
            report.extras["local_cluster"] = made_here
        if drv.watch.lost:  # nothing more can run on this client: the overviews wait for the resumed job
            return report
        finish = getattr(prepared, "finish", None)  # the mosaic's overviews, after every tile is written
        if finish is not None and report.state.wrote_mosaic:
            try:
                report.extras["overviews"] = finish(client)
            except Exception as exc:  # noqa: BLE001 - the tiles are written; the job fails naming the step
                if _lost_scheduler(exc) or not drv.watch.connected():
                    msg = (f"lost the Dask scheduler {drv.watch.address} while building the overviews: every "
                           f"tile is written and recorded as done; the overviews are built when the job is "
                           f"resumed (mode = 'resume')")
                    log.error("%s", msg)
                    report.state, report.error = JobState.FAILED, msg
                else:
                    log.exception("overviews failed")
                    report.state, report.error = JobState.FAILED, f"overviews: {type(exc).__name__}: {exc}"
        return report


def _lost_scheduler(exc: BaseException) -> bool:
    """Whether ``exc`` (a future's, or Dask's ``FuturesCancelledError`` over several) says the
    client cancelled the work because its scheduler went away."""
    reasons = ("scheduler-connection-lost", "scheduler-restart")
    if getattr(exc, "reason", None) in reasons:
        return True
    groups = getattr(exc, "error_groups", None) or ()
    return any(getattr(g, "reason", None) in reasons for g in groups)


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


def _file_points(task, path) -> int:
    """The points the catalogue lists for ``path`` among ``task``'s files (0 when unknown)."""
    for f in getattr(task, "files", ()) or ():
        if str(getattr(f, "path", "")) == str(path):
            return int(getattr(f, "point_count", 0) or 0)
    return 0


def _chunk_of(task_key: str) -> str | None:
    """The chunk key (``t_I_J``) inside a chunk task's Dask key ``pointmill-TOKEN-t_I_J-ATTEMPT``."""
    import re

    m = re.match(r"^pointmill-[0-9a-f]+-(t_-?\d+_-?\d+)-\d+(?:r\d+)?$", str(task_key))
    return m.group(1) if m else None
