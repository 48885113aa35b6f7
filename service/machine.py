"""The job's decision logic as a pure state machine: events in, actions out.

The machine never touches Dask, the clock or the store. The runner (:mod:`service.runner`)
feeds it events (a chunk finished, a chunk failed, the user cancelled, time passed) and
carries out the actions it returns (submit this chunk, record that one, finish the job).
Because it is pure it is tested exhaustively without a cluster (``tests/test_machine.py``).

Policy
------
- At most ``window`` chunks are in flight; new chunks are pulled from the job's task
  stream only as slots free up (:class:`RequestTasks`), so a job of 10^6 chunks never
  holds more than a window of tasks in memory.
- A chunk that fails with a retryable error is retried after an exponential backoff
  (``base_delay * factor ** (attempt - 1)``, capped at ``max_delay``) until it has had
  ``max_attempts`` attempts; a non-retryable error (a corrupt file, a bad option) fails
  it at once. Due retries go before chunks never tried.
- The job ends ``succeeded`` when every chunk is done (or was already done, or empty) and
  no input point was lost; ``succeeded_with_warnings`` when every chunk is done but points
  of some file were left out (the job started with ``warnings``: files set aside when it
  was prepared, or a :class:`ChunkDone` reported some); ``partial`` when some chunks failed and others succeeded, ``failed``
  when no chunk succeeded, and ``cancelled`` on :class:`Cancel`. :class:`Shutdown` stops
  the job without a final state so the service resumes it on restart.
"""
from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass, field
from enum import Enum


