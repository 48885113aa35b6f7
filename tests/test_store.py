"""The store contract, run against the in-memory double and the SQLite backend alike, plus
what only SQLite can show: WAL, surviving a killed process, concurrent writers."""
from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading

import pytest

from pointmill.service.errors import JobNotFoundError, JobStateError, OutputBusyError
from pointmill.service.machine import ChunkState, JobState
from pointmill.service.sqlstore import SQLiteStore
from pointmill.service.store import JobRecord, MemoryStore, normalise_output, open_store

try:  # tests/ is a package
    from tests.pg import fresh_database, postgres, postgres_url  # noqa: F401  (fixtures)
except ModuleNotFoundError:  # tests/ on sys.path
    from pg import fresh_database, postgres, postgres_url  # noqa: F401

SPEC = {"catalog": "/c.sqlite", "output": "/o.zarr", "crs": "EPSG:25832"}


@pytest.fixture(params=["memory", "sqlite", pytest.param("postgresql", marks=pytest.mark.cluster)])
def store(request, tmp_path):
    if request.param == "memory":
        s = MemoryStore()
    elif request.param == "sqlite":
        s = SQLiteStore(tmp_path / "svc.sqlite")
    else:
        s = open_store(request.getfixturevalue("postgres_url"))
    yield s
    s.close()


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.cluster)])
def durable(request, tmp_path):
    """How to open (and reopen) a durable store: a URL for each backend."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'svc.sqlite'}"
    return request.getfixturevalue("postgres_url")


def test_job_lifecycle(store, tmp_path):
    j = store.create_job(SPEC, output=str(tmp_path / "a.zarr"), name="nightly", schedule="nightly", owner="ci")
    assert j.state is JobState.QUEUED and j.output == str((tmp_path / "a.zarr").resolve())
    assert (j.name, j.schedule, j.owner, j.runs) == ("nightly", "nightly", "ci", 0)
    assert store.get_job(j.id).spec == SPEC
    c = store.claim()
    assert c.id == j.id and c.state is JobState.RUNNING and c.runs == 1 and c.started_at
    assert store.claim() is None  # nothing else queued
    store.set_progress(j.id, {"done": 3, "total": 9})
    assert store.get_job(j.id).progress == {"done": 3, "total": 9}
    done = store.set_state(j.id, JobState.PARTIAL, error="1 of 9 chunks failed", report={"failed": 1})
    assert done.state is JobState.PARTIAL and done.report == {"failed": 1} and done.finished_at
    with pytest.raises(JobStateError, match="partial; it cannot become running"):
        store.set_state(j.id, JobState.RUNNING)
    assert JobRecord.from_dict(done.to_dict()) == done


def test_succeeded_with_warnings_is_a_final_state_of_every_backend(store, tmp_path):
    j = store.create_job(SPEC, output=str(tmp_path / "w.zarr"))
    store.claim(j.id)
    report = {"state": "succeeded_with_warnings", "lost_files": [{"path": "/d/a.laz", "stage": "scan", "points": 9}]}
    done = store.set_state(j.id, JobState.SUCCEEDED_WITH_WARNINGS, error="1 input file(s) lost points", report=report)
    assert done.state is JobState.SUCCEEDED_WITH_WARNINGS and done.finished_at and done.report == report
    assert [x.id for x in store.list_jobs([JobState.SUCCEEDED_WITH_WARNINGS])] == [j.id]
    assert store.list_jobs([JobState.SUCCEEDED]) == []
    with pytest.raises(JobStateError, match="succeeded_with_warnings; it cannot become running"):
        store.set_state(j.id, JobState.RUNNING)
    # the output is free again: the state is final
    store.create_job(SPEC, output=str(tmp_path / "w.zarr"))


def test_claim_is_fifo_and_resumes_running(store, tmp_path):
    a = store.create_job(SPEC, output=str(tmp_path / "a.zarr"))
    b = store.create_job(SPEC, output=str(tmp_path / "b.zarr"))
    assert store.claim().id == a.id
    assert store.claim().id == b.id
    again = store.claim(a.id)  # resuming a running job
    assert again.state is JobState.RUNNING and again.runs == 2
    store.set_state(a.id, JobState.SUCCEEDED)
    assert store.claim(a.id) is None


def test_list_newest_first_and_by_state(store, tmp_path):
    ids = [store.create_job(SPEC, output=str(tmp_path / f"{i}.zarr")).id for i in range(4)]
    store.claim(ids[1])
    assert [j.id for j in store.list_jobs()] == ids[::-1]
    assert [j.id for j in store.list_jobs([JobState.RUNNING])] == [ids[1]]
    assert [j.id for j in store.list_jobs(limit=2)] == ids[::-1][:2]
    assert store.list_jobs([]) == []


def test_two_active_jobs_on_one_output_are_refused(store, tmp_path):
    out = tmp_path / "m.zarr"
    a = store.create_job(SPEC, output=str(out))
    with pytest.raises(OutputBusyError, match=a.id):
        store.create_job(SPEC, output=str(tmp_path / "x" / ".." / "m.zarr"))  # same place, other spelling
    store.claim()
    with pytest.raises(OutputBusyError):
        store.create_job(SPEC, output=str(out))
    store.set_state(a.id, JobState.SUCCEEDED)
    b = store.create_job(SPEC, output=str(out))  # finished jobs do not hold the output
    assert b.state is JobState.QUEUED


def test_cancel(store, tmp_path):
    q = store.create_job(SPEC, output=str(tmp_path / "q.zarr"))
    c = store.request_cancel(q.id)
    assert c.state is JobState.CANCELLED and c.cancel_requested  # queued: at once
    r = store.create_job(SPEC, output=str(tmp_path / "r.zarr"))
    store.claim(r.id)
    c = store.request_cancel(r.id)
    assert c.state is JobState.RUNNING and c.cancel_requested  # running: its runner stops it
    store.set_state(r.id, JobState.CANCELLED)
    with pytest.raises(JobStateError, match="already cancelled"):
        store.request_cancel(r.id)
    with pytest.raises(JobNotFoundError):
        store.request_cancel("nope")
    with pytest.raises(JobNotFoundError):
        store.get_job("nope")
    with pytest.raises(JobNotFoundError):
        store.ledger("nope")


def test_ledger(store, tmp_path):
    j = store.create_job(SPEC, output=str(tmp_path / "a.zarr"))
    led = store.ledger(j.id)
    assert led.start("t_0_0", "fpA") == 1
    assert led.start("t_1_0", "fpB") == 1
    led.finish("t_0_0", ChunkState.DONE, worker="tcp://w1", points=1234, seconds=1.5, timings={"read": 0.5})
    led.finish("t_1_0", ChunkState.RETRYING, worker="tcp://w2", seconds=0.1, error="OSError: flaky")
    assert led.start("t_1_0", "fpB") == 2
    led.finish("t_1_0", ChunkState.FAILED, error="OSError: flaky")
    led.start("t_2_0", None)
    led.mark("t_2_0", ChunkState.CANCELLED)
    got = led.lookup(["t_0_0", "t_1_0", "zzz"])
    assert set(got) == {"t_0_0", "t_1_0"}
    a = got["t_0_0"]
    assert (a.state, a.attempts, a.worker, a.fingerprint, a.points, a.seconds, a.timings, a.error) == \
        (ChunkState.DONE, 1, "tcp://w1", "fpA", 1234, 1.5, {"read": 0.5}, None)
    b = got["t_1_0"]
    assert (b.state, b.attempts, b.worker, b.error) == (ChunkState.FAILED, 2, "tcp://w2", "OSError: flaky")
    assert led.counts() == {"done": 1, "failed": 1, "cancelled": 1}
    assert [r.key for r in led.chunks()] == ["t_0_0", "t_1_0", "t_2_0"]
    assert [r.key for r in led.chunks(ChunkState.FAILED)] == ["t_1_0"]
    assert len(led.chunks(limit=2)) == 2
    # ledgers are per job
    other = store.create_job(SPEC, output=str(tmp_path / "b.zarr"))
    assert store.ledger(other.id).counts() == {}


def test_meta(store):
    assert store.get_meta("schedule:nightly") is None
    store.set_meta("schedule:nightly", "1700000000")
    store.set_meta("schedule:nightly", "1700086400")
    assert store.get_meta("schedule:nightly") == "1700086400"


def test_lookup_many_keys(store, tmp_path):
    j = store.create_job(SPEC, output=str(tmp_path / "a.zarr"))
    led = store.ledger(j.id)
    for i in range(1200):
        led.start(f"k{i}", "f")
    assert len(led.lookup([f"k{i}" for i in range(0, 2400, 2)])) == 600


# -- SQLite only -------------------------------------------------------------------------------
def test_sqlite_uses_wal_and_survives_reopen(tmp_path):
    p = tmp_path / "svc.sqlite"
    s = SQLiteStore(p)
    j = s.create_job(SPEC, output=str(tmp_path / "a.zarr"))
    s.claim()
    s.ledger(j.id).start("t_0_0", "fp")
    s.close()
    assert sqlite3.connect(p).execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    s2 = open_store(f"sqlite:///{p}")
    assert s2.get_job(j.id).state is JobState.RUNNING
    assert s2.ledger(j.id).lookup(["t_0_0"])["t_0_0"].attempts == 1
    s2.close()


@pytest.mark.cluster
@pytest.mark.cluster  # starts a process
def test_sqlite_commits_survive_sigkill(tmp_path):
    p = tmp_path / "svc.sqlite"
    code = textwrap.dedent(f"""
        import os, signal, sys
        from pointmill.service.sqlstore import SQLiteStore
        from pointmill.service.machine import ChunkState
        s = SQLiteStore({str(p)!r})
        j = s.create_job({{}}, output={str(tmp_path / 'k.zarr')!r})
        s.claim()
        led = s.ledger(j.id)
        for i in range(20):
            led.start(f"t_{{i}}_0", "fp")
            led.finish(f"t_{{i}}_0", ChunkState.DONE, points=i)
        print(j.id, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL
    jid = proc.stdout.split()[0]
    s = SQLiteStore(p)
    assert s.get_job(jid).state is JobState.RUNNING
    assert s.ledger(jid).counts() == {"done": 20}
    assert sum(r.points for r in s.ledger(jid).chunks()) == sum(range(20))
    s.close()


def test_sqlite_concurrent_submissions_on_one_output_one_wins(tmp_path):
    p = tmp_path / "svc.sqlite"
    SQLiteStore(p).close()
    results = []
    barrier = threading.Barrier(6)

    def submit():
        s = SQLiteStore(p)
        barrier.wait()
        try:
            results.append(s.create_job(SPEC, output=str(tmp_path / "same.zarr")).id)
        except OutputBusyError as exc:
            results.append(exc)
        finally:
            s.close()

    threads = [threading.Thread(target=submit) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ok = [r for r in results if isinstance(r, str)]
    assert len(ok) == 1 and sum(isinstance(r, OutputBusyError) for r in results) == 5


def test_sqlite_refuses_a_newer_schema(tmp_path):
    p = tmp_path / "svc.sqlite"
    s = SQLiteStore(p)
    s.set_meta("schema_version", "99")
    s.close()
    with pytest.raises(RuntimeError, match="schema version 99"):
        SQLiteStore(p)


def test_normalise_output_and_open_store(tmp_path):
    assert normalise_output("s3://bucket/m.zarr/") == "s3://bucket/m.zarr"
    assert normalise_output(str(tmp_path / "a" / ".." / "b.zarr")) == str(tmp_path / "b.zarr")
    assert isinstance(open_store(None), MemoryStore)
    with pytest.raises(ValueError, match="unsupported"):
        open_store("mysql://x/y")


# -- durable backends: SQLite and PostgreSQL alike ----------------------------------------------------
def test_durable_store_survives_reopen(durable, tmp_path):
    s = open_store(durable)
    j = s.create_job(SPEC, output=str(tmp_path / "a.zarr"), owner="ci")
    s.claim()
    s.ledger(j.id).start("t_0_0", "fp")
    s.set_meta("schedule:x:last", "1.5")
    s.close()
    s2 = open_store(durable)  # another process would do the same
    assert s2.get_job(j.id).state is JobState.RUNNING and s2.get_job(j.id).owner == "ci"
    assert s2.ledger(j.id).lookup(["t_0_0"])["t_0_0"].attempts == 1
    assert s2.get_meta("schedule:x:last") == "1.5"
    s2.close()


@pytest.mark.cluster  # starts a process
def test_durable_commits_survive_sigkill(durable, tmp_path):
    code = textwrap.dedent(f"""
        import os, signal
        from pointmill.service.store import open_store
        from pointmill.service.machine import ChunkState
        s = open_store({durable!r})
        j = s.create_job({{}}, output={str(tmp_path / 'k.zarr')!r})
        s.claim()
        led = s.ledger(j.id)
        for i in range(20):
            led.start(f"t_{{i}}_0", "fp")
            led.finish(f"t_{{i}}_0", ChunkState.DONE, points=i)
        print(j.id, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    jid = proc.stdout.split()[0]
    s = open_store(durable)
    assert s.get_job(jid).state is JobState.RUNNING
    assert s.ledger(jid).counts() == {"done": 20}
    assert sum(r.points for r in s.ledger(jid).chunks()) == sum(range(20))
    s.close()


def test_durable_concurrent_submissions_on_one_output_one_wins(durable, tmp_path):
    open_store(durable).close()
    results = []
    barrier = threading.Barrier(6)

    def submit():
        s = open_store(durable)
        barrier.wait()
        try:
            results.append(s.create_job(SPEC, output=str(tmp_path / "same.zarr")).id)
        except OutputBusyError as exc:
            results.append(exc)
        finally:
            s.close()

    threads = [threading.Thread(target=submit) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(isinstance(r, str) for r in results) == 1
    assert sum(isinstance(r, OutputBusyError) for r in results) == 5


def test_durable_concurrent_claims_never_take_one_job_twice(durable, tmp_path):
    s = open_store(durable)
    ids = {s.create_job(SPEC, output=str(tmp_path / f"{i}.zarr")).id for i in range(12)}
    s.close()
    got, barrier = [], threading.Barrier(4)

    def runner():
        st = open_store(durable)
        barrier.wait()
        while (job := st.claim()) is not None:
            got.append(job.id)
        st.close()

    threads = [threading.Thread(target=runner) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == sorted(ids)  # each exactly once


def test_durable_refuses_a_newer_schema(durable):
    s = open_store(durable)
    s.set_meta("schema_version", "99")
    s.close()
    with pytest.raises(RuntimeError, match="schema version 99"):
        open_store(durable)


def test_odd_keys_and_values(store, tmp_path):
    """What the HTTP API can send: NUL and non-ASCII in ids, names and errors."""
    with pytest.raises(JobNotFoundError):
        store.get_job("a\x00b")
    with pytest.raises(JobNotFoundError):
        store.ledger("\x00")
    j = store.create_job({"name": "é\x00"}, output=str(tmp_path / "ü.zarr"), name="naïve", owner="bob")
    led = store.ledger(j.id)
    led.start("t_0_0", "fp")
    led.finish("t_0_0", ChunkState.FAILED, error="UnicodeError: é")
    assert led.lookup(["t_0_0"])["t_0_0"].error == "UnicodeError: é"
    assert store.get_job(j.id).spec == {"name": "é\x00"} and store.get_job(j.id).name == "naïve"


@pytest.mark.cluster  # starts a process
def test_config_selects_the_backend_by_url(postgres_url, tmp_path):
    from pointmill.service.config import load_settings
    from pointmill.service.pgstore import PostgresStore
    from pointmill.service.server import Service

    cfg = tmp_path / "service.toml"
    cfg.write_text(f'store = "{postgres_url}"\n')
    svc = Service(load_settings(cfg))
    assert isinstance(svc.store, PostgresStore) and svc.store.list_jobs() == []
    svc.store.close()
    cfg.write_text('store = "svc.sqlite"\n')
    svc = Service(load_settings(cfg))
    assert isinstance(svc.store, SQLiteStore) and svc.store.path == str(tmp_path / "svc.sqlite")
    svc.store.close()
