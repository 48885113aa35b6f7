"""The Dask side of a job: a LocalCluster of single-threaded worker processes, or a connection to
a running scheduler, and how many chunks to keep in flight on it.

Local workers are forked from a *forkserver* (where the platform has one) that has already
imported what a worker needs (:data:`WORKER_MODULES`): a worker then starts in a few
milliseconds instead of spending a second and a half importing numpy, numba, zarr and
pointmill, and the forkserver itself is single-threaded, so forking it is safe (unlike forking
the driver, whose event-loop threads may hold locks). :func:`prestart` starts the forkserver
early, so that its imports overlap with the job's planning.
"""
from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os

from pointmill.errors import ClusterError

log = logging.getLogger(__name__)

#: What the forkserver imports before forking workers (every module a chunk task imports)
WORKER_MODULES = ("distributed", "pointmill.workers.preload")


def start_method() -> str:
    """``forkserver`` where the platform has it, else ``spawn`` (Dask's default)."""
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


def prestart() -> bool:
    """Start the forkserver local workers fork from, with :data:`WORKER_MODULES` preloaded (in the
    background: it imports while this process plans). Idempotent; False where there is none."""
    if start_method() != "forkserver":
        return False
    from multiprocessing import forkserver

    try:
        forkserver.set_forkserver_preload(list(WORKER_MODULES))
        forkserver.ensure_running()
    except Exception:  # noqa: BLE001 - Dask starts it itself, or spawns
        log.debug("could not start the forkserver", exc_info=True)
        return False
    return True


def make_local_cluster(n_workers: int | None = None, **kwargs):
    """One single-threaded worker process per core (the pipeline is numpy-bound), forked from the
    preloaded forkserver (see the module's docstring)."""
    import dask
    from distributed import LocalCluster

    opts = dict(n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                dashboard_address=None,
                # no dashboard, and the scheduler's small HTTP server on a free port, not 8787
                scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"})
    opts.update(kwargs)
    if not opts.get("processes", True):
        return LocalCluster(**opts)
    method = start_method()
    if method == "forkserver":
        prestart()
    # the method is read whenever a nanny (re)starts its worker, so it stays set for the process
    dask.config.set({"distributed.worker.multiprocessing-method": method})
    return LocalCluster(**opts)


#: a job whose chunks are expected to read at most this many points together (the plan's estimate,
#: buffers included) runs in this process, on threads: it would spend longer starting and stopping
#: worker processes than computing. Above it, worker processes: on a quiet machine they were as fast
#: or faster in wall time (bench/bench_real.py, alternating: lasR tiles 5.33 s against 6.22 s, IGN
#: copies 12.1 s against 12.7 s), though threads spend 20-35 % less cpu (no second import, no results
#: crossing processes); and only a worker process has a nanny to enforce a memory limit and to
#: restart it. ``POINTMILL_INPROCESS_POINTS`` overrides it (0: always worker processes).
SMALL_JOB_POINTS = 1_000_000


def small_job_points() -> float:
    v = os.environ.get("POINTMILL_INPROCESS_POINTS", "").strip()
    try:
        return float(v) if v else float(SMALL_JOB_POINTS)
    except ValueError:
        log.warning("POINTMILL_INPROCESS_POINTS=%r is not a number: using %d", v, SMALL_JOB_POINTS)
        return float(SMALL_JOB_POINTS)


def is_small(prepared) -> bool:
    """Whether ``prepared`` is small enough to run in-process (see :data:`SMALL_JOB_POINTS`)."""
    limit = small_job_points()
    if limit <= 0:
        return False
    plan = getattr(prepared, "plan", None)
    try:
        return plan is not None and float(plan.tile_points().sum()) <= limit
    except Exception:  # noqa: BLE001 - a prepared job without estimates runs on processes
        return False


def catalogue_is_small(spec) -> bool:
    """Before planning: whether the job will likely run in-process: every usable file of ``spec``'s
    catalogue together, each point read by as many chunks as a buffered tile overlaps on average
    (((tile + 2 buffer) / tile)²), reads at most :func:`small_job_points` points (then starting the
    worker forkserver early would only compete with the job for the cores)."""
    limit = small_job_points()
    if limit <= 0:
        return False
    try:
        from pointmill.catalog.db import Catalog

        tile = float(spec.tile)
        reads = ((tile + 2 * float(spec.effective_buffer())) / tile) ** 2
        with Catalog(spec.catalog, readonly=True) as cat:
            return float(cat.summary()["points"]) * reads <= limit
    except Exception:  # noqa: BLE001 - no catalogue yet, or another store: plan first, decide then
        return False


def local_options(prepared, n_workers: int | None = None) -> dict:
    """LocalCluster options for ``prepared``: in-process threads for a small job, else processes."""
    if is_small(prepared):
        return {"processes": False, "n_workers": 1, "threads_per_worker": max(1, n_workers or os.cpu_count() or 1)}
    return {}


def describe_local(opts: dict, n_workers: int | None = None) -> dict:
    """What :func:`local_options` chose, for the report's extras (``local_cluster``)."""
    if opts.get("processes", True) is False:
        return {"processes": False, "threads": int(opts.get("threads_per_worker", 1)),
                "why": f"a small job (at most {small_job_points():,.0f} points: POINTMILL_INPROCESS_POINTS)"}
    return {"processes": True, "workers": int(opts.get("n_workers") or n_workers or os.cpu_count() or 1)}


def connect(cleanup: contextlib.ExitStack, scheduler: str | None = None, n_workers: int | None = None,
            **cluster_options):
    """A Dask client: of ``scheduler`` (``tcp://HOST:PORT``), or of a new LocalCluster; both are
    closed by ``cleanup``. Raises :class:`ClusterError` naming the scheduler when it cannot be reached."""
    from distributed import Client

    try:
        if scheduler is None:
            n = cluster_options.pop("n_workers", n_workers)
            cluster = cleanup.enter_context(make_local_cluster(n, **cluster_options))
            return cleanup.enter_context(Client(cluster))
        return cleanup.enter_context(Client(scheduler, timeout="30s"))
    except OSError as exc:
        raise ClusterError(f"cannot reach the Dask scheduler {scheduler or '(local)'}: {exc}") from exc


def early_options(small: bool, n_workers: int | None = None) -> dict:
    """:func:`local_options` as guessed before planning (``small``: :func:`catalogue_is_small`)."""
    if small:
        return {"processes": False, "n_workers": 1, "threads_per_worker": max(1, n_workers or os.cpu_count() or 1)}
    return {}


def same_local(a: dict, b: dict) -> bool:
    """Whether two :func:`local_options` results start the same kind of local cluster."""
    def kind(o):
        return (o.get("processes", True), o.get("threads_per_worker"), o.get("n_workers"))

    return kind(a) == kind(b)


class EarlyCluster:
    """A local cluster started in a background thread while this process plans the job (its start,
    seconds of forking and connecting workers, overlaps the planning), taken by :meth:`take` when its
    options are the ones the plan asks for, else closed.

    Only where the workers do not inherit this process's signal handlers from the moment they start
    (forked from the forkserver, or threads of this process): see ``cmd_run._cluster``."""

    def __init__(self, opts: dict, n_workers: int | None = None, on_ready=None):
        import threading

        self.on_ready = on_ready  # called with the client in the background thread once it is up
        self.opts = dict(opts)
        self.n_workers = n_workers
        self.stack = contextlib.ExitStack()
        self.cluster = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._start, name="pointmill-cluster-start", daemon=True)
        self.thread.start()

    @classmethod
    def start(cls, small: bool, n_workers: int | None = None, on_ready=None) -> "EarlyCluster | None":
        """Start it (None where worker processes would be spawned: they need the driver's SIGINT block)."""
        if not small and start_method() != "forkserver":
            return None
        return cls(early_options(small, n_workers), n_workers, on_ready)

    def _start(self) -> None:
        try:
            opts = dict(self.opts)
            self.cluster = self.stack.enter_context(make_local_cluster(opts.pop("n_workers", self.n_workers), **opts))
            if self.on_ready is not None:
                from distributed import Client

                # a client of this thread's own (a Client is entered and left in one thread's context)
                with Client(self.cluster, set_as_default=False) as client:
                    self.on_ready(client)
        except BaseException as exc:  # noqa: BLE001 - taken as "no early cluster": the caller starts one
            self.error = exc
            self.cluster = None

    def take(self, opts: dict):
        """(cluster, the ExitStack that closes it) when the early cluster has ``opts``' kind and started;
        else None (it is closed)."""
        self.thread.join()
        if self.cluster is None or not same_local(self.opts, opts):
            if self.error is not None:
                log.debug("the early local cluster did not start: %s", self.error)
            self.close()
            return None
        return self.cluster, self.stack

    def close(self) -> None:
        self.thread.join()
        self.stack.close()


