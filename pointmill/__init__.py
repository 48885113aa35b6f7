"""pointmill: airborne LiDAR → seam-free DSM, DTM, CHM and urban morphology Zarr mosaics on Dask.

The public face is small; everything else lives in ``pointmill.catalog`` (what data
exists), ``pointmill.workers`` (the per-chunk stages) and ``pointmill.service`` (jobs,
the runner, the HTTP API, the CLI). Names are imported lazily so that ``import
pointmill`` stays cheap.
"""
from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

__version__ = "0.1.0"

__all__ = ["Client", "JobSpec", "run", "open_mosaic", "__version__"]

_LAZY = {
    "Client": ("pointmill.service.client", "Client"),
    "JobSpec": ("pointmill.service.spec", "JobSpec"),
    "run": ("pointmill.service.jobs", "run"),
    "open_mosaic": ("pointmill.service.jobs", "open_mosaic"),
}

if TYPE_CHECKING:  # pragma: no cover
    from pointmill.service.jobs import open_mosaic, run
    from pointmill.service.client import Client
    from pointmill.service.spec import JobSpec


def _configure_kernel_cache() -> None:
    from ._numba import configure

    try:
        configure()
    except Exception:  # noqa: BLE001 - never stop an import over where a cache goes
        pass


_configure_kernel_cache()


def __getattr__(name: str):
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'pointmill' has no attribute {name!r}") from None
    value = getattr(import_module(module), attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
