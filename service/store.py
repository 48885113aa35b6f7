"""The durable store of jobs and of each job's per-chunk ledger: the interface, its records,
and an in-memory double for unit tests. The SQLite backend lives in :mod:`service.sqlstore`,
the PostgreSQL one in :mod:`service.pgstore` (each holds all of its SQL); their shared
logic is :mod:`service.sqlbase`.

A job is ``queued`` → ``running`` → one of ``succeeded``, ``succeeded_with_warnings`` (every
tile written, some input points left out: see the report's ``lost_files``), ``partial``,
``failed``, ``cancelled``. Two jobs that are queued or running at the same time may not write the
same output: :meth:`Store.create_job` and :meth:`Store.claim` refuse with
:class:`~service.errors.OutputBusyError`.

The ledger holds one row per chunk that was ever submitted: state, attempts (counted over
every run of the job, so a resumed job shows which chunks were recomputed), the worker,
the input fingerprint, timings, points and the last error. A chunk is ``done`` only once
its task has returned, which is after its tile was written.
"""
from __future__ import annotations

import abc
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterable, Sequence

from .errors import JobNotFoundError, JobStateError, OutputBusyError
from .machine import ChunkState, JobState

ACTIVE = (JobState.QUEUED, JobState.RUNNING)

# allowed state changes; anything else is a JobStateError
TRANSITIONS: dict[JobState, set[JobState]] = {
    JobState.QUEUED: {JobState.RUNNING, JobState.CANCELLED, JobState.FAILED},
    JobState.RUNNING: {JobState.SUCCEEDED, JobState.SUCCEEDED_WITH_WARNINGS, JobState.PARTIAL, JobState.FAILED,
                       JobState.CANCELLED, JobState.QUEUED},
}


def normalise_output(output: str) -> str:
    """One spelling per output location, so that two specs naming it differently conflict."""
    if "://" in output:
        return output.rstrip("/")
    return str(Path(output).expanduser().resolve())


def new_job_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S-", time.gmtime()) + uuid.uuid4().hex[:8]


@dataclass
class JobRecord:
    id: str
    spec: dict
    state: JobState
    output: str
    name: str | None = None
    created_at: float = 0.0
    started_at: float | None = None
    finished_at: float | None = None
    progress: dict = field(default_factory=dict)
    error: str | None = None
    report: dict | None = None
    cancel_requested: bool = False
    schedule: str | None = None
    owner: str | None = None
    runs: int = 0  # how many times a runner picked it up (> 1 after a resume)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["state"] = self.state.value
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "JobRecord":
        d = dict(d)
        d["state"] = JobState(d["state"])
        return cls(**d)


@dataclass
class ChunkRecord:
    key: str
    state: ChunkState
    attempts: int = 0
    worker: str | None = None
    fingerprint: str | None = None
    points: int = 0
    seconds: float | None = None
    timings: dict = field(default_factory=dict)
    error: str | None = None
    updated_at: float = 0.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["state"] = self.state.value
        return d


class Ledger(abc.ABC):
    """The per-chunk ledger of one job."""

    @abc.abstractmethod
    def lookup(self, keys: Sequence[str]) -> dict[str, ChunkRecord]:
        """Records of those of ``keys`` that have one."""

    @abc.abstractmethod
    def start(self, key: str, fingerprint: str | None) -> int:
        """Record a submission: state running, attempts + 1. Returns the new attempt count."""

    @abc.abstractmethod
    def finish(self, key: str, state: ChunkState, *, worker: str | None = None, points: int = 0,
               seconds: float | None = None, timings: dict | None = None, error: str | None = None) -> None:
        """Record the outcome of an attempt (done, empty, failed, retrying...)."""

    @abc.abstractmethod
    def mark(self, key: str, state: ChunkState, error: str | None = None) -> None:
        """Change a chunk's state only (cancelled, pending after a shutdown...)."""

    @abc.abstractmethod
    def counts(self) -> dict[str, int]:
        """Number of chunks in each state."""

    @abc.abstractmethod
    def chunks(self, state: ChunkState | None = None, limit: int | None = None) -> list[ChunkRecord]:
        """Chunk records, in key order, optionally of one state."""