MEMORY_TOPIC = "pointmill-memory-kill"


def _memory_kills_plugin():
    from distributed.diagnostics.plugin import SchedulerPlugin

    class MemoryKills(SchedulerPlugin):
        """On the scheduler: when a nanny restarts its worker for memory (its ``worker-restart-memory``
        event), log which tasks that worker was running, under :data:`MEMORY_TOPIC`."""

        name = "pointmill-memory-kills"
        idempotent = True  # one per scheduler, however many jobs register it

        async def start(self, scheduler):
            self.scheduler = scheduler

        def log_event(self, topic, msg):
            if topic != "worker-restart-memory" or not isinstance(msg, dict):
                return
            ws = self.scheduler.workers.get(msg.get("worker"))
            keys = sorted(str(ts.key) for ts in ws.processing) if ws is not None else []
            limit = getattr(ws, "memory_limit", None) if ws is not None else None
            self.scheduler.log_event(MEMORY_TOPIC, {"worker": msg.get("worker"), "pid": msg.get("pid"),
                                                    "rss": msg.get("rss"), "limit": limit, "keys": keys})

    return MemoryKills()


def watch_memory_kills(client) -> bool:
    """Have the scheduler record which tasks a worker killed for memory was running (False when the
    scheduler cannot load pointmill's plugin: kills are then told from the nanny's own events)."""
    try:
        client.register_plugin(_memory_kills_plugin())
        return True
    except Exception:  # noqa: BLE001 - a remote scheduler without pointmill installed
        return False


def memory_kills(client) -> list[dict]:
    """Workers the nannies killed for memory so far: {worker, pid, rss, limit, keys}."""
    out = []
    try:
        for _, msg in client.get_events(MEMORY_TOPIC):
            out.append(dict(msg))
        if not out:  # no plugin: the nanny's events, without the tasks
            for _, msg in client.get_events("worker-restart-memory"):
                out.append({**dict(msg), "keys": [], "limit": None})
    except Exception:  # noqa: BLE001 - the scheduler is gone: nothing more to tell
        pass
    return out


def default_window(client) -> int:
    """Chunks in flight: two per worker thread, so none idles while results come back."""
    try:
        threads = sum(client.nthreads().values())
    except Exception:  # noqa: BLE001
        threads = 0
    return max(2, 2 * threads)
