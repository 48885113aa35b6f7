"""The PostgreSQL backend of :class:`service.store.Store` (psycopg 3). All of its SQL is here;
the logic is :class:`service.sqlbase.SQLStore`'s.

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

from contextlib import contextmanager

from .sqlbase import CHUNK_COLS as _CHUNK_COLS
from .sqlbase import JOB_COLS as _JOB_COLS
from .sqlbase import SQLLedger, SQLStore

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


class PostgresStore(SQLStore):
    SQL = _SQL
    IN_BATCH = 5000
    NO_LIMIT = None

    def __init__(self, url: str, *, connect_timeout: float = 10.0):
        try:
            import psycopg
        except ImportError:
            raise RuntimeError("store = 'postgresql://...' needs psycopg: pip install 'pointmill[postgres]'") from None

        super().__init__()
        self._psycopg = psycopg
        self.unique_violation = psycopg.errors.UniqueViolation
        self.url = url
        self.where = self._safe_url()
        self.connect_timeout = connect_timeout
        with self._tx() as cur:
            cur.execute(_SQL["lock_schema"])
            cur.execute(SCHEMA)
            self._check_schema(cur)

    def _safe_url(self) -> str:
        from urllib.parse import urlsplit

        u = urlsplit(self.url)
        host = u.hostname or ""
        return f"{u.scheme}://{u.username + '@' if u.username else ''}{host}{':' + str(u.port) if u.port else ''}{u.path}"

    @staticmethod
    def text(value):
        """PostgreSQL text cannot hold NUL; no value pointmill stores means one."""
        return value.replace("\x00", "\ufffd") if isinstance(value, str) else value

    # -- connections ----------------------------------------------------------------------
    def _connect(self):
        return self._psycopg.connect(self.url, autocommit=True, connect_timeout=int(self.connect_timeout),
                                     application_name="pointmill")

    def _dead(self, con) -> bool:
        return con.closed or con.broken  # opened anew once the server dropped it

    @contextmanager
    def _tx(self):
        """A transaction on this thread's connection (a new one if the server dropped the last)."""
        con = self._con()
        with con.transaction(), con.cursor() as cur:
            yield cur

    def _in_list(self, key, values):
        return self.SQL[key], (list(values),)


PostgresLedger = SQLLedger
