"""Everything a chunk task imports, imported once: what the local forkserver preloads, so that the
workers forked from it start without importing anything (``service.cluster``)."""
from __future__ import annotations

import laspy  # noqa: F401
import numpy  # noqa: F401
import pyproj  # noqa: F401
import scipy.ndimage  # noqa: F401
import startinpy  # noqa: F401
import zarr  # noqa: F401

from pointmill.catalog import transform  # noqa: F401

from . import ground, noise, pipeline, raster, reader, writer  # noqa: F401
from .ground import existing, pmf, ptin, smrf  # noqa: F401  (csf imports its package when used)
