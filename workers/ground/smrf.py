"""SMRF: the Simple Morphological Filter (Pingel, Clarke & McBride 2013).

1. Minimum surface: the lowest candidate point per ``cell`` (binned as floor(X / cell) of
   the absolute coordinates, hence the same cells in every chunk). Candidates are last/only returns when
   return numbers are given (as PDAL's ``returns="last,only"``).
2. Low outliers: cells more than ``5·cell`` m below the closing of the surface with a
   radius-1 element are dropped (Pingel's ``progressiveFilter(-ZImin, s=5, w=1)``).
3. Objects: progressive opening with radii 1 … ceil(window / cell) cells; a cell whose
   opening drops by more than ``slope · r · cell`` between radius r−1 and r is an object.
   The disk is approximated by an octagon (see :mod:`workers.ground._raster`).
4. Provisional DEM: the surface without empty, low or object cells, filled by local plane
   fits (multi-scale normalised convolution, reach ceil(window / cell) cells) instead of
   Pingel's global spring inpainting, so that the result is seam-free.
5. A candidate point is ground when ``|z − DEM(x, y)| ≤ threshold + scalar · slope(DEM)``,
   with the DEM interpolated bilinearly between cell centres.

Differences from PDAL's ``filters.smrf`` (which uses a diamond element and k-NN filling):
empty cells are ignored by the morphology rather than filled first, the element is an
octagon close to Pingel's disk, and the filling is local. Parameters and defaults are
PDAL's.
"""
from __future__ import annotations

import math

import numba
import numpy as np
from pydantic import Field

from ._raster import CellGrid, close_radius1, fill_planar, progressive_openings, slope_of
from .registry import GroundParams, register


class SmrfParams(GroundParams):
    """Parameters of SMRF (names and defaults as PDAL's ``filters.smrf``)."""

    cell: float = Field(1.0, gt=0, le=10, description="cell size of the minimum surface (m)")
    slope: float = Field(0.15, gt=0, le=10, description="slope threshold (rise over run) of the progressive opening")
    window: float = Field(18.0, gt=0, le=200, description="maximum window radius (m): the largest object removed")
    threshold: float = Field(0.5, ge=0, le=10, description="elevation threshold (m) above/below the provisional DEM")
    scalar: float = Field(1.25, ge=0, le=20, description="elevation scaling factor: threshold grows by scalar × DEM slope")
    low_outlier_threshold: float = Field(
        5.0, gt=0, le=100,
        description="a cell lower than this (× cell, m) below its radius-1 closing is a low outlier (Pingel: 5)")
    last_returns_only: bool = Field(
        True, description="only last (and only) returns can be ground, when return numbers are given")

    def radius_cells(self) -> int:
        return max(1, math.ceil(self.window / self.cell - 1e-9))

    def neighbourhood(self) -> float:
        # opening: 2R cells; low-outlier closing: 2; plane fill: R; slope and bilinear: 1 + 1
        r = self.radius_cells()
        return (3 * r + 5) * self.cell


PRESETS = {
    # Chosen on ISPRS samples 12/31/52, the IGN urban tiles, the lasR/lidR forest tiles
    # and synthetic scenes (see bench/bench_ground.py), for generality rather than per
    # sample. Cities: a gentler slope and a wider window catch low, wide buildings, and a
    # 0.3 m threshold rejects low vegetation on flat ground. Forest and steep terrain:
    # steeper slopes and a larger slope-dependent tolerance (scalar) keep the ground on
    # slopes and under canopy.
    "urban": dict(slope=0.1, window=30.0, threshold=0.3, scalar=1.25),
    "rural": dict(slope=0.15, window=18.0, threshold=0.3, scalar=1.25),
    "forest": dict(slope=0.2, window=18.0, threshold=0.3, scalar=1.5),
    "steep": dict(slope=0.2, window=18.0, threshold=0.45, scalar=2.0),
}


def candidates(n: int, return_number=None, number_of_returns=None, last_only: bool = True) -> np.ndarray:
    """Points that may be ground: last/only returns when return numbers are meaningful."""
    if not last_only or return_number is None or number_of_returns is None:
        return np.ones(n, bool)
    rn = np.asarray(return_number)
    nr = np.asarray(number_of_returns)
    # files with missing return information (0) keep every point
    return (rn >= nr) | (nr == 0) | (rn == 0)


