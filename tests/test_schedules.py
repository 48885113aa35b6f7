"""Schedules under a controllable clock: firing on time, the missed-run policy (run once /
skip), persistence of the last slot across restarts, and config validation."""
from __future__ import annotations

import threading
import time
from datetime import datetime, timezone

import pytest

from pointmill.service.config import load_settings
from pointmill.service.errors import OutputBusyError, ScheduleError
from pointmill.service.schedules import Scheduler, ScheduleSpec
from pointmill.service.spec import SpecError
from pointmill.service.sqlstore import SQLiteStore
from pointmill.service.store import MemoryStore

SPEC = {"catalog": "/c.sqlite", "output": "/o.zarr", "crs": "EPSG:25832"}


def ts(*a) -> float:
    return datetime(*a, tzinfo=timezone.utc).timestamp()


class Clock:
    def __init__(self, t):
        self.t = t

    def __call__(self):
        return self.t


class Recorder:
    def __init__(self, fail=None):
        self.calls = []
        self.fail = fail

    def __call__(self, sched, slot):
        if self.fail:
            raise self.fail
        self.calls.append((sched.name, slot))
        return f"job{len(self.calls)}"


def nightly(**kw):
    return ScheduleSpec(name="nightly", cron="0 2 * * *", spec=SPEC, **kw)


def test_new_schedule_starts_from_now_then_fires_on_time():
    store, rec = MemoryStore(), Recorder()
    clock = Clock(ts(2024, 1, 1, 12, 0))
    s = Scheduler([nightly()], store, rec, clock=clock)
    assert s.tick() == []  # first sight: no firing for slots before the schedule existed
    assert s.next_wakeup() == ts(2024, 1, 2, 2, 0)
    clock.t = ts(2024, 1, 2, 1, 59, 59)
    assert s.tick() == [] and rec.calls == []
    clock.t = ts(2024, 1, 2, 2, 0, 5)
    (f,) = s.tick()
    assert (f.outcome, f.late, f.missed_slots, f.job_id, f.slot) == ("submitted", False, 0, "job1", ts(2024, 1, 2, 2))
    assert rec.calls == [("nightly", ts(2024, 1, 2, 2))]
    clock.t = ts(2024, 1, 2, 2, 0, 30)
    assert s.tick() == []  # the slot is consumed
    assert s.next_wakeup() == ts(2024, 1, 3, 2, 0)


def test_missed_runs_run_once_on_start():
    store, rec = MemoryStore(), Recorder()
    store.set_meta("schedule:nightly:last", repr(ts(2024, 1, 1, 2, 0)))  # last handled before going down
    clock = Clock(ts(2024, 1, 4, 10, 0))  # back up three and a third days later
    s = Scheduler([nightly(missed="run_once")], store, rec, clock=clock)
    (f,) = s.tick()
    assert (f.outcome, f.late, f.missed_slots) == ("submitted", True, 3)  # Jan 2, 3, 4 coalesced into one run
    assert rec.calls == [("nightly", ts(2024, 1, 4, 2, 0))]
    assert s.tick() == []
    clock.t = ts(2024, 1, 5, 2, 0, 1)
    (f,) = s.tick()
    assert (f.outcome, f.late) == ("submitted", False)
    assert len(rec.calls) == 2


def test_missed_runs_skip_waits_for_the_next_slot():
    store, rec = MemoryStore(), Recorder()
    store.set_meta("schedule:nightly:last", repr(ts(2024, 1, 1, 2, 0)))
    clock = Clock(ts(2024, 1, 4, 10, 0))
    s = Scheduler([nightly(missed="skip")], store, rec, clock=clock)
    (f,) = s.tick()
    assert (f.outcome, f.late, f.missed_slots, f.job_id) == ("skipped", True, 3, None)
    assert rec.calls == []
    clock.t = ts(2024, 1, 5, 2, 0, 1)
    (f,) = s.tick()
    assert f.outcome == "submitted" and rec.calls == [("nightly", ts(2024, 1, 5, 2, 0))]


def test_grace_period_decides_late_or_on_time():
    store, rec = MemoryStore(), Recorder()
    store.set_meta("schedule:nightly:last", repr(ts(2024, 1, 1, 2, 0)))
    s = Scheduler([nightly(missed="skip")], store, rec, clock=Clock(ts(2024, 1, 2, 2, 0, 59)), grace=60)
    assert s.tick()[0].outcome == "submitted"  # 59 s late: on time
    s = Scheduler([nightly(missed="skip")], store, rec, clock=Clock(ts(2024, 1, 3, 2, 1, 1)), grace=60)
    assert s.tick()[0].outcome == "skipped"  # 61 s late: missed