class Store(abc.ABC):
    """Jobs and their ledgers. Implementations are thread-safe."""

    @abc.abstractmethod
    def create_job(self, spec: dict, *, output: str, name: str | None = None, schedule: str | None = None,
                   owner: str | None = None) -> JobRecord:
        """Queue a new job; refuses (OutputBusyError) when an active job writes ``output``."""

    @abc.abstractmethod
    def get_job(self, job_id: str) -> JobRecord:
        """The job, or JobNotFoundError."""

    @abc.abstractmethod
    def list_jobs(self, states: Iterable[JobState] | None = None, limit: int = 100) -> list[JobRecord]:
        """Newest first."""

    @abc.abstractmethod
    def claim(self, job_id: str | None = None) -> JobRecord | None:
        """Move the oldest queued job (or ``job_id``) to running and return it; None if none.

        A job that is already ``running`` (being resumed) is returned as it is.
        """

    @abc.abstractmethod
    def set_state(self, job_id: str, state: JobState, *, error: str | None = None,
                  report: dict | None = None) -> JobRecord:
        """Change the state, enforcing :data:`TRANSITIONS`."""

    @abc.abstractmethod
    def set_progress(self, job_id: str, progress: dict) -> None:
        """Store the latest progress snapshot."""

    @abc.abstractmethod
    def request_cancel(self, job_id: str) -> JobRecord:
        """A queued job is cancelled at once; a running one is flagged for its runner."""

    @abc.abstractmethod
    def ledger(self, job_id: str) -> Ledger:
        """The job's chunk ledger."""

    @abc.abstractmethod
    def get_meta(self, key: str) -> str | None:
        """Small service state (e.g. the last time a schedule fired)."""

    @abc.abstractmethod
    def set_meta(self, key: str, value: str) -> None: ...

    def close(self) -> None:
        pass


# -- in-memory double -----------------------------------------------------------------
class MemoryLedger(Ledger):
    def __init__(self):
        self._rows: dict[str, ChunkRecord] = {}
        self._lock = threading.Lock()

    def lookup(self, keys):
        with self._lock:
            return {k: replace(self._rows[k]) for k in keys if k in self._rows}

    def start(self, key, fingerprint):
        with self._lock:
            row = self._rows.get(key) or ChunkRecord(key, ChunkState.PENDING)
            row.state = ChunkState.RUNNING
            row.attempts += 1
            row.fingerprint = fingerprint
            row.error = None
            row.updated_at = time.time()
            self._rows[key] = row
            return row.attempts

    def finish(self, key, state, *, worker=None, points=0, seconds=None, timings=None, error=None):
        with self._lock:
            row = self._rows.setdefault(key, ChunkRecord(key, state))
            row.state = ChunkState(state)
            row.worker = worker or row.worker
            row.points = int(points)
            row.seconds = seconds
            row.timings = dict(timings or {})
            row.error = error
            row.updated_at = time.time()

    def mark(self, key, state, error=None):
        with self._lock:
            row = self._rows.setdefault(key, ChunkRecord(key, state))
            row.state = ChunkState(state)
            if error is not None:
                row.error = error
            row.updated_at = time.time()

    def counts(self):
        with self._lock:
            out: dict[str, int] = {}
            for r in self._rows.values():
                out[r.state.value] = out.get(r.state.value, 0) + 1
            return out

    def chunks(self, state=None, limit=None):
        with self._lock:
            rows = sorted((r for r in self._rows.values() if state is None or r.state == state),
                          key=lambda r: r.key)
            return [replace(r) for r in rows[:limit]]


