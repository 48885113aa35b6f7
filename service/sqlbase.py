"""What the SQL backends of :class:`service.store.Store` share: every check-then-write step,
the row mapping and the ledger. A backend (:mod:`service.sqlstore`, :mod:`service.pgstore`)
brings its connection handling, its schema and its SQL (``SQL``, one statement per step,
in its own dialect), and says how it spells an ``IN`` list.

A transaction is ``with self._tx() as c:``, where ``c.execute(sql, params)`` returns an
object with ``fetchone()`` and ``fetchall()`` (a DB-API cursor).
"""
from __future__ import annotations

import abc
import json
import threading
import time
from contextlib import AbstractContextManager
from typing import Iterable, Sequence

from .errors import JobNotFoundError, JobStateError, OutputBusyError
from .machine import ChunkState, JobState
from .store import TRANSITIONS, ChunkRecord, JobRecord, Ledger, Store, new_job_id, normalise_output

SCHEMA_VERSION = 1

JOB_COLS = ("id, spec, state, output, name, created_at, started_at, finished_at, progress, error, report, "
            "cancel_requested, schedule, owner, runs")
CHUNK_COLS = "key, state, attempts, worker, fingerprint, points, seconds, timings, error, updated_at"


def job_record(row) -> JobRecord:
    (jid, spec, state, output, name, created, started, finished, progress, error, report, cancel, schedule,
     owner, runs) = row
    return JobRecord(id=jid, spec=json.loads(spec), state=JobState(state), output=output, name=name,
                     created_at=created, started_at=started, finished_at=finished, progress=json.loads(progress),
                     error=error, report=json.loads(report) if report else None, cancel_requested=bool(cancel),
                     schedule=schedule, owner=owner, runs=runs)


def chunk_record(row) -> ChunkRecord:
    key, state, attempts, worker, fp, points, seconds, timings, error, updated = row
    return ChunkRecord(key=key, state=ChunkState(state), attempts=attempts, worker=worker, fingerprint=fp,
                       points=points, seconds=seconds, timings=json.loads(timings or "{}"), error=error,
                       updated_at=updated)


def _job_id(job_id) -> str:
    """No job id holds a NUL (PostgreSQL text cannot): such an id names no job, in either backend."""
    if not isinstance(job_id, str) or "\x00" in job_id:
        raise JobNotFoundError(str(job_id))
    return job_id


class _Never(Exception):
    """Raised by nothing: the default for a backend that has no unique-index error to catch."""


