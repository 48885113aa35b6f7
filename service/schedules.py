"""Scheduled batch jobs: cron expressions from the service config, each run an ordinary job.

A schedule names a job (a job file, or an inline spec), optionally folders to rescan into
the job's catalogue first, and whether to run it incrementally (only the tiles touched by
files that changed in the latest scan). When it fires, the service rescans, then submits
the job to its own store like any other submission: it is listed by ``GET /jobs`` and
``pointmill jobs``, with ``schedule`` set to the schedule's name.

Missed runs
-----------
The store remembers, per schedule, the last slot it handled. At every tick the scheduler
looks at the slots between that one and now:

- the latest due slot is **on time** if now is within ``misfire_grace`` seconds of it
  (60 s by default): the job is submitted;
- otherwise it was **missed** (the service was down or busy past the slot). With
  ``missed = "run_once"`` (the default) the job is submitted once, now, however many slots
  were missed; with ``missed = "skip"`` nothing is submitted and the schedule waits for
  its next slot.

Either way the slots are consumed: a schedule never runs more than once per tick to catch
up. A schedule seen for the first time starts from now (it does not fire for slots before
it existed). A fire whose output is still being written by the previous run is skipped and
logged (:class:`~service.errors.OutputBusyError`), not queued behind it.

Nothing silent
--------------
A cron expression that never fires (``0 0 30 2 *``, 30 February) is refused when the config
is read. Whatever goes wrong with one schedule (its job file vanished, its rescan failed,
the store hiccupped) is recorded as that schedule's error and the others go on; the
thread's loop itself survives any exception, and :meth:`Scheduler.health` says whether
it is alive (its last tick is recent), with each schedule's last and next run.
"""
from __future__ import annotations

import json
import logging
import re
import threading
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from typing import Callable, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from croniter import CroniterBadDateError, croniter
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

log = logging.getLogger(__name__)


