"""The service over PostgreSQL: a job halted halfway resumes in a new service on the same
database without recomputing its done chunks; a schedule's last slot survives the restart;
two services sharing the database never run one job twice."""
from __future__ import annotations

import time

import pytest

from pointmill.service.machine import JobState
from pointmill.service.schedules import Scheduler, ScheduleSpec
from pointmill.service.store import open_store

try:  # tests/ is a package
    from tests.pg import postgres, postgres_url  # noqa: F401  (fixtures)
    from tests.test_client import dask_client, make_service, spec  # noqa: F401
    from tests.test_schedules import Clock, Recorder, ts
except ModuleNotFoundError:  # tests/ on sys.path
    from pg import postgres, postgres_url  # noqa: F401
    from test_client import dask_client, make_service, spec  # noqa: F401
    from test_schedules import Clock, Recorder, ts

pytestmark = pytest.mark.cluster


def _service(tmp_path, dask_client, url):
    svc = make_service(tmp_path, dask_client)
    svc.store.close()
    svc.store = open_store(url)
    svc.scheduler.store = svc.store
    return svc


def test_halt_then_resume_on_postgresql(tmp_path, dask_client, postgres_url):
    svc = _service(tmp_path, dask_client, postgres_url)
    job = svc.submit(spec(tmp_path, "12:0.1"))
    svc.start()
    deadline = time.monotonic() + 30
    while svc.store.ledger(job.id).counts().get("done", 0) < 4:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    svc.stop()
    assert svc.store.get_job(job.id).state is JobState.RUNNING
    done_before = {r.key for r in svc.store.ledger(job.id).chunks() if r.state.complete}
    assert 4 <= len(done_before) < 12
    svc.store.close()

    svc2 = _service(tmp_path, dask_client, postgres_url)  # a new process on the same database
    svc2.start()
    try:
        deadline = time.monotonic() + 30
        while not svc2.store.get_job(job.id).state.terminal:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        svc2.stop()
    j = svc2.store.get_job(job.id)
    assert j.state is JobState.SUCCEEDED and j.runs == 2
    recs = {r.key: r for r in svc2.store.ledger(job.id).chunks()}
    assert len(recs) == 12 and all(r.state.complete for r in recs.values())
    assert all(recs[k].attempts == 1 for k in done_before)
    assert j.report["skipped"] == len(done_before)
    svc2.store.close()


def test_two_services_on_one_database_share_the_queue(tmp_path, dask_client, postgres_url):
    a = _service(tmp_path, dask_client, postgres_url)
    b = _service(tmp_path, dask_client, postgres_url)
    ids = [a.submit(spec(tmp_path, "2", out=f"o{i}.zarr")).id for i in range(6)]
    a.start()
    b.start()
    try:
        deadline = time.monotonic() + 60
        while not all(a.store.get_job(i).state.terminal for i in ids):
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        a.stop()
        b.stop()
    jobs = [a.store.get_job(i) for i in ids]
    assert all(j.state is JobState.SUCCEEDED and j.runs == 1 for j in jobs)  # none run twice
    a.store.close()
    b.store.close()


def test_schedule_last_slot_survives_a_restart_on_postgresql(postgres_url):
    nightly = ScheduleSpec(name="nightly", cron="0 2 * * *", spec={"catalog": "/c", "output": "/o", "crs": "EPSG:25832"})
    rec = Recorder()
    s1 = Scheduler([nightly], open_store(postgres_url), rec, clock=Clock(ts(2024, 1, 1, 12)))
    s1.tick()
    s1.tick(ts(2024, 1, 2, 2, 0, 1))
    s1.store.close()
    s2 = Scheduler([nightly], open_store(postgres_url), rec, clock=Clock(ts(2024, 1, 3, 9)))
    (f,) = s2.tick()
    assert f.late and f.missed_slots == 1 and len(rec.calls) == 2
    assert s2.status()[0]["last_firing"]["outcome"] == "submitted"
    s2.store.close()
