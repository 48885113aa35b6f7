"""The PostgreSQL backend of :class:`service.store.Store` (psycopg 3). All of its SQL is here.

Selected by a URL: ``store = "postgresql://user:password@host:5432/db"`` (or ``postgres://``;
libpq's parameters and environment variables, ``PGPASSWORD`` included, apply). Several
services may share one database: every check-then-write step is one transaction, the
oldest queued job is claimed with ``FOR UPDATE SKIP LOCKED`` so that two runners never
take the same job, and "at most one active job per output" is a partial unique index, as
in SQLite. JSON columns are text holding exactly what the SQLite backend stores.

Each thread gets its own connection, opened on first use and opened anew once the server
dropped it (a restart of PostgreSQL fails the calls in flight, not the service).
"""
from __future__ import annotations

import json
import threading
import time
from contextlib import contextmanager
from typing import Iterable, Sequence

from .errors import JobNotFoundError, JobStateError, OutputBusyError
from .machine import ChunkState, JobState
from .store import TRANSITIONS, ChunkRecord, JobRecord, Ledger, Store, new_job_id, normalise_output

SCHEMA_VERSION = 1

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    seq BIGSERIAL,
    spec TEXT NOT NULL,
    state TEXT NOT NULL,
    output TEXT NOT NULL,
    name TEXT,
    created_at DOUBLE PRECISION NOT NULL,
    started_at DOUBLE PRECISION,
    finished_at DOUBLE PRECISION,
    progress TEXT NOT NULL DEFAULT '{}',
    error TEXT,
    report TEXT,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
    schedule TEXT,
    owner TEXT,
    runs INTEGER NOT NULL DEFAULT 0
);
CREATE UNIQUE INDEX IF NOT EXISTS jobs_one_active_per_output ON jobs(output)
    WHERE state IN ('queued', 'running');
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs(state, created_at);
CREATE TABLE IF NOT EXISTS chunks (
    job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    key TEXT NOT NULL,
    state TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    worker TEXT,
    fingerprint TEXT,
    points BIGINT NOT NULL DEFAULT 0,
    seconds DOUBLE PRECISION,
    timings TEXT NOT NULL DEFAULT '{}',
    error TEXT,
    updated_at DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (job_id, key)
);
"""

_JOB_COLS = ("id, spec, state, output, name, created_at, started_at, finished_at, progress, error, report, "
             "cancel_requested, schedule, owner, runs")
_CHUNK_COLS = "key, state, attempts, worker, fingerprint, points, seconds, timings, error, updated_at"

_SQL = {
    "lock_schema": "SELECT pg_advisory_xact_lock(7079021)",  # one CREATE at a time across services
    "insert_job": f"INSERT INTO jobs ({_JOB_COLS}) VALUES (%s, %s, 'queued', %s, %s, %s, NULL, NULL, '{{}}', NULL, "
                  "NULL, FALSE, %s, %s, 0)",
    "active_for_output": "SELECT id FROM jobs WHERE output = %s AND state IN ('queued', 'running')",
    "get_job": f"SELECT {_JOB_COLS} FROM jobs WHERE id = %s",
    "get_job_for_update": f"SELECT {_JOB_COLS} FROM jobs WHERE id = %s FOR UPDATE",
    "list_jobs": f"SELECT {_JOB_COLS} FROM jobs ORDER BY created_at DESC, seq DESC LIMIT %s",
    "list_jobs_in": f"SELECT {_JOB_COLS} FROM jobs WHERE state = ANY(%s) ORDER BY created_at DESC, seq DESC LIMIT %s",
    "oldest_queued": "SELECT id FROM jobs WHERE state = 'queued' ORDER BY created_at, seq LIMIT 1 "
                     "FOR UPDATE SKIP LOCKED",
    "claim": "UPDATE jobs SET state = 'running', started_at = COALESCE(started_at, %s), runs = runs + 1 "
             "WHERE id = %s",
    "set_state": "UPDATE jobs SET state = %s, error = COALESCE(%s, error), report = COALESCE(%s, report), "
                 "finished_at = CASE WHEN %s THEN %s ELSE finished_at END WHERE id = %s",
    "set_progress": "UPDATE jobs SET progress = %s WHERE id = %s",
    "flag_cancel": "UPDATE jobs SET cancel_requested = TRUE WHERE id = %s",
    "cancel_queued": "UPDATE jobs SET cancel_requested = TRUE, state = 'cancelled', finished_at = %s WHERE id = %s",
    "job_exists": "SELECT 1 FROM jobs WHERE id = %s",
    "chunk_lookup": f"SELECT {_CHUNK_COLS} FROM chunks WHERE job_id = %s AND key = ANY(%s)",
    "chunk_start": "INSERT INTO chunks AS c (job_id, key, state, attempts, fingerprint, updated_at) "
                   "VALUES (%s, %s, 'running', 1, %s, %s) "
                   "ON CONFLICT (job_id, key) DO UPDATE SET state = 'running', attempts = c.attempts + 1, "
                   "fingerprint = excluded.fingerprint, error = NULL, updated_at = excluded.updated_at "
                   "RETURNING attempts",
    "chunk_finish": "INSERT INTO chunks AS c (job_id, key, state, attempts, worker, points, seconds, timings, error, "
                    "updated_at) VALUES (%s, %s, %s, 0, %s, %s, %s, %s, %s, %s) "
                    "ON CONFLICT (job_id, key) DO UPDATE SET state = excluded.state, "
                    "worker = COALESCE(excluded.worker, c.worker), points = excluded.points, "
                    "seconds = excluded.seconds, timings = excluded.timings, error = excluded.error, "
                    "updated_at = excluded.updated_at",
    "chunk_mark": "INSERT INTO chunks AS c (job_id, key, state, attempts, error, updated_at) "
                  "VALUES (%s, %s, %s, 0, %s, %s) "
                  "ON CONFLICT (job_id, key) DO UPDATE SET state = excluded.state, "
                  "error = COALESCE(excluded.error, c.error), updated_at = excluded.updated_at",
    "chunk_counts": "SELECT state, COUNT(*) FROM chunks WHERE job_id = %s GROUP BY state",
    "chunks_all": f"SELECT {_CHUNK_COLS} FROM chunks WHERE job_id = %s ORDER BY key LIMIT %s",
    "chunks_state": f"SELECT {_CHUNK_COLS} FROM chunks WHERE job_id = %s AND state = %s ORDER BY key LIMIT %s",
    "get_meta": "SELECT value FROM meta WHERE key = %s",
    "set_meta": "INSERT INTO meta (key, value) VALUES (%s, %s) ON CONFLICT (key) DO UPDATE SET value = excluded.value",
}


def _text(v):
    """PostgreSQL text cannot hold NUL; no value pointmill stores means one."""
    return v.replace("\x00", "\ufffd") if isinstance(v, str) else v


def _job(row) -> JobRecord:
    (jid, spec, state, output, name, created, started, finished, progress, error, report, cancel, schedule,
     owner, runs) = row
    return JobRecord(id=jid, spec=json.loads(spec), state=JobState(state), output=output, name=name,
                     created_at=created, started_at=started, finished_at=finished, progress=json.loads(progress),
                     error=error, report=json.loads(report) if report else None, cancel_requested=bool(cancel),
                     schedule=schedule, owner=owner, runs=runs)


def _chunk(row) -> ChunkRecord:
    key, state, attempts, worker, fp, points, seconds, timings, error, updated = row
    return ChunkRecord(key=key, state=ChunkState(state), attempts=attempts, worker=worker, fingerprint=fp,
                       points=points, seconds=seconds, timings=json.loads(timings or "{}"), error=error,
                       updated_at=updated)


class PostgresStore(Store):
    def __init__(self, url: str, *, connect_timeout: float = 10.0):
        try:
            import psycopg
        except ImportError:
            raise RuntimeError("store = 'postgresql://...' needs psycopg: pip install 'pointmill[postgres]'") from None

        self._psycopg = psycopg
        self.url = url
        self.connect_timeout = connect_timeout
        self._local = threading.local()
        self._all: list = []
        self._lock = threading.Lock()
        with self._tx() as cur:
            cur.execute(_SQL["lock_schema"])
            cur.execute(SCHEMA)
            cur.execute(_SQL["get_meta"], ("schema_version",))
            row = cur.fetchone()
            if row is None:
                cur.execute(_SQL["set_meta"], ("schema_version", str(SCHEMA_VERSION)))
            elif int(row[0]) > SCHEMA_VERSION:
                raise RuntimeError(f"{self._safe_url()} has schema version {row[0]}; this pointmill knows "
                                   f"{SCHEMA_VERSION}")

    def _safe_url(self) -> str:
        from urllib.parse import urlsplit

        u = urlsplit(self.url)
        host = u.hostname or ""
        return f"{u.scheme}://{u.username + '@' if u.username else ''}{host}{':' + str(u.port) if u.port else ''}{u.path}"

    # -- connections ----------------------------------------------------------------------
    def _con(self):
        con = getattr(self._local, "con", None)
        if con is not None and (con.closed or con.broken):
            con = None
        if con is None:
            con = self._psycopg.connect(self.url, autocommit=True, connect_timeout=int(self.connect_timeout),
                                        application_name="pointmill")
            self._local.con = con
            with self._lock:
                self._all.append(con)
        return con

    @contextmanager
    def _tx(self):
        """A transaction on this thread's connection (a new one if the server dropped the last)."""
        con = self._con()
        with con.transaction(), con.cursor() as cur:
            yield cur

    def _query(self, sql: str, params=(), one: bool = False):
        with self._tx() as cur:
            cur.execute(sql, params)
            return cur.fetchone() if one else cur.fetchall()

    def close(self):
        with self._lock:
            for con in self._all:
                try:
                    con.close()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
            self._all.clear()
        self._local = threading.local()

    # -- jobs -------------------------------------------------------------------------------
    def create_job(self, spec, *, output, name=None, schedule=None, owner=None):
        output = normalise_output(output)
        jid = new_job_id()
        try:
            with self._tx() as cur:
                cur.execute(_SQL["active_for_output"], (output,))
                other = cur.fetchone()
                if other is not None:
                    raise OutputBusyError(output, other[0])
                cur.execute(_SQL["insert_job"], (jid, json.dumps(spec), _text(output), _text(name), time.time(),
                                                 _text(schedule), _text(owner)))
        except self._psycopg.errors.UniqueViolation:  # a concurrent writer won the race
            other = self._query(_SQL["active_for_output"], (output,), one=True)
            raise OutputBusyError(output, other[0] if other else "?") from None
        return self.get_job(jid)

    def get_job(self, job_id):
        if not isinstance(job_id, str) or "\x00" in job_id:
            raise JobNotFoundError(str(job_id))
        row = self._query(_SQL["get_job"], (job_id,), one=True)
        if row is None:
            raise JobNotFoundError(job_id)
        return _job(row)

    def list_jobs(self, states: Iterable[JobState] | None = None, limit=100):
        if states is None:
            rows = self._query(_SQL["list_jobs"], (int(limit),))
        else:
            vals = [JobState(s).value for s in states]
            if not vals:
                return []
            rows = self._query(_SQL["list_jobs_in"], (vals, int(limit)))
        return [_job(r) for r in rows]

    def claim(self, job_id=None):
        if job_id is not None and "\x00" in job_id:
            raise JobNotFoundError(job_id)
        with self._tx() as cur:
            if job_id is None:
                cur.execute(_SQL["oldest_queued"])
                row = cur.fetchone()
                if row is None:
                    return None
                job_id = row[0]
            cur.execute(_SQL["get_job_for_update"], (job_id,))
            row = cur.fetchone()
            if row is None:
                raise JobNotFoundError(job_id)
            if JobState(row[2]).terminal:
                return None
            cur.execute(_SQL["claim"], (time.time(), job_id))
        return self.get_job(job_id)

    def set_state(self, job_id, state, *, error=None, report=None):
        state = JobState(state)
        try:
            with self._tx() as cur:
                cur.execute(_SQL["get_job_for_update"], (job_id,))
                row = cur.fetchone()
                if row is None:
                    raise JobNotFoundError(job_id)
                cur_state = JobState(row[2])
                if state is not cur_state and state not in TRANSITIONS.get(cur_state, set()):
                    raise JobStateError(f"job {job_id} is {cur_state.value}; it cannot become {state.value}")
                cur.execute(_SQL["set_state"], (state.value, _text(error),
                                                json.dumps(report) if report is not None else None,
                                                state.terminal, time.time(), job_id))
        except self._psycopg.errors.UniqueViolation:  # back to queued while another job took the output
            out = self.get_job(job_id).output
            other = self._query(_SQL["active_for_output"], (out,), one=True)
            raise OutputBusyError(out, other[0] if other else "?") from None
        return self.get_job(job_id)

    def set_progress(self, job_id, progress):
        with self._tx() as cur:
            cur.execute(_SQL["set_progress"], (json.dumps(progress), job_id))

    def request_cancel(self, job_id):
        if "\x00" in job_id:
            raise JobNotFoundError(job_id)
        with self._tx() as cur:
            cur.execute(_SQL["get_job_for_update"], (job_id,))
            row = cur.fetchone()
            if row is None:
                raise JobNotFoundError(job_id)
            state = JobState(row[2])
            if state.terminal:
                raise JobStateError(f"job {job_id} is already {state.value}")
            if state is JobState.QUEUED:
                cur.execute(_SQL["cancel_queued"], (time.time(), job_id))
            else:
                cur.execute(_SQL["flag_cancel"], (job_id,))
        return self.get_job(job_id)

    def ledger(self, job_id):
        if "\x00" in job_id or self._query(_SQL["job_exists"], (job_id,), one=True) is None:
            raise JobNotFoundError(job_id)
        return PostgresLedger(self, job_id)

    def get_meta(self, key):
        row = self._query(_SQL["get_meta"], (_text(key),), one=True)
        return None if row is None else row[0]

    def set_meta(self, key, value):
        with self._tx() as cur:
            cur.execute(_SQL["set_meta"], (_text(key), _text(value)))


