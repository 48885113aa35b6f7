"""The Dask side of a job: a LocalCluster of single-threaded worker processes, or a connection to
a running scheduler, and how many chunks to keep in flight on it."""
from __future__ import annotations

import contextlib
import os

from pointmill.errors import ClusterError


def make_local_cluster(n_workers: int | None = None, **kwargs):
    """One single-threaded worker process per core (the pipeline is numpy-bound)."""
    from distributed import LocalCluster

    opts = dict(n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                dashboard_address=None,
                # no dashboard, and the scheduler's small HTTP server on a free port, not 8787
                scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"})
    opts.update(kwargs)
    return LocalCluster(**opts)


def connect(cleanup: contextlib.ExitStack, scheduler: str | None = None, n_workers: int | None = None):
    """A Dask client: of ``scheduler`` (``tcp://HOST:PORT``), or of a new LocalCluster; both are
    closed by ``cleanup``. Raises :class:`ClusterError` naming the scheduler when it cannot be reached."""
    from distributed import Client

    try:
        if scheduler is None:
            cluster = cleanup.enter_context(make_local_cluster(n_workers))
            return cleanup.enter_context(Client(cluster))
        return cleanup.enter_context(Client(scheduler, timeout="30s"))
    except OSError as exc:
        raise ClusterError(f"cannot reach the Dask scheduler {scheduler or '(local)'}: {exc}") from exc


def default_window(client) -> int:
    """Chunks in flight: two per worker thread, so none idles while results come back."""
    try:
        threads = sum(client.nthreads().values())
    except Exception:  # noqa: BLE001
        threads = 0
    return max(2, 2 * threads)
