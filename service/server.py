"""The long-running service: the store, the job runners, the scheduler and the HTTP API.

:class:`Service` owns the store and one Dask client shared by its jobs. Job runner threads
(``concurrent_jobs`` of them) claim queued jobs and run them with
:func:`pointmill.service.jobs.run`, writing the ledger as chunks finish. On start, jobs left
``running`` by a previous process (it crashed or was killed) are resumed first: chunks the
ledger holds as done are not recomputed. A clean shutdown halts running jobs without
ending them, so they too resume on the next start.

``serve(settings)`` runs all of it under uvicorn; ``pointmill serve`` calls it.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

from pointmill.errors import ServiceError
from .machine import JobState, RetryPolicy
from .schedules import Scheduler, ScheduleSpec
from .spec import JobSpec, SpecError
from .store import JobRecord, Store, open_store

log = logging.getLogger(__name__)


def check_against_catalog(spec: JobSpec, limits=None) -> None:
    """Cheap checks that need the catalogue (run at submission, before any work).

    Raises :class:`SpecError` naming ``catalog`` (missing, not a pointmill catalogue,
    unreadable), ``area`` (outside every usable file of the catalogue, or with no area: the
    catalogue's extent over ``limits``) or ``tile`` (a chunk would read more points than
    ``limits`` allow, from the files' point densities). The full planning happens when the
    job runs.
    """
    import sqlite3

    from pointmill.catalog.db import Catalog
    from pointmill.errors import CatalogError

    try:
        cat = Catalog(spec.catalog, readonly=True)
    except CatalogError as exc:
        raise SpecError([("catalog", str(exc))]) from None
    except Exception as exc:  # noqa: BLE001 - permissions...
        raise SpecError([("catalog", f"cannot open catalogue {spec.catalog}: {type(exc).__name__}")]) from None
    try:
        _check_catalog(cat, spec, limits)
    except sqlite3.DatabaseError as exc:  # not SQLite, or SQLite without the catalogue's tables
        raise SpecError([("catalog", f"{spec.catalog} is not a pointmill catalogue ({exc}); make one with "
                                     f"'pointmill catalog scan'")]) from None
    finally:
        cat.close()


def _check_catalog(cat, spec: JobSpec, limits) -> None:
    import numpy as np

    from pointmill.catalog.plan import catalog_extent, file_boxes_in
    from pointmill.errors import CatalogError

    from .area import job_area

    area = job_area(spec)
    if area is None:
        if not any(True for _ in cat.files("ok")):
            raise SpecError([("catalog", f"catalogue {spec.catalog} holds no usable file")])
        if spec.mode != "incremental":  # files far apart, a mostly empty area: a 422 listing the groups
            from pointmill.catalog.grid import TileGrid

            from .preflight import check_data_extent

            check_data_extent(cat, spec, TileGrid(spec.tile, spec.cell))
        if limits is not None:
            from pointmill.catalog.crs import misplaced_files

            try:  # files set aside at planning (lost_files) are not part of the extent
                bbox = catalog_extent(cat, spec.crs, misplaced_files(cat, spec.crs))
            except CatalogError as exc:
                raise SpecError([("catalog", str(exc))]) from None
            errors = limits.check_extent(bbox, spec.tile, spec.cell, field="catalog")
            if errors:
                raise SpecError(errors)
        ids = None
    else:
        ids = cat.query_lonlat(area.lonlat_bounds())
        if not ids:
            raise SpecError([("area", f"the area {list(map(float, area.bbox))} lies outside every usable file of the "
                                      f"catalogue {spec.catalog}")])
    if limits is None:
        return
    # the densest file, spread evenly over its box, over one buffered chunk
    records = [r for r in (cat.files("ok") if ids is None else (cat.get(i) for i in ids)) if r.point_count]
    if not records:
        return
    boxes = file_boxes_in(records, spec.crs)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    counts = np.array([r.point_count for r in records], np.float64)
    ok = np.isfinite(area) & (area > 0)
    if not ok.any():
        return
    density = np.where(ok, counts / np.where(ok, area, 1.0), 0.0)
    k = int(np.argmax(density))
    side = spec.tile + 2 * spec.effective_buffer()
    points = min(float(density[k]) * side * side, float(counts.sum()))
    errors = limits.check_points(points, f"{density[k]:.1f} points/m² in {records[k].path}")
    if errors:
        raise SpecError(errors)


class Service:
    def __init__(self, settings, *, store: Store | None = None, client=None,
                 clock: Callable[[], float] = time.time, checker: Callable[[JobSpec], None] | None = None,
                 prepare: Callable | None = None, chunk_fn: Callable | None = None):
        from .auth import Authenticator

        self.settings = settings
        self.store = store if store is not None else open_store(settings.store)
        self.auth = Authenticator(settings.tokens, settings.tokens_file)  # the file is read again when it changes
        self.roots = settings.roots()
        self.limits = settings.limits
        self._client = client
        self._own_cluster = None
        self._client_lock = threading.Lock()
        self.clock = clock
        self.checker = checker if checker is not None else (lambda spec: check_against_catalog(spec, self.limits))
        self.prepare = prepare if prepare is not None else self.prepare_confined
        self.chunk_fn = chunk_fn
        self._cancel: dict[str, threading.Event] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._resume: list[str] = []
        self.scheduler = Scheduler(list(settings.schedules), self.store, self.submit_scheduled, clock=clock,
                                   grace=settings.misfire_grace)
        self.started = False

    # -- submissions -------------------------------------------------------------------------
    def validate(self, data: dict) -> JobSpec:
        """The spec, its paths resolved and confined to the roots, within the limits, its ``mode``
        fit for what is at the output, checked against its catalogue; or SpecError."""
        from .modes import check_mode

        if not isinstance(data, dict):
            raise SpecError([("<body>", "a job spec is a JSON object")])
        spec = JobSpec.parse(data)
        spec = self.roots.confine_spec(spec)  # before anything opens a path
        spec.check_limits(self.limits)
        check_mode(spec)
        self.checker(spec)
        return spec

    def prepare_confined(self, spec: JobSpec):
        """:func:`service.job.prepare_job` under the service's roots and limits: the paths are
        checked again (a symlink may have changed since the submission), and so is every file
        of the plan, before anything is written."""
        from .job import prepare_job

        spec = self.roots.confine_spec(spec)
        return prepare_job(spec, limits=self.limits,
                           check_files=lambda paths: self.roots.check_files(paths, "catalog"))

    def submit(self, data: dict, *, owner: str | None = None, schedule: str | None = None) -> JobRecord:
        spec = self.validate(data)
        job = self.store.create_job(spec.model_dump(mode="json"), output=spec.output, name=spec.name,
                                    owner=owner, schedule=schedule)
        log.info("job %s queued (%s) by %s", job.id, spec.output, owner or schedule or "?")
        self._wake.set()
        return job

    def submit_scheduled(self, sched: ScheduleSpec, slot: float) -> str:
        spec = sched.job_spec()
        if sched.rescan:
            self.rescan(spec["catalog"], sched.rescan, assume_crs=sched.assume_crs)
        return self.submit(spec, owner=f"schedule:{sched.name}", schedule=sched.name).id

    @staticmethod
    def rescan(catalog_path: str, paths: list[str], assume_crs: str | None = None) -> None:
        from pointmill.catalog.db import Catalog
        from pointmill.catalog.scan import scan

        with Catalog(catalog_path) as cat:
            res = scan(cat, paths, assume_crs=assume_crs)
        log.info("rescanned %s into %s: %s", paths, catalog_path, res)

    def cancel(self, job_id: str, by=None) -> JobRecord:
        """Cancel a job; ``by`` (a :class:`~service.auth.Principal`) must own it or hold ``admin``."""
        if by is not None and "admin" not in by.scopes:
            owner = self.store.get_job(job_id).owner
            if owner != by.name:
                from .errors import ScopeError

                raise ScopeError(f"job {job_id} belongs to {owner or 'nobody'!r}; only its owner or a token "
                                 f"with the 'admin' scope can cancel it")
        job = self.store.request_cancel(job_id)
        with self._lock:
            ev = self._cancel.get(job_id)
        if ev is not None:
            ev.set()
        return job

    # -- Dask ----------------------------------------------------------------------------------
    def dask_client(self):
        with self._client_lock:
            if self._client is not None and self._own_cluster is None and self._client.status != "running":
                # the scheduler went away (a job failed on it): the next job connects again
                log.warning("the Dask client of %s is %s; connecting again", self.settings.scheduler,
                            self._client.status)
                try:
                    self._client.close(timeout=5)
                except Exception:  # noqa: BLE001 - it is gone either way
                    pass
                self._client = None
            if self._client is None:
                from distributed import Client

                from .cluster import make_local_cluster

                if self.settings.scheduler:
                    self._client = Client(self.settings.scheduler, timeout="30s")
                else:
                    self._own_cluster = make_local_cluster(self.settings.n_workers, **self.cluster_options())
                    self._client = Client(self._own_cluster)
                    log.info("LocalCluster at %s", self._own_cluster.scheduler_address)
            return self._client

    def cluster_options(self) -> dict:
        """LocalCluster options: the scheduler and workers on the loopback; the dashboard (only with
        ``dashboard = true``) on the service's own address, else no HTTP server beyond the loopback."""
        s = self.settings
        host = s.host or "127.0.0.1"
        if s.dashboard:
            addr = f"[{host}]:{s.dashboard_port}" if ":" in host else f"{host}:{s.dashboard_port}"
            return {"host": "127.0.0.1", "dashboard_address": addr, "scheduler_kwargs": {"dashboard": True}}
        return {"host": "127.0.0.1", "dashboard_address": None,
                "scheduler_kwargs": {"dashboard": False, "dashboard_address": "127.0.0.1:0"}}

    # -- running ---------------------------------------------------------------------------------
    def start(self) -> None:
        if self.started:
            return
        self.started = True
        self._stop.clear()
        self._resume = [j.id for j in reversed(self.store.list_jobs([JobState.RUNNING], limit=10_000))]
        if self._resume:
            log.info("resuming %d job(s): %s", len(self._resume), ", ".join(self._resume))
        # connect to (or start) the Dask cluster now rather than when the first job arrives
        t = threading.Thread(target=self._warm_up, name="pointmill-cluster", daemon=True)
        t.start()
        self._threads.append(t)
        for i in range(self.settings.concurrent_jobs):
            t = threading.Thread(target=self._runner_loop, name=f"pointmill-runner-{i}", daemon=True)
            t.start()
            self._threads.append(t)
        if self.scheduler.schedules:
            t = threading.Thread(target=self.scheduler.run, args=(self._stop,), name="pointmill-scheduler",
                                 daemon=True)
            self.scheduler.thread = t
            t.start()
            self._threads.append(t)

    def health(self) -> dict:
        """Liveness of the parts that must not die silently: the job runner threads and the
        scheduler thread (with each schedule's last and next run). ``status`` is ``ok`` only when
        every started part is alive; otherwise ``degraded``, with the ``problems`` named. A
        schedule whose last fire failed is listed under ``warnings``."""
        problems = []
        runners = [t for t in self._threads if t.name.startswith("pointmill-runner-")]
        alive = sum(t.is_alive() for t in runners)
        if self.started and alive < self.settings.concurrent_jobs:
            problems.append(f"{self.settings.concurrent_jobs - alive} of {self.settings.concurrent_jobs} job runner "
                            f"thread(s) died")
        sched = self.scheduler.health()
        if self.started and not sched["ok"]:
            problems.append("the scheduler thread is dead: no schedule fires" if not sched["thread_alive"]
                            else "the scheduler thread has not ticked for a while")
        # a schedule whose last fire failed is a warning: the service itself is fine
        warnings = [f"schedule {d['name']}: {d['error']}" for d in sched["schedules"] if d.get("error")]
        return {"status": "degraded" if problems else "ok", "running": self.started, "problems": problems,
                "warnings": warnings,
                "runners": {"alive": alive, "expected": self.settings.concurrent_jobs if self.started else 0},
                "scheduler": sched}

    def _warm_up(self) -> None:
        try:
            self.dask_client()
        except Exception:  # noqa: BLE001 - each job retries, and fails with the reason
            log.exception("cannot start or reach the Dask cluster")

    def stop(self, timeout: float = 30.0) -> None:
        """Halt: running jobs stay ``running`` in the store and resume on the next start."""
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()
        self.started = False
        with self._client_lock:
            if self._own_cluster is not None:
                self._client.close()
                self._own_cluster.close()
                self._client = self._own_cluster = None

    def _next_job(self) -> JobRecord | None:
        with self._lock:
            job = None
            while self._resume and job is None:
                job = self.store.claim(self._resume.pop(0))
            if job is None:
                job = self.store.claim()
        if job is not None and job.runs > 1 and (job.spec or {}).get("mode") in ("full", "replace"):
            # a job picked up again after a crash or a halt finishes the mosaic it started: its
            # tiles already done are kept (a 'replace' must not delete its own work)
            job.spec = {**job.spec, "mode": "resume"}
        return job

    def _runner_loop(self) -> None:
        while not self._stop.is_set():
            try:
                job = self._next_job()
            except Exception:  # noqa: BLE001
                log.exception("cannot claim a job")
                job = None
            if job is None:
                self._wake.wait(self.settings.poll_interval)
                self._wake.clear()
                continue
            try:
                self.run_one(job)
            except Exception as exc:  # noqa: BLE001 - one broken job must not stop the service
                log.exception("job %s failed", job.id)
                try:
                    self.store.set_state(job.id, JobState.FAILED, error=f"{type(exc).__name__}: {exc}")
                except ServiceError:
                    pass

    def run_one(self, job: JobRecord) -> JobState:
        """Run (or resume) one claimed job to its end; returns the state it was left in.

        The job goes through :func:`pointmill.service.jobs.run`, the path every job takes, so its
        report lands in the mosaic (``pointmill:report``, with the job id) as well as in the store.
        """
        from . import jobs

        cancel = threading.Event()
        with self._lock:
            self._cancel[job.id] = cancel
        try:
            if job.cancel_requested:
                self.store.set_state(job.id, JobState.CANCELLED, error="cancelled before it started")
                return JobState.CANCELLED
            try:
                spec = JobSpec.parse(job.spec, source=f"job {job.id}")
                prepare = self.prepare
                if prepare is None:
                    from .job import prepare_job as prepare
                prepared = prepare(spec)
            except Exception as exc:  # noqa: BLE001 - a spec or catalogue problem found at planning
                self.store.set_state(job.id, JobState.FAILED, error=f"{type(exc).__name__}: {exc}")
                return JobState.FAILED
            log.info("job %s: %d chunks (run %d)", job.id, prepared.total, job.runs)
            s = self.settings
            report = jobs.run(spec, prepared=prepared, job_id=job.id, client=self.dask_client(),
                              ledger=self.store.ledger(job.id), progress=self._progress_writer(job.id, cancel),
                              cancel=cancel, stop=self._stop, max_in_flight=s.max_in_flight,
                              policy=RetryPolicy(max_attempts=s.max_attempts, base_delay=s.retry_delay),
                              chunk_fn=self.chunk_fn, progress_interval=1.0)
            if report.state is JobState.RUNNING:  # halted by stop(): resumed on the next start
                log.info("job %s halted; it resumes on the next start", job.id)
                return JobState.RUNNING
            d = jobs.report_dict(report, job.id)
            self.store.set_progress(job.id, self._progress_dict(report))
            self.store.set_state(job.id, report.state, error=report.error, report=d)
            log.info("job %s %s", job.id, report.state.value)
            return report.state
        finally:
            with self._lock:
                self._cancel.pop(job.id, None)

    @staticmethod
    def _progress_dict(report) -> dict:
        return {"state": report.state.value, "total": report.total, "done": report.complete,
                "failed": report.failed, "running": 0, "retrying": 0, "skipped": report.skipped,
                "points": report.points, "elapsed": report.elapsed, "points_per_s": report.points_per_s,
                "eta_s": 0.0}

    def _progress_writer(self, job_id: str, cancel: threading.Event):
        last_check = [0.0]

        def write(p):
            self.store.set_progress(job_id, p.to_dict())
            now = time.monotonic()
            if now - last_check[0] > 1.0:  # a cancel recorded by another process
                last_check[0] = now
                if self.store.get_job(job_id).cancel_requested:
                    cancel.set()

        return write


def serve(settings) -> None:
    """Run the API and the service under uvicorn until interrupted."""
    import uvicorn

    from .api import create_app

    service = Service(settings)
    app = create_app(service)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level)
