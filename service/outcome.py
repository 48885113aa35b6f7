"""A chunk's outcome as plain data: made on the worker by :func:`execute_chunk`, read by the driver."""
from __future__ import annotations

import time
import traceback
from typing import Callable

from .retry import is_retryable


def worker_address() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except Exception:  # not on a worker (tests calling directly)
        return None


def event_sink(topic: str | None, key: str):
    """A sink for :func:`pointmill.workers.events.stage` that sends each event of chunk ``key`` to
    the driver as a Dask worker event on ``topic`` (None off a worker, or without a topic)."""
    if not topic:
        return None
    try:
        from distributed import get_worker

        worker = get_worker()
    except Exception:  # noqa: BLE001 - not on a worker
        return None

    def sink(name: str, info: dict) -> None:
        worker.log_event(topic, {"key": key, "stage": name, **info})

    return sink


def execute_chunk(chunk_fn: Callable, task, context, events: str | None = None, extra: dict | None = None) -> dict:
    """Run one chunk on a worker and report the outcome as plain data.

    ``extra`` (keyword arguments for ``chunk_fn``: the scratch store's ``bins`` and the files to
    ``skip``) is passed only when given, so any ``chunk_fn(task, context)`` still works.
    Exceptions are caught here, on the worker, and turned into strings: exception types
    with custom constructors do not always survive pickling back to the client, and the
    retry decision needs the exception object itself. ``events``: the Dask event topic the
    chunk's stage events go to (see :mod:`pointmill.workers.events`).
    """
    from pointmill.workers.events import reporting

    t0 = time.perf_counter()
    worker = worker_address()
    try:
        with reporting(event_sink(events, getattr(task, "key", ""))):
            result = chunk_fn(task, context, **extra) if extra else chunk_fn(task, context)
    except Exception as exc:  # noqa: BLE001 - every failure becomes a ledger entry
        return {
            "ok": False, "worker": worker, "seconds": time.perf_counter() - t0,
            "error": f"{type(exc).__name__}: {exc}", "error_type": type(exc).__name__,
            "retryable": is_retryable(exc), "path": getattr(exc, "path", None),
            "traceback": traceback.format_exc(limit=20),
        }
    return {"ok": True, "worker": worker, "seconds": time.perf_counter() - t0, "result": result,
            "peak_rss_mb": peak_rss_mb()}


def peak_rss_mb() -> float | None:
    """The peak resident memory of this process so far (MiB), None where unknown."""
    try:
        import resource
        import sys

        r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return r / (1 << 20) if sys.platform == "darwin" else r / 1024
    except (ImportError, OSError):
        return None


def result_fields(result) -> dict:
    """The fields the driver records from a chunk function's result (an object or a dict)."""
    def get(name, default):
        if isinstance(result, dict):
            return result.get(name, default)
        return getattr(result, name, default)

    return {
        "points": int(get("points", 0) or 0),
        "seconds": get("seconds", None),
        "status": get("status", "done"),
        "timings": dict(get("timings", {}) or {}),
        "warnings": list(get("warnings", []) or []),
        "skipped_files": list(get("skipped_files", []) or []),
        "lost": list(get("lost", []) or []),
    }