class MemoryStore(Store):
    def __init__(self):
        self._jobs: dict[str, JobRecord] = {}
        self._ledgers: dict[str, MemoryLedger] = {}
        self._meta: dict[str, str] = {}
        self._lock = threading.RLock()

    def _busy(self, output: str, but: str | None = None) -> JobRecord | None:
        for j in self._jobs.values():
            if j.output == output and j.state in ACTIVE and j.id != but:
                return j
        return None

    def create_job(self, spec, *, output, name=None, schedule=None, owner=None):
        output = normalise_output(output)
        with self._lock:
            other = self._busy(output)
            if other is not None:
                raise OutputBusyError(output, other.id)
            job = JobRecord(new_job_id(), dict(spec), JobState.QUEUED, output, name=name,
                            created_at=time.time(), schedule=schedule, owner=owner)
            self._jobs[job.id] = job
            self._ledgers[job.id] = MemoryLedger()
            return replace(job)

    def get_job(self, job_id):
        with self._lock:
            if job_id not in self._jobs:
                raise JobNotFoundError(job_id)
            return replace(self._jobs[job_id])

    def list_jobs(self, states=None, limit=100):
        with self._lock:
            states = set(states) if states is not None else None
            jobs = [j for j in self._jobs.values() if states is None or j.state in states]
            jobs.sort(key=lambda j: (j.created_at, j.id), reverse=True)
            return [replace(j) for j in jobs[:limit]]

    def claim(self, job_id=None):
        with self._lock:
            if job_id is None:
                queued = sorted((j for j in self._jobs.values() if j.state is JobState.QUEUED),
                                key=lambda j: (j.created_at, j.id))
                if not queued:
                    return None
                job = queued[0]
            else:
                job = self._jobs.get(job_id)
                if job is None:
                    raise JobNotFoundError(job_id)
                if job.state.terminal:
                    return None
            job.state = JobState.RUNNING
            job.started_at = job.started_at or time.time()
            job.runs += 1
            return replace(job)

    def set_state(self, job_id, state, *, error=None, report=None):
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise JobNotFoundError(job_id)
            state = JobState(state)
            if state is not job.state and state not in TRANSITIONS.get(job.state, set()):
                raise JobStateError(f"job {job_id} is {job.state.value}; it cannot become {state.value}")
            job.state = state
            if error is not None:
                job.error = error
            if report is not None:
                job.report = report
            if state.terminal:
                job.finished_at = time.time()
            return replace(job)

    def set_progress(self, job_id, progress):
        with self._lock:
            self._jobs[job_id].progress = dict(progress)

    def request_cancel(self, job_id):
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise JobNotFoundError(job_id)
            if job.state.terminal:
                raise JobStateError(f"job {job_id} is already {job.state.value}")
            job.cancel_requested = True
            if job.state is JobState.QUEUED:
                job.state = JobState.CANCELLED
                job.finished_at = time.time()
            return replace(job)

    def ledger(self, job_id):
        with self._lock:
            if job_id not in self._ledgers:
                raise JobNotFoundError(job_id)
            return self._ledgers[job_id]

    def get_meta(self, key):
        with self._lock:
            return self._meta.get(key)

    def set_meta(self, key, value):
        with self._lock:
            self._meta[key] = value


def open_store(url: str | Path | None) -> Store:
    """``None`` or ``":memory:"`` → MemoryStore; a path or ``sqlite:///path`` → SQLiteStore;
    ``postgresql://...`` (or ``postgres://``) → PostgresStore."""
    if url is None or str(url) == ":memory:":
        return MemoryStore()
    s = str(url)
    if s.startswith(("postgresql://", "postgres://")):
        from .pgstore import PostgresStore

        return PostgresStore(s)
    if s.startswith("sqlite:///"):
        s = s[len("sqlite:///"):]
    elif "://" in s:
        raise ValueError(f"unsupported store URL {url!r} (a SQLite path, sqlite:///PATH or postgresql://...)")
    from .sqlstore import SQLiteStore

    return SQLiteStore(s)


__all__ = ["ChunkRecord", "JobRecord", "Ledger", "MemoryLedger", "MemoryStore", "Store", "open_store",
           "normalise_output", "TRANSITIONS", "ACTIVE", "JobState", "ChunkState"]