class PostgresLedger(Ledger):
    def __init__(self, store: PostgresStore, job_id: str):
        self.store = store
        self.job_id = job_id

    def lookup(self, keys: Sequence[str]):
        keys = [_text(k) for k in keys]
        out: dict[str, ChunkRecord] = {}
        for i in range(0, len(keys), 5000):
            for row in self.store._query(_SQL["chunk_lookup"], (self.job_id, keys[i:i + 5000])):
                rec = _chunk(row)
                out[rec.key] = rec
        return out

    def start(self, key, fingerprint):
        with self.store._tx() as cur:
            cur.execute(_SQL["chunk_start"], (self.job_id, _text(key), _text(fingerprint), time.time()))
            (attempts,) = cur.fetchone()
        return attempts

    def finish(self, key, state, *, worker=None, points=0, seconds=None, timings=None, error=None):
        with self.store._tx() as cur:
            cur.execute(_SQL["chunk_finish"], (self.job_id, _text(key), ChunkState(state).value, _text(worker),
                                               int(points), seconds, json.dumps(timings or {}), _text(error),
                                               time.time()))

    def mark(self, key, state, error=None):
        with self.store._tx() as cur:
            cur.execute(_SQL["chunk_mark"], (self.job_id, _text(key), ChunkState(state).value, _text(error),
                                             time.time()))

    def counts(self):
        return {state: n for state, n in self.store._query(_SQL["chunk_counts"], (self.job_id,))}

    def chunks(self, state=None, limit=None):
        lim = None if limit is None else int(limit)
        if state is None:
            rows = self.store._query(_SQL["chunks_all"], (self.job_id, lim))
        else:
            rows = self.store._query(_SQL["chunks_state"], (self.job_id, ChunkState(state).value, lim))
        return [_chunk(r) for r in rows]
