"""The job report: what a run computed, skipped and failed, and what the prepared job adds
(layout, transformations, quarantined files). Stored in the mosaic and the service's store."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from .machine import JobState

MAX_REPORTED_FAILURES = 1000
MAX_REPORTED_WARNINGS = 1000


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
    retries: int
    failures: list[dict] = field(default_factory=list)  # key, error, type, attempts, worker, file
    skipped_files: list[dict] = field(default_factory=list)  # chunk, path, reason
    warnings: list[dict] = field(default_factory=list)  # chunk, message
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