def test_last_slot_survives_a_restart(tmp_path):
    p = tmp_path / "svc.sqlite"
    rec = Recorder()
    s1 = Scheduler([nightly(missed="run_once")], SQLiteStore(p), rec, clock=Clock(ts(2024, 1, 1, 12)))
    s1.tick()  # registers the schedule
    s1.tick(ts(2024, 1, 2, 2, 0, 1))  # fires
    assert len(rec.calls) == 1
    s1.store.close()
    # the service is down on Jan 3 and comes back on Jan 3 at 09:00 with a fresh process
    s2 = Scheduler([nightly(missed="run_once")], SQLiteStore(p), rec, clock=Clock(ts(2024, 1, 3, 9)))
    (f,) = s2.tick()
    assert f.late and f.missed_slots == 1 and rec.calls[-1] == ("nightly", ts(2024, 1, 3, 2))
    st = s2.status()[0]
    assert st["last_slot"] == ts(2024, 1, 3, 2) and st["last_firing"]["outcome"] == "submitted"
    assert st["next"] == ts(2024, 1, 4, 2)
    s2.store.close()


def test_a_fire_whose_output_is_busy_is_skipped_and_consumed():
    store = MemoryStore()
    store.set_meta("schedule:nightly:last", repr(ts(2024, 1, 1, 2, 0)))
    s = Scheduler([nightly()], store, Recorder(fail=OutputBusyError("/o.zarr", "j0")),
                  clock=Clock(ts(2024, 1, 2, 2, 0, 1)))
    (f,) = s.tick()
    assert f.outcome == "skipped" and "OutputBusyError" in f.error
    assert s.tick() == []
    s = Scheduler([nightly()], store, Recorder(fail=RuntimeError("scan failed")), clock=Clock(ts(2024, 1, 3, 2, 0, 1)))
    assert s.tick()[0].outcome == "error"


def test_time_zone_and_disabled_schedules():
    store, rec = MemoryStore(), Recorder()
    paris = ScheduleSpec(name="paris", cron="0 2 * * *", spec=SPEC, timezone="Europe/Paris")
    off = ScheduleSpec(name="off", cron="* * * * *", spec=SPEC, enabled=False)
    s = Scheduler([paris, off], store, rec, clock=Clock(ts(2024, 1, 1, 12)))
    s.tick()
    assert s.next_wakeup() == ts(2024, 1, 2, 1, 0)  # 02:00 in Paris is 01:00 UTC in winter
    s.tick(ts(2024, 1, 2, 1, 0, 2))
    assert rec.calls == [("paris", ts(2024, 1, 2, 1, 0))]


def test_the_scheduler_thread_fires_when_the_clock_reaches_the_slot():
    store, rec = MemoryStore(), Recorder()
    clock = Clock(ts(2024, 1, 1, 12))
    s = Scheduler([ScheduleSpec(name="hourly", cron="0 * * * *", spec=SPEC)], store, rec, clock=clock)
    stop = threading.Event()
    t = threading.Thread(target=s.run, args=(stop,), kwargs={"max_sleep": 0.02})
    t.start()
    try:
        time.sleep(0.1)
        assert rec.calls == []
        clock.t = ts(2024, 1, 1, 13, 0, 1)
        deadline = time.monotonic() + 5
        while not rec.calls and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rec.calls == [("hourly", ts(2024, 1, 1, 13))]
    finally:
        stop.set()
        t.join(5)
    assert not t.is_alive()


def test_schedule_validation_through_the_config_file(tmp_path):
    cfg = tmp_path / "service.toml"
    cfg.write_text("""
store = "svc.sqlite"
[[schedules]]
name = "nightly"
cron = "0 25 * * *"
job = "jobs/city.toml"
[[schedules]]
name = "bad name"
cron = "0 2 * * *"
timezone = "Mars/Olympus"
""")
    with pytest.raises(SpecError) as ei:
        load_settings(cfg)
    fields = [f for f, _ in ei.value.errors]
    assert "schedules.0.cron" in fields and "schedules.1.name" in fields and "schedules.1.timezone" in fields
    cfg.write_text('[[schedules]]\nname = "x"\ncron = "0 2 * * *"\n')
    with pytest.raises(SpecError) as ei:
        load_settings(cfg)
    assert any(f == "schedules.0" and "either 'job'" in m for f, m in ei.value.errors)


def test_config_file_paths_env_and_overrides(tmp_path, monkeypatch):
    cfg = tmp_path / "service.toml"
    cfg.write_text("""
store = "svc.sqlite"
port = 8123
[[schedules]]
name = "nightly"
cron = "0 2 * * *"
job = "jobs/city.toml"
rescan = ["lidar"]
incremental = true
missed = "skip"
""")
    s = load_settings(cfg)
    assert s.store == str(tmp_path / "svc.sqlite") and s.port == 8123
    (sch,) = s.schedules
    assert sch.job == str(tmp_path / "jobs" / "city.toml") and sch.rescan == [str(tmp_path / "lidar")]
    monkeypatch.setenv("POINTMILL_PORT", "9001")
    monkeypatch.setenv("POINTMILL_CONFIG", str(cfg))
    s = load_settings()
    assert s.port == 9001 and s.store == str(tmp_path / "svc.sqlite")  # env over file
    assert load_settings(port=9100).port == 9100  # arguments over env
    monkeypatch.setenv("POINTMILL_MAX_ATTEMPTS", "0")
    with pytest.raises(SpecError, match="max_attempts"):
        load_settings()


def test_duplicate_names_refused():
    with pytest.raises(ScheduleError, match="nightly"):
        Scheduler([nightly(), nightly()], MemoryStore(), Recorder())
