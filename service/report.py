"""The job report: what a run computed, skipped and failed, and what the prepared job adds
(layout, transformations, quarantined files). Stored in the mosaic and the service's store."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from .machine import JobState

MAX_REPORTED_FAILURES = 1000
MAX_REPORTED_WARNINGS = 1000
MAX_REPORTED_LOST = 1000

#: ``pointmill run`` / ``submit --wait`` exit codes by final state (2: an error before any work,
#: 130: interrupted); anything not listed (partial, failed, cancelled) exits 1
EXIT_CODES = {JobState.SUCCEEDED: 0, JobState.SUCCEEDED_WITH_WARNINGS: 3}


def exit_code(state) -> int:
    """The exit code of a job that ended in ``state`` (a :class:`JobState` or its value)."""
    try:
        return EXIT_CODES.get(JobState(state), 1)
    except ValueError:
        return 1


@dataclass
class JobReport:
    state: JobState
    error: str | None
    total: int
    done: int  # computed in this run and not empty
    empty: int
    skipped: int  # already done before this run (resume)
    failed: int
    points: int
    elapsed: float
    points_per_s: float
    retries: int  # every attempt after a chunk's first: failed ones retried, and those lost with a worker
    failures: list[dict] = field(default_factory=list)  # key, error, type, attempts, worker, file
    skipped_files: list[dict] = field(default_factory=list)  # chunk, path, reason
    warnings: list[dict] = field(default_factory=list)  # chunk, message
    # files whose points are missing from the mosaic, in part or whole: path, stage (scan: quarantined;
    # plan: set aside when the job was prepared; read: points left out while decoding), kind, points
    # (the header's count, or the most one chunk left out), reason, chunks (read: how many reported it)
    lost_files: list[dict] = field(default_factory=list)
    lost_attempts: int = 0  # attempts lost with a worker that died while running them (also in ``retries``)
    lost_seconds: float = 0.0  # time those attempts had run when their worker died
    timings: dict[str, float] = field(default_factory=dict)  # summed over chunks, per stage
    workers: dict[str, int] = field(default_factory=dict)  # chunks computed per worker
    extras: dict[str, Any] = field(default_factory=dict)  # from the prepared job

    @property
    def complete(self) -> int:
        return self.done + self.empty + self.skipped

    def to_dict(self) -> dict:
        d = asdict(self)
        d["state"] = self.state.value
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "JobReport":
        d = dict(d)
        d["state"] = JobState(d["state"])
        return cls(**d)