class ScheduleSpec(BaseModel):
    """One ``[[schedules]]`` entry of the service config."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., description="unique name; letters, digits, '.', '_' and '-'")
    cron: str = Field(..., description="cron expression (5 fields: minute hour day month weekday)")
    job: str | None = Field(None, description="job file (TOML) to submit")
    spec: dict | None = Field(None, description="inline job spec, instead of a job file")
    rescan: list[str] = Field(default_factory=list, description="folders/files to rescan into the catalogue first")
    assume_crs: str | None = Field(None, description="CRS for rescanned files that carry none")
    incremental: bool = Field(False, description="process only the tiles touched by the latest scan's changes")
    missed: Literal["run_once", "skip"] = Field("run_once", description="policy for slots missed while down")
    timezone: str = Field("UTC", description="time zone the cron expression is read in")
    enabled: bool = True

    @field_validator("name")
    @classmethod
    def _name(cls, v):
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", v):
            raise ValueError(f"schedule name {v!r} may hold only letters, digits, '.', '_' and '-'")
        return v

    @field_validator("cron")
    @classmethod
    def _cron(cls, v):
        if not croniter.is_valid(v):
            raise ValueError(f"invalid cron expression {v!r}")
        try:
            croniter(v, datetime.now(ZoneInfo("UTC")), ret_type=datetime).get_next()
        except CroniterBadDateError:
            raise ValueError(f"cron expression {v!r} never fires (no such date, e.g. 30 February or "
                             f"31 April)") from None
        return v

    @field_validator("timezone")
    @classmethod
    def _tz(cls, v):
        try:
            ZoneInfo(v)
        except (ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"unknown time zone {v!r}") from None
        return v

    @model_validator(mode="after")
    def _one_job(self):
        if (self.job is None) == (self.spec is None):
            raise ValueError("a schedule names either 'job' (a job file) or 'spec' (inline), not both or neither")
        return self

    def job_spec(self) -> dict:
        """The validated job spec to submit (JSON-able), incremental if asked."""
        from .spec import JobSpec

        spec = JobSpec.from_toml(self.job) if self.job else JobSpec.parse(self.spec, source=f"schedule {self.name}")
        if self.incremental:
            spec = spec.model_copy(update={"mode": "incremental"})
        return spec.model_dump(mode="json")

    # -- time ----------------------------------------------------------------------------
    def _dt(self, ts: float) -> datetime:
        return datetime.fromtimestamp(ts, ZoneInfo(self.timezone))

    def next_after(self, ts: float) -> float:
        """The first slot strictly after ``ts``."""
        return croniter(self.cron, self._dt(ts), ret_type=datetime).get_next().timestamp()

    def latest_at_or_before(self, ts: float) -> float:
        return croniter(self.cron, self._dt(ts + 1e-3), ret_type=datetime).get_prev().timestamp()


@dataclass
class Firing:
    """What the scheduler did about one schedule at one tick."""

    schedule: str
    slot: float  # the cron slot handled
    at: float  # when
    outcome: Literal["submitted", "skipped", "error"]
    late: bool  # the slot was missed (beyond the grace period)
    missed_slots: int  # slots coalesced into this one (0 when on time)
    job_id: str | None = None
    error: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


SubmitFn = Callable[[ScheduleSpec, float], str]


class Scheduler:
    """Fires schedules; the store remembers the last slot of each across restarts."""

    def __init__(self, schedules: list[ScheduleSpec], store, submit: SubmitFn, *,
                 clock: Callable[[], float] = time.time, grace: float = 60.0):
        names = [s.name for s in schedules]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            from .errors import ScheduleError

            raise ScheduleError(f"schedule name(s) {dup} used twice")
        self.schedules = list(schedules)
        self.store = store
        self.submit = submit
        self.clock = clock
        self.grace = grace
        self.history: list[Firing] = []
        self.errors: dict[str, str] = {}  # schedule -> its latest error, until it fires cleanly
        self.last_tick: float | None = None
        self.max_sleep = 30.0
        self.thread: threading.Thread | None = None  # the service's scheduler thread, once started

    def _key(self, s: ScheduleSpec) -> str:
        return f"schedule:{s.name}:last"

    def last(self, s: ScheduleSpec) -> float | None:
        v = self.store.get_meta(self._key(s))
        return None if v is None else float(v)

    def tick(self, now: float | None = None) -> list[Firing]:
        """Fire every schedule that is due. One schedule's failure is recorded as its own
        ``error`` firing (and in :attr:`errors`); it never stops the others."""
        now = self.clock() if now is None else now
        self.last_tick = now
        out = []
        for s in self.schedules:
            if not s.enabled:
                continue
            try:
                f = self._tick_one(s, now)
            except Exception as exc:  # noqa: BLE001 - the store, the clock, croniter...
                log.exception("schedule %s: tick failed", s.name)
                f = Firing(s.name, now, now, "error", False, 0, error=f"{type(exc).__name__}: {exc}")
                self.errors[s.name] = f.error
                self.history.append(f)
            if f is not None:
                out.append(f)
        return out

    def _tick_one(self, s: ScheduleSpec, now: float) -> Firing | None:
        last = self.last(s)
        if last is None:  # new schedule: start from now
            self.store.set_meta(self._key(s), repr(now))
            return None
        if s.next_after(last) > now:
            return None
        latest = s.latest_at_or_before(now)
        missed = self._count_between(s, last, latest)
        late = now - latest > self.grace
        self.store.set_meta(self._key(s), repr(latest))  # consumed whatever happens next
        if late and s.missed == "skip":
            f = Firing(s.name, latest, now, "skipped", True, missed, error="missed while the service was down")
        else:
            try:
                job_id = self.submit(s, latest)
                f = Firing(s.name, latest, now, "submitted", late, missed if late else 0, job_id=job_id)
            except Exception as exc:  # noqa: BLE001 - a failed fire is logged, the scheduler goes on
                outcome = "skipped" if type(exc).__name__ == "OutputBusyError" else "error"
                f = Firing(s.name, latest, now, outcome, late, missed if late else 0,
                           error=f"{type(exc).__name__}: {exc}")
        log.log(logging.WARNING if f.error else logging.INFO, "schedule %s: %s%s", s.name, f.outcome,
                f" ({f.error})" if f.error else f" job {f.job_id}")
        if f.outcome == "error":
            self.errors[s.name] = f.error
        else:
            self.errors.pop(s.name, None)
        self.history.append(f)
        self.store.set_meta(f"schedule:{s.name}:last_firing", json.dumps(f.to_dict()))
        return f

    @staticmethod
    def _count_between(s: ScheduleSpec, last: float, latest: float, cap: int = 10_000) -> int:
        """Slots in (last, latest], capped."""
        n, t = 0, last
        while n < cap:
            t = s.next_after(t)
            if t > latest:
                break
            n += 1
        return n

    def next_wakeup(self, now: float | None = None) -> float | None:
        now = self.clock() if now is None else now
        times = []
        for s in self.schedules:
            if s.enabled:
                try:
                    last = self.last(s)
                    times.append(s.next_after(max(now, last) if last is not None else now))
                except Exception as exc:  # noqa: BLE001 - this schedule is broken; the others are not
                    self.errors[s.name] = f"{type(exc).__name__}: {exc}"
        return min(times) if times else None

    def status(self, now: float | None = None) -> list[dict]:
        """Each schedule: its cron, its last slot and firing (outcome, job, error) and its next run."""
        now = self.clock() if now is None else now
        out = []
        for s in self.schedules:
            d = {"name": s.name, "cron": s.cron, "timezone": s.timezone, "missed": s.missed, "enabled": s.enabled,
                 "last_slot": None, "next": None, "last_firing": None, "error": self.errors.get(s.name)}
            try:
                d["last_slot"] = self.last(s)
                lf = self.store.get_meta(f"schedule:{s.name}:last_firing")
                d["last_firing"] = json.loads(lf) if lf else None
                d["next"] = s.next_after(now) if s.enabled else None
            except Exception as exc:  # noqa: BLE001 - shown, never a 500
                d["error"] = f"{type(exc).__name__}: {exc}"
            out.append(d)
        return out

    def health(self, now: float | None = None) -> dict:
        """Whether the scheduler thread is alive and ticking, and every schedule's status.

        ``ok`` is False when schedules are configured and the thread is dead, or has not ticked
        for three sleep periods (a tick hangs)."""
        now = self.clock() if now is None else now
        alive = self.thread is not None and self.thread.is_alive()
        stale = self.last_tick is not None and now - self.last_tick > 3 * self.max_sleep + 5
        enabled = any(s.enabled for s in self.schedules)
        return {"ok": not enabled or (alive and not stale), "thread_alive": alive, "last_tick": self.last_tick,
                "schedules": self.status(now)}

    def run(self, stop: threading.Event, max_sleep: float | None = None) -> None:
        """Tick until ``stop`` is set (the service's scheduler thread). Nothing ends the loop but
        ``stop``: an exception is logged and the next tick comes as usual."""
        if max_sleep is not None:
            self.max_sleep = max_sleep
        while not stop.is_set():
            wait = self.max_sleep
            try:
                self.tick()
                nxt = self.next_wakeup()
                if nxt is not None:
                    wait = min(self.max_sleep, max(0.05, nxt - self.clock()))
            except Exception:  # noqa: BLE001
                log.exception("scheduler tick failed")
            stop.wait(wait)