class JobState(str, Enum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    SUCCEEDED_WITH_WARNINGS = "succeeded_with_warnings"  # every tile written, but some input points left out
    PARTIAL = "partial"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        return self not in (JobState.QUEUED, JobState.RUNNING)

    @property
    def wrote_mosaic(self) -> bool:
        """Ended with every tile, or some, written: the mosaic exists and has a report."""
        return self in (JobState.SUCCEEDED, JobState.SUCCEEDED_WITH_WARNINGS, JobState.PARTIAL)


class ChunkState(str, Enum):
    PENDING = "pending"
    RUNNING = "running"
    RETRYING = "retrying"
    DONE = "done"
    EMPTY = "empty"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def complete(self) -> bool:
        """Done for good: a resumed job does not recompute it."""
        return self in (ChunkState.DONE, ChunkState.EMPTY)


# -- events ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Start:
    now: float


@dataclass(frozen=True)
class TasksFed:
    """The runner's answer to :class:`RequestTasks`: new chunk keys (never tried in this
    run), ``skipped`` chunks already complete in the ledger, and whether the stream ended."""

    now: float
    keys: tuple[str, ...] = ()
    skipped: int = 0
    exhausted: bool = False


@dataclass(frozen=True)
class ChunkDone:
    key: str
    now: float
    points: int = 0
    empty: bool = False
    warnings: int = 0  # data warnings: input files whose points this chunk left out, in part or whole


@dataclass(frozen=True)
class ChunkFailed:
    key: str
    now: float
    error: str
    retryable: bool = True


@dataclass(frozen=True)
class Cancel:
    now: float
    reason: str = "cancelled"


@dataclass(frozen=True)
class Shutdown:
    """Stop without finishing: the job stays ``running`` in the store and is resumed later."""

    now: float


@dataclass(frozen=True)
class Abort:
    """A job-level failure (the cluster is gone, the task stream raised...)."""

    now: float
    error: str


@dataclass(frozen=True)
class Tick:
    now: float


@dataclass(frozen=True)
class Resize:
    """The cluster grew or shrank: a new in-flight bound."""

    now: float
    window: int


Event = Start | TasksFed | ChunkDone | ChunkFailed | Cancel | Shutdown | Abort | Tick | Resize


# -- actions --------------------------------------------------------------------------
@dataclass(frozen=True)
class RequestTasks:
    """Pull up to ``n`` more chunks from the task stream and answer with :class:`TasksFed`."""

    n: int


@dataclass(frozen=True)
class Submit:
    key: str
    attempt: int  # 1-based, counted within this run


@dataclass(frozen=True)
class Retry:
    """``key`` failed on attempt ``attempt - 1``; it is resubmitted at time ``at``."""

    key: str
    attempt: int
    at: float
    error: str


@dataclass(frozen=True)
class MarkChunk:
    key: str
    state: ChunkState
    attempt: int = 0
    error: str | None = None


@dataclass(frozen=True)
class CancelChunks:
    keys: tuple[str, ...]


@dataclass(frozen=True)
class FinishJob:
    state: JobState
    error: str | None = None


@dataclass(frozen=True)
class Halt:
    """Stopped by :class:`Shutdown`; no final state is recorded."""


Action = RequestTasks | Submit | Retry | MarkChunk | CancelChunks | FinishJob | Halt


@dataclass(frozen=True)
class RetryPolicy:
    max_attempts: int = 3
    base_delay: float = 1.0
    factor: float = 2.0
    max_delay: float = 60.0
    max_failed: int | None = None  # abort the job once this many chunks failed for good

    def __post_init__(self):
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be at least 1")
        if self.base_delay < 0 or self.factor < 1 or self.max_delay < 0:
            raise ValueError("backoff needs base_delay >= 0, factor >= 1, max_delay >= 0")

    def delay(self, failed_attempt: int) -> float:
        """Wait before the attempt after ``failed_attempt`` (1-based)."""
        return min(self.max_delay, self.base_delay * self.factor ** (failed_attempt - 1))


@dataclass
class Counts:
    total: int | None = None  # None until known
    done: int = 0
    empty: int = 0
    skipped: int = 0  # already complete in the ledger when the run started
    failed: int = 0
    running: int = 0
    retrying: int = 0
    pending: int = 0
    retries: int = 0  # resubmissions so far
    points: int = 0

    @property
    def complete(self) -> int:
        return self.done + self.empty + self.skipped

    @property
    def finished(self) -> int:
        return self.complete + self.failed


@dataclass
class JobMachine:
    """Decision logic of one job run. Call :meth:`handle` with each event."""

    window: int
    policy: RetryPolicy = field(default_factory=RetryPolicy)
    total: int | None = None
    warnings: int = 0  # data warnings known before any chunk ran (files set aside when the job was prepared)

    def __post_init__(self):
        if self.window < 1:
            raise ValueError("window (max in flight) must be at least 1")
        self.state = JobState.QUEUED
        self.error: str | None = None
        self._warnings = int(self.warnings)
        self.failures: dict[str, str] = {}  # key -> last error, for chunks failed for good
        self._pending: deque[str] = deque()
        self._in_flight: set[str] = set()
        self._waiting: list[tuple[float, int, str]] = []  # (at, seq, key) heap
        self._attempts: dict[str, int] = {}  # live chunks only
        self._seq = 0
        self._exhausted = False
        self._awaiting_feed = False
        self._halted = False
        self._counts = Counts(total=self.total)

    # -- queries ------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.state.terminal or self._halted

    @property
    def in_flight(self) -> frozenset[str]:
        return frozenset(self._in_flight)

    def next_deadline(self) -> float | None:
        """When the earliest waiting retry becomes due (for the runner's wait timeout)."""
        return self._waiting[0][0] if self._waiting else None

    def counts(self) -> Counts:
        c = self._counts
        return Counts(total=c.total, done=c.done, empty=c.empty, skipped=c.skipped, failed=c.failed,
                      running=len(self._in_flight), retrying=len(self._waiting),
                      pending=len(self._pending), retries=c.retries, points=c.points)

    # -- transitions --------------------------------------------------------------------
    def handle(self, event: Event) -> list[Action]:
        if self.finished:
            return []
        handler = getattr(self, f"_on_{type(event).__name__}")
        return handler(event)

    def _on_Start(self, ev: Start) -> list[Action]:
        if self.state is not JobState.QUEUED:
            return []
        self.state = JobState.RUNNING
        return self._fill()

    def _on_TasksFed(self, ev: TasksFed) -> list[Action]:
        self._awaiting_feed = False
        self._counts.skipped += ev.skipped
        for key in ev.keys:
            if key in self._attempts:
                raise ValueError(f"chunk {key!r} fed twice")
            self._attempts[key] = 0
            self._pending.append(key)
        if ev.exhausted:
            self._exhausted = True
            seen = self._counts.finished + len(self._attempts)
            if self._counts.total is None or self._counts.total != seen:
                self._counts.total = seen
        return self._fill()

    def _on_ChunkDone(self, ev: ChunkDone) -> list[Action]:
        if ev.key not in self._in_flight:
            return []
        self._in_flight.discard(ev.key)
        attempt = self._attempts.pop(ev.key)
        if ev.empty:
            self._counts.empty += 1
        else:
            self._counts.done += 1
        self._counts.points += int(ev.points)
        self._warnings += int(ev.warnings)
        state = ChunkState.EMPTY if ev.empty else ChunkState.DONE
        return [MarkChunk(ev.key, state, attempt), *self._fill()]

    def _on_ChunkFailed(self, ev: ChunkFailed) -> list[Action]:
        if ev.key not in self._in_flight:
            return []
        self._in_flight.discard(ev.key)
        attempt = self._attempts[ev.key]
        if ev.retryable and attempt < self.policy.max_attempts:
            at = ev.now + self.policy.delay(attempt)
            self._seq += 1
            heapq.heappush(self._waiting, (at, self._seq, ev.key))
            self._counts.retries += 1
            return [Retry(ev.key, attempt + 1, at, ev.error), *self._fill()]
        del self._attempts[ev.key]
        self._counts.failed += 1
        self.failures[ev.key] = ev.error
        out: list[Action] = [MarkChunk(ev.key, ChunkState.FAILED, attempt, ev.error)]
        mf = self.policy.max_failed
        if mf is not None and self._counts.failed >= mf:
            return out + self._stop(JobState.FAILED, f"{self._counts.failed} chunks failed (limit {mf}); "
                                                     f"last: {ev.key}: {ev.error}")
        return out + self._fill()

    def _on_Tick(self, ev: Tick) -> list[Action]:
        due = []
        while self._waiting and self._waiting[0][0] <= ev.now:
            due.append(heapq.heappop(self._waiting)[2])
        # due retries go before chunks never tried, oldest first
        self._pending.extendleft(reversed(due))
        return self._fill()

    def _on_Resize(self, ev: Resize) -> list[Action]:
        if ev.window < 1:
            raise ValueError("window must be at least 1")
        self.window = ev.window
        return self._fill()

    def _on_Cancel(self, ev: Cancel) -> list[Action]:
        return self._stop(JobState.CANCELLED, ev.reason)

    def _on_Abort(self, ev: Abort) -> list[Action]:
        return self._stop(JobState.FAILED, ev.error)

    def _on_Shutdown(self, ev: Shutdown) -> list[Action]:
        out: list[Action] = []
        if self._in_flight:
            out.append(CancelChunks(tuple(sorted(self._in_flight))))
        out += [MarkChunk(k, ChunkState.PENDING, self._attempts[k]) for k in sorted(self._in_flight)]
        self._in_flight.clear()
        self._halted = True
        return out + [Halt()]

    # -- helpers ------------------------------------------------------------------------
    def _stop(self, state: JobState, error: str | None) -> list[Action]:
        out: list[Action] = []
        live = sorted(self._in_flight)
        if live:
            out.append(CancelChunks(tuple(live)))
        waiting = sorted(k for _, _, k in self._waiting)
        for k in live + waiting:
            out.append(MarkChunk(k, ChunkState.CANCELLED, self._attempts[k]))
        self._in_flight.clear()
        self._waiting.clear()
        self._pending.clear()
        self.state = state
        self.error = error
        return out + [FinishJob(state, error)]

    def _fill(self) -> list[Action]:
        if self.state is not JobState.RUNNING:
            return []
        out: list[Action] = []
        while self._pending and len(self._in_flight) < self.window:
            key = self._pending.popleft()
            self._attempts[key] += 1
            self._in_flight.add(key)
            out.append(Submit(key, self._attempts[key]))
        free = self.window - len(self._in_flight) - len(self._pending)
        if free > 0 and not self._exhausted and not self._awaiting_feed:
            self._awaiting_feed = True
            out.append(RequestTasks(free))
        if self._exhausted and not (self._pending or self._in_flight or self._waiting):
            c = self._counts
            if c.failed and not c.complete:
                self.state = JobState.FAILED
                self.error = f"all {c.failed} chunks failed"
            elif c.failed:
                self.state = JobState.PARTIAL
                self.error = f"{c.failed} of {c.total} chunks failed"
            elif self._warnings:
                self.state = JobState.SUCCEEDED_WITH_WARNINGS
                self.error = (f"every tile was written, with {self._warnings} data warning(s): input points left "
                              f"out (the report's lost_files)")
            else:
                self.state = JobState.SUCCEEDED
            out.append(FinishJob(self.state, self.error))
        return out
