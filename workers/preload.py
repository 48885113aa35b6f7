"""Everything a chunk task imports, imported once, and its numba kernels loaded from numba's cache:
what the local forkserver preloads, so that the workers forked from it start without importing or
loading anything (``service.cluster``). Nothing is compiled here: a kernel missing from the cache
is compiled by the first chunk that needs it, as always."""
from __future__ import annotations

import logging

import laspy  # noqa: F401
import numpy  # noqa: F401
import pyproj  # noqa: F401
import scipy.ndimage  # noqa: F401
import startinpy  # noqa: F401
import zarr  # noqa: F401

from pointmill.catalog import transform  # noqa: F401

from . import ground, noise, pipeline, raster, reader, scratch, writer  # noqa: F401
from .ground import _raster, existing, pmf, ptin, smrf  # noqa: F401  (csf imports its package when used)

log = logging.getLogger(__name__)

#: modules whose kernels a chunk of the default pipeline calls
KERNEL_MODULES = (noise, raster, _raster, scratch, smrf, pmf, ptin)


def load_cached_kernels(modules=KERNEL_MODULES) -> int:
    """Load every overload numba's cache holds for the kernels of ``modules`` (for this CPU), as a
    first call would, without calling them; returns how many were loaded. Uses numba's cache
    index (internal API): any failure just leaves the kernel to its first call."""
    from numba.core.registry import CPUDispatcher

    n = 0
    for mod in modules:
        for obj in list(vars(mod).values()):
            if not isinstance(obj, CPUDispatcher) or obj.py_func.__module__ != mod.__name__:
                continue
            try:
                cache = obj._cache
                index = cache._cache_file._load_index()
                magic = obj.targetctx.codegen().magic_tuple()
                for key in index:
                    sig = key[0]
                    if key[1] != magic or tuple(sig) in obj.overloads:
                        continue
                    cres = cache.load_overload(sig, obj.targetctx)
                    if cres is None:
                        continue
                    obj._cache_hits[sig] += 1
                    if not cres.objectmode:
                        obj.targetctx.insert_user_function(cres.entry_point, cres.fndesc, [cres.library])
                    obj.add_overload(cres)
                    n += 1
            except Exception:  # noqa: BLE001 - numba internals moved: the first call loads it
                log.debug("could not preload %s.%s", mod.__name__, getattr(obj, "__name__", "?"), exc_info=True)
    return n


LOADED = load_cached_kernels()
