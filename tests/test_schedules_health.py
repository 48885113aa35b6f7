"""Schedules that cannot die silently: a cron that never fires is refused at start-up, one
schedule's failure never stops another, and /health reports the scheduler thread (503 when
it is dead) and each schedule's last and next run."""
from __future__ import annotations

import threading
import time
from datetime import datetime, timezone

import pytest
from fastapi.testclient import TestClient

from pointmill.service.api import create_app
from pointmill.service.config import load_settings
from pointmill.service.schedules import Scheduler, ScheduleSpec
from pointmill.service.server import Service
from pointmill.service.spec import SpecError
from pointmill.service.store import MemoryStore

SPEC = {"catalog": "/c.sqlite", "output": "/o.zarr", "crs": "EPSG:25832"}


def ts(*a) -> float:
    return datetime(*a, tzinfo=timezone.utc).timestamp()


@pytest.mark.parametrize("cron", ["0 0 30 2 *", "0 0 31 4 *", "0 0 31 11 *"])
def test_a_cron_that_never_fires_is_refused_at_start_up(tmp_path, cron, capsys):
    cfg = tmp_path / "service.toml"
    cfg.write_text(f'store = ":memory:"\n[[schedules]]\nname = "never"\ncron = "{cron}"\njob = "x.toml"\n')
    with pytest.raises(SpecError) as e:
        load_settings(cfg)
    (field, msg), = e.value.errors
    assert field == "schedules.0.cron" and "never fires" in msg
    from pointmill.service.cli import main

    assert main(["serve", "--config", str(cfg)]) == 2  # pointmill serve refuses to start, saying why
    assert "never fires" in capsys.readouterr().err
    ScheduleSpec(name="leap", cron="0 0 29 2 *", spec=SPEC)  # rare is fine: every 4 years


class Submit:
    def __init__(self, fail: set[str]):
        self.fail = fail
        self.calls: list[str] = []

    def __call__(self, sched, slot):
        if sched.name in self.fail:
            raise FileNotFoundError(f"job file of {sched.name} is gone")
        self.calls.append(sched.name)
        return f"job-{sched.name}-{len(self.calls)}"


def test_one_schedule_failing_never_stops_another():
    store, submit = MemoryStore(), Submit({"broken"})
    t = {"now": ts(2024, 1, 1, 12)}
    scheds = [ScheduleSpec(name="broken", cron="0 * * * *", spec=SPEC),
              ScheduleSpec(name="hourly", cron="0 * * * *", spec=SPEC)]
    s = Scheduler(scheds, store, submit, clock=lambda: t["now"])
    s.tick()
    for hour in (13, 14):
        t["now"] = ts(2024, 1, 1, hour, 0, 1)
        fired = {f.schedule: f for f in s.tick()}
        assert fired["broken"].outcome == "error" and "job file of broken is gone" in fired["broken"].error
        assert fired["hourly"].outcome == "submitted"
    assert submit.calls == ["hourly", "hourly"]
    assert s.errors == {"broken": "FileNotFoundError: job file of broken is gone"}
    # even a schedule whose own arithmetic breaks (the store, croniter...) leaves the others firing
    scheds[0].__dict__["cron"] = "garbage"  # past validation, as a corrupted state would be
    t["now"] = ts(2024, 1, 1, 15, 0, 1)
    fired = {f.schedule: f for f in s.tick()}
    assert fired["broken"].outcome == "error" and fired["hourly"].outcome == "submitted"
    st = {d["name"]: d for d in s.status()}
    assert st["broken"]["error"] and st["hourly"]["error"] is None and st["hourly"]["next"] == ts(2024, 1, 1, 16)


