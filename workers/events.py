"""Progress events from inside a chunk: which stage it is in, how many points it read.

:func:`stage` is called by :mod:`workers.pipeline` as each stage starts. It does nothing
unless the caller of the chunk function set a sink for this thread with :func:`reporting`
(the driver's task wrapper does, sending each event to the driver as a Dask worker event),
so the pipeline stays free of any scheduler and costs nothing in tests or serial runs.
"""
from __future__ import annotations

import contextlib
import threading
from typing import Callable

_local = threading.local()


def stage(name: str, **info) -> None:
    """The current chunk enters stage ``name`` (``read``, then each of the job's stages by its type:
    ``noise``, ``ground``, ``dsm``, ``dtm``, ``chm``, ``morphology``; then ``write``); ``info`` holds plain numbers
    (e.g. ``points`` read)."""
    sink = getattr(_local, "sink", None)
    if sink is None:
        return
    try:
        sink(name, info)
    except Exception:  # noqa: BLE001 - progress must never fail a chunk
        pass


@contextlib.contextmanager
def reporting(sink: Callable[[str, dict], None] | None):
    """Send this thread's :func:`stage` events to ``sink(name, info)`` while inside the block."""
    old = getattr(_local, "sink", None)
    _local.sink = sink
    try:
        yield
    finally:
        _local.sink = old