class SQLStore(Store):
    """The logic of a SQL store; subclasses set the class attributes and the three hooks."""

    SQL: dict[str, str]
    IN_BATCH: int = 500          # keys per chunk lookup
    NO_LIMIT: object = None      # the LIMIT parameter meaning "all rows"

    def __init__(self):
        self._local = threading.local()
        self._all: list = []
        self._lock = threading.Lock()

    # -- hooks ------------------------------------------------------------------------------
    @abc.abstractmethod
    def _connect(self):
        """A new connection for this thread."""

    @abc.abstractmethod
    def _tx(self) -> AbstractContextManager:
        """A transaction on this thread's connection, yielding a cursor-like ``c``."""

    @abc.abstractmethod
    def _in_list(self, key: str, values: Sequence) -> tuple[str, tuple]:
        """Statement ``key`` with its ``IN`` list spelled for ``values``, and the list's parameters."""

    unique_violation: type[BaseException] = _Never  # the driver's unique-index error
    where: str = ""  # how the store names itself in errors

    @staticmethod
    def text(value):
        """A text parameter as the backend can hold it."""
        return value

    # -- connections ------------------------------------------------------------------------
    def _con(self):
        con = getattr(self._local, "con", None)
        if con is not None and self._dead(con):
            con = None
        if con is None:
            con = self._connect()
            self._local.con = con
            with self._lock:
                self._all.append(con)
        return con

    def _dead(self, con) -> bool:
        return False

    def _query(self, sql: str, params=(), one: bool = False):
        with self._tx() as c:
            cur = c.execute(sql, params)
            return cur.fetchone() if one else cur.fetchall()

    def _check_schema(self, c) -> None:
        row = c.execute(self.SQL["get_meta"], ("schema_version",)).fetchone()
        if row is None:
            c.execute(self.SQL["set_meta"], ("schema_version", str(SCHEMA_VERSION)))
        elif int(row[0]) > SCHEMA_VERSION:
            raise RuntimeError(f"{self.where} has schema version {row[0]}; this pointmill knows {SCHEMA_VERSION}")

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
    def _busy(self, output: str) -> OutputBusyError:
        other = self._query(self.SQL["active_for_output"], (output,), one=True)
        return OutputBusyError(output, other[0] if other else "?")

    def create_job(self, spec, *, output, name=None, schedule=None, owner=None):
        output = normalise_output(output)
        jid = new_job_id()
        t = self.text
        try:
            with self._tx() as c:
                other = c.execute(self.SQL["active_for_output"], (output,)).fetchone()
                if other is not None:
                    raise OutputBusyError(output, other[0])
                c.execute(self.SQL["insert_job"], (jid, json.dumps(spec), t(output), t(name), time.time(),
                                                   t(schedule), t(owner)))
        except self.unique_violation:  # a concurrent writer won the race
            raise self._busy(output) from None
        return self.get_job(jid)

    def get_job(self, job_id):
        row = self._query(self.SQL["get_job"], (_job_id(job_id),), one=True)
        if row is None:
            raise JobNotFoundError(job_id)
        return job_record(row)

    def list_jobs(self, states: Iterable[JobState] | None = None, limit=100):
        if states is None:
            rows = self._query(self.SQL["list_jobs"], (int(limit),))
        else:
            vals = [JobState(s).value for s in states]
            if not vals:
                return []
            sql, params = self._in_list("list_jobs_in", vals)
            rows = self._query(sql, (*params, int(limit)))
        return [job_record(r) for r in rows]

    def claim(self, job_id=None):
        if job_id is not None:
            _job_id(job_id)
        with self._tx() as c:
            if job_id is None:
                row = c.execute(self.SQL["oldest_queued"]).fetchone()
                if row is None:
                    return None
                job_id = row[0]
            row = c.execute(self.SQL["get_job_for_update"], (job_id,)).fetchone()
            if row is None:
                raise JobNotFoundError(job_id)
            if JobState(row[2]).terminal:
                return None
            c.execute(self.SQL["claim"], (time.time(), job_id))
        return self.get_job(job_id)

    def set_state(self, job_id, state, *, error=None, report=None):
        state = JobState(state)
        try:
            with self._tx() as c:
                row = c.execute(self.SQL["get_job_for_update"], (_job_id(job_id),)).fetchone()
                if row is None:
                    raise JobNotFoundError(job_id)
                cur = JobState(row[2])
                if state is not cur and state not in TRANSITIONS.get(cur, set()):
                    raise JobStateError(f"job {job_id} is {cur.value}; it cannot become {state.value}")
                c.execute(self.SQL["set_state"], (state.value, self.text(error),
                                                  json.dumps(report) if report is not None else None,
                                                  state.terminal, time.time(), job_id))
        except self.unique_violation:  # back to queued while another job took the output
            raise self._busy(self.get_job(job_id).output) from None
        return self.get_job(job_id)

    def set_progress(self, job_id, progress):
        with self._tx() as c:
            c.execute(self.SQL["set_progress"], (json.dumps(progress), job_id))

    def request_cancel(self, job_id):
        with self._tx() as c:
            row = c.execute(self.SQL["get_job_for_update"], (_job_id(job_id),)).fetchone()
            if row is None:
                raise JobNotFoundError(job_id)
            state = JobState(row[2])
            if state.terminal:
                raise JobStateError(f"job {job_id} is already {state.value}")
            if state is JobState.QUEUED:
                c.execute(self.SQL["cancel_queued"], (time.time(), job_id))
            else:
                c.execute(self.SQL["flag_cancel"], (job_id,))
        return self.get_job(job_id)

    def ledger(self, job_id):
        if self._query(self.SQL["job_exists"], (_job_id(job_id),), one=True) is None:
            raise JobNotFoundError(job_id)
        return SQLLedger(self, job_id)

    def get_meta(self, key):
        row = self._query(self.SQL["get_meta"], (self.text(key),), one=True)
        return None if row is None else row[0]

    def set_meta(self, key, value):
        with self._tx() as c:
            c.execute(self.SQL["set_meta"], (self.text(key), self.text(value)))


class SQLLedger(Ledger):
    def __init__(self, store: SQLStore, job_id: str):
        self.store = store
        self.job_id = job_id

    def lookup(self, keys: Sequence[str]):
        s = self.store
        keys = [s.text(k) for k in keys]
        out: dict[str, ChunkRecord] = {}
        for i in range(0, len(keys), s.IN_BATCH):
            sql, params = s._in_list("chunk_lookup", keys[i:i + s.IN_BATCH])
            for row in s._query(sql, (self.job_id, *params)):
                rec = chunk_record(row)
                out[rec.key] = rec
        return out

    def start(self, key, fingerprint):
        s = self.store
        with s._tx() as c:
            (attempts,) = c.execute(s.SQL["chunk_start"], (self.job_id, s.text(key), s.text(fingerprint),
                                                           time.time())).fetchone()
        return attempts

    def finish(self, key, state, *, worker=None, points=0, seconds=None, timings=None, error=None):
        s = self.store
        with s._tx() as c:
            c.execute(s.SQL["chunk_finish"], (self.job_id, s.text(key), ChunkState(state).value, s.text(worker),
                                              int(points), seconds, json.dumps(timings or {}), s.text(error),
                                              time.time()))

    def mark(self, key, state, error=None):
        s = self.store
        with s._tx() as c:
            c.execute(s.SQL["chunk_mark"], (self.job_id, s.text(key), ChunkState(state).value, s.text(error),
                                            time.time()))

    def counts(self):
        return {state: n for state, n in self.store._query(self.store.SQL["chunk_counts"], (self.job_id,))}

    def chunks(self, state=None, limit=None):
        s = self.store
        lim = s.NO_LIMIT if limit is None else int(limit)
        if state is None:
            rows = s._query(s.SQL["chunks_all"], (self.job_id, lim))
        else:
            rows = s._query(s.SQL["chunks_state"], (self.job_id, ChunkState(state).value, lim))
        return [chunk_record(r) for r in rows]