def smrf_surface(x, y, z, params: SmrfParams, cand: np.ndarray, origin=(0.0, 0.0)):
    """(grid, provisional DEM, its slope) of SMRF; exposed for the DTM and for tests."""
    grid = CellGrid.of(x, y, params.cell, origin=origin)
    zmin = grid.reduce_min(z, cand)
    with np.errstate(invalid="ignore"):
        low = (close_radius1(zmin) - zmin) > params.low_outlier_threshold * params.cell
    zmin[low] = np.nan
    r = params.radius_cells()
    radii = range(1, r + 1)
    obj = progressive_openings(zmin, radii, [params.slope * k * params.cell for k in radii])
    zpro = zmin.copy()
    zpro[obj] = np.nan
    zpro = fill_planar(zpro, r)
    return grid, zpro, slope_of(zpro, params.cell)


@register("smrf", SmrfParams, description="Simple Morphological Filter: progressive opening of a minimum surface",
          reference="Pingel, Clarke & McBride 2013, ISPRS J. Photogramm. Remote Sens. 77:21-30", presets=PRESETS)
def smrf(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: SmrfParams | None = None, *,
         return_number=None, number_of_returns=None, origin=(0.0, 0.0), **_ignored) -> np.ndarray:
    """Boolean ground mask of the points (float64 local coordinates; ``origin``: the absolute
    position of local (0, 0), which places the cells)."""
    params = params or SmrfParams()
    n = len(x)
    cand = candidates(n, return_number, number_of_returns, params.last_returns_only)
    if not cand.any():  # also when there are no points at all
        return np.zeros(n, bool)
    grid, zpro, slope = smrf_surface(x, y, z, params, cand, origin)
    # |z − DEM(x, y)| <= threshold + scalar · slope, the DEM bilinear (grid.bilinear), in one pass
    return _near_surface(np.ascontiguousarray(zpro, np.float64), np.ascontiguousarray(slope, np.float64).reshape(-1),
                         grid.flat, np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64),
                         np.asarray(cand, np.bool_), float(grid.origin[0]), float(grid.col0), float(grid.origin[1]),
                         float(grid.row0), float(grid.cell), float(params.threshold), float(params.scalar))


@numba.njit(cache=True, nogil=True)
def _near_surface(g, slope, flat, x, y, z, cand, px, qx, py, qy, cell, threshold, scalar):
    """The candidates within ``threshold + scalar · slope`` of the bilinear DEM ``g``: the arithmetic
    of :func:`workers.grids._bilinear` (NaN cells left out) and of numpy's ``threshold + scalar ·
    slope[flat]`` and ``abs(z − ze) <= thr``, bit for bit."""
    h, w = g.shape
    out = np.zeros(x.shape[0], np.bool_)
    for i in range(x.shape[0]):
        if not cand[i]:
            continue
        cx = (1.0 * x[i] + px) / cell - 0.5 - qx
        cy = (1.0 * y[i] + py) / cell - 0.5 - qy
        if not (math.isfinite(cx) and math.isfinite(cy)):
            continue
        c0 = math.floor(cx)
        r0 = math.floor(cy)
        tx = cx - c0
        ty = cy - r0
        ca = min(max(c0, 0), w - 1)
        cb = min(max(c0 + 1, 0), w - 1)
        ra = min(max(r0, 0), h - 1)
        rb = min(max(r0 + 1, 0), h - 1)
        acc = 0.0
        ws = 0.0
        v = g[ra, ca]
        if v == v:
            wt = (1 - tx) * (1 - ty)
            acc += wt * v
            ws += wt
        v = g[ra, cb]
        if v == v:
            wt = tx * (1 - ty)
            acc += wt * v
            ws += wt
        v = g[rb, ca]
        if v == v:
            wt = (1 - tx) * ty
            acc += wt * v
            ws += wt
        v = g[rb, cb]
        if v == v:
            wt = tx * ty
            acc += wt * v
            ws += wt
        if not ws > 1e-12:
            continue
        ze = acc / ws
        thr = threshold + scalar * slope[flat[i]]
        out[i] = abs(z[i] - ze) <= thr
    return out
