"""The SQLite backend of :class:`service.store.Store`. All of its SQL is here;
the logic is :class:`service.sqlbase.SQLStore`'s.

WAL mode with ``synchronous=NORMAL``: a committed transaction survives the process being
killed (only a power cut can lose the last ones), readers never block the writer, and
several processes may open the same file. Each thread gets its own connection; writes
run in ``BEGIN IMMEDIATE`` transactions so that check-then-write steps are atomic.

"At most one active job per output" is enforced by the database itself, with a partial
unique index over the outputs of queued and running jobs.
"""
from __future__ import annotations

import sqlite3
from contextlib import contextmanager
from pathlib import Path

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
    spec TEXT NOT NULL,
    state TEXT NOT NULL,
    output TEXT NOT NULL,
    name TEXT,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    progress TEXT NOT NULL DEFAULT '{}',
    error TEXT,
    report TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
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
    points INTEGER NOT NULL DEFAULT 0,
    seconds REAL,
    timings TEXT NOT NULL DEFAULT '{}',
    error TEXT,
    updated_at REAL NOT NULL,
    PRIMARY KEY (job_id, key)
) WITHOUT ROWID;
"""

_SQL = {
    "insert_job": f"INSERT INTO jobs ({_JOB_COLS}) VALUES (?, ?, 'queued', ?, ?, ?, NULL, NULL, '{{}}', NULL, "
                  "NULL, 0, ?, ?, 0)",
    "active_for_output": "SELECT id FROM jobs WHERE output = ? AND state IN ('queued', 'running')",
    "get_job": f"SELECT {_JOB_COLS} FROM jobs WHERE id = ?",
    "get_job_for_update": f"SELECT {_JOB_COLS} FROM jobs WHERE id = ?",  # BEGIN IMMEDIATE holds the lock
    "list_jobs": f"SELECT {_JOB_COLS} FROM jobs ORDER BY created_at DESC, rowid DESC LIMIT ?",
    "list_jobs_in": f"SELECT {_JOB_COLS} FROM jobs WHERE state IN ({{marks}}) "
                    "ORDER BY created_at DESC, rowid DESC LIMIT ?",
    "oldest_queued": "SELECT id FROM jobs WHERE state = 'queued' ORDER BY created_at, rowid LIMIT 1",
    "claim": "UPDATE jobs SET state = 'running', started_at = COALESCE(started_at, ?), runs = runs + 1 "
             "WHERE id = ?",
    "set_state": "UPDATE jobs SET state = ?, error = COALESCE(?, error), report = COALESCE(?, report), "
                 "finished_at = CASE WHEN ? THEN ? ELSE finished_at END WHERE id = ?",
    "set_progress": "UPDATE jobs SET progress = ? WHERE id = ?",
    "flag_cancel": "UPDATE jobs SET cancel_requested = 1 WHERE id = ?",
    "cancel_queued": "UPDATE jobs SET cancel_requested = 1, state = 'cancelled', finished_at = ? WHERE id = ?",
    "job_exists": "SELECT 1 FROM jobs WHERE id = ?",
    "chunk_lookup": f"SELECT {_CHUNK_COLS} FROM chunks WHERE job_id = ? AND key IN ({{marks}})",
    "chunk_start": "INSERT INTO chunks (job_id, key, state, attempts, fingerprint, updated_at) "
                   "VALUES (?, ?, 'running', 1, ?, ?) "
                   "ON CONFLICT (job_id, key) DO UPDATE SET state = 'running', attempts = attempts + 1, "
                   "fingerprint = excluded.fingerprint, error = NULL, updated_at = excluded.updated_at "
                   "RETURNING attempts",
    "chunk_finish": "INSERT INTO chunks (job_id, key, state, attempts, worker, points, seconds, timings, error, "
                    "updated_at) VALUES (?, ?, ?, 0, ?, ?, ?, ?, ?, ?) "
                    "ON CONFLICT (job_id, key) DO UPDATE SET state = excluded.state, "
                    "worker = COALESCE(excluded.worker, worker), points = excluded.points, "
                    "seconds = excluded.seconds, timings = excluded.timings, error = excluded.error, "
                    "updated_at = excluded.updated_at",
    "chunk_mark": "INSERT INTO chunks (job_id, key, state, attempts, error, updated_at) VALUES (?, ?, ?, 0, ?, ?) "
                  "ON CONFLICT (job_id, key) DO UPDATE SET state = excluded.state, "
                  "error = COALESCE(excluded.error, error), updated_at = excluded.updated_at",
    "chunk_counts": "SELECT state, COUNT(*) FROM chunks WHERE job_id = ? GROUP BY state",
    "chunks_all": f"SELECT {_CHUNK_COLS} FROM chunks WHERE job_id = ? ORDER BY key LIMIT ?",
    "chunks_state": f"SELECT {_CHUNK_COLS} FROM chunks WHERE job_id = ? AND state = ? ORDER BY key LIMIT ?",
    "get_meta": "SELECT value FROM meta WHERE key = ?",
    "set_meta": "INSERT INTO meta (key, value) VALUES (?, ?) "
                "ON CONFLICT (key) DO UPDATE SET value = excluded.value",
}


class SQLiteStore(SQLStore):
    SQL = _SQL
    IN_BATCH = 500  # SQLite's default limit is 999 parameters
    NO_LIMIT = -1
    unique_violation = sqlite3.IntegrityError

    def __init__(self, path: str | Path):
        super().__init__()
        self.path = self.where = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        con = self._con()
        con.executescript(SCHEMA)
        self._check_schema(con)

    def _connect(self) -> sqlite3.Connection:
        con = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=NORMAL")
        con.execute("PRAGMA foreign_keys=ON")
        con.execute("PRAGMA busy_timeout=30000")
        return con

    @contextmanager
    def _tx(self):
        con = self._con()
        con.execute("BEGIN IMMEDIATE")
        try:
            yield con
        except BaseException:
            con.execute("ROLLBACK")
            raise
        else:
            con.execute("COMMIT")

    def _query(self, sql, params=(), one=False):
        cur = self._con().execute(sql, params)  # a read needs no write lock: readers never wait in WAL mode
        return cur.fetchone() if one else cur.fetchall()

    def _in_list(self, key, values):
        return self.SQL[key].format(marks=", ".join("?" * len(values))), tuple(values)


SQLiteLedger = SQLLedger