def test_the_scheduler_thread_survives_exceptions():
    store, submit = MemoryStore(), Submit(set())
    clock = {"now": ts(2024, 1, 1, 12)}
    s = Scheduler([ScheduleSpec(name="hourly", cron="0 * * * *", spec=SPEC)], store, submit,
                  clock=lambda: clock["now"])
    boom = {"n": 3}
    real_next = s.next_wakeup

    def flaky_next(now=None):  # fails three times, then works
        if boom["n"]:
            boom["n"] -= 1
            raise RuntimeError("store hiccup")
        return real_next(now)

    s.next_wakeup = flaky_next
    stop = threading.Event()
    th = threading.Thread(target=s.run, args=(stop,), kwargs={"max_sleep": 0.02})
    th.start()
    try:
        time.sleep(0.2)
        clock["now"] = ts(2024, 1, 1, 13, 0, 1)
        deadline = time.monotonic() + 5
        while not submit.calls and time.monotonic() < deadline:
            time.sleep(0.01)
        assert th.is_alive() and submit.calls == ["hourly"] and boom["n"] == 0
    finally:
        stop.set()
        th.join(5)


def _service(**kw):
    s = load_settings(None, store=":memory:", auth=False, poll_interval=0.05, input_roots=["/"], output_roots=["/"],
                      schedules=[{"name": "nightly", "cron": "0 2 * * *", "spec": SPEC},
                                 {"name": "hourly", "cron": "0 * * * *", "spec": SPEC, "enabled": False}], **kw)
    svc = Service(s, store=MemoryStore(), client=object(), checker=lambda spec: None)
    svc.scheduler.max_sleep = 0.05  # tick often, so that a death shows at once
    return svc


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # killed on purpose
def test_health_reports_the_scheduler_and_each_schedule():
    svc = _service()
    svc._warm_up = lambda: None  # no cluster
    with TestClient(create_app(svc)) as c:
        deadline = time.monotonic() + 5
        while svc.scheduler.last_tick is None and time.monotonic() < deadline:
            time.sleep(0.01)
        r = c.get("/health")
        h = r.json()
        assert r.status_code == 200 and h["status"] == "ok" and h["problems"] == []
        assert h["scheduler"]["thread_alive"] and h["scheduler"]["last_tick"] > 0
        assert h["runners"] == {"alive": 1, "expected": 1}
        sched = {d["name"]: d for d in h["scheduler"]["schedules"]}
        assert sched["nightly"]["next"] > time.time() and sched["nightly"]["last_slot"] is not None
        assert sched["hourly"]["enabled"] is False and sched["hourly"]["next"] is None

        # the scheduler thread dies (anything its loop cannot catch): /health says so, with a 503
        def die(*a, **k):
            raise SystemExit("killed")

        svc.scheduler.tick = die
        svc.scheduler.thread.join(5)
        assert not svc.scheduler.thread.is_alive()
        r = c.get("/health")
        assert r.status_code == 503 and r.json()["status"] == "degraded"
        assert "the scheduler thread is dead: no schedule fires" in r.json()["problems"]
        assert c.get("/schedules").status_code == 200  # still answers, never a 500


def test_health_names_a_schedule_whose_last_fire_failed_as_a_warning():
    svc = _service()
    svc.scheduler.errors["nightly"] = "FileNotFoundError: gone"
    h = svc.health()
    assert h["status"] == "ok" and h["warnings"] == ["schedule nightly: FileNotFoundError: gone"]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # killed on purpose
def test_health_reports_a_dead_job_runner():
    svc = _service()
    svc._warm_up = lambda: None
    svc.run_one = lambda job: (_ for _ in ()).throw(SystemExit("runner killed"))  # beyond its except
    with TestClient(create_app(svc)) as c:
        svc.submit({**SPEC, "output": "/tmp/pointmill-health-test.zarr"})
        deadline = time.monotonic() + 5
        while c.get("/health").status_code == 200 and time.monotonic() < deadline:
            time.sleep(0.02)
        r = c.get("/health")
        assert r.status_code == 503 and "1 of 1 job runner thread(s) died" in r.json()["problems"]
