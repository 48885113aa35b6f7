"""``auto``: SMRF whose parameters follow the terrain, cell by cell.

Two SMRF passes, with the ``flat_*`` and the ``steep_*`` parameter sets. A cell is
*steep* when, within ``terrain_radius`` of it, at least half of the cells of the steep
pass's provisional DEM slope more than ``terrain_slope``; a point takes the verdict of
the steep pass in steep cells and of the flat pass elsewhere. The statistic counts cells
(integer box sums, exact), so it is the same in every chunk whose buffer covers the
stated neighbourhood: seam-free like SMRF itself. The defaults (the two sets, the slope,
the radius) were chosen by leave-one-out over every vendor-classified sample file
(``bench/bench_ground.py --auto``).
"""
from __future__ import annotations

import math
import numpy as np
from pydantic import Field

from .registry import GroundParams, register
from .smrf import SmrfParams, candidates, smrf_surface

class AutoParams(GroundParams):
    """Parameters of ``auto``: the two SMRF parameter sets and the terrain rule between them."""

    cell: float = Field(1.0, gt=0, le=10, description="cell size of both SMRF passes and of the terrain rule (m)")
    flat_slope: float = Field(0.1, gt=0, le=10, description="SMRF slope where the terrain is not steep")
    flat_window: float = Field(30.0, gt=0, le=200, description="SMRF window (m) where the terrain is not steep")
    flat_threshold: float = Field(0.3, ge=0, le=10, description="SMRF threshold (m) where the terrain is not steep")
    flat_scalar: float = Field(1.25, ge=0, le=20, description="SMRF scalar where the terrain is not steep")
    steep_slope: float = Field(0.15, gt=0, le=10, description="SMRF slope where the terrain is steep")
    steep_window: float = Field(30.0, gt=0, le=200, description="SMRF window (m) where the terrain is steep")
    steep_threshold: float = Field(0.3, ge=0, le=10, description="SMRF threshold (m) where the terrain is steep")
    steep_scalar: float = Field(1.25, ge=0, le=20, description="SMRF scalar where the terrain is steep")
    terrain_slope: float = Field(
        0.25, gt=0, le=10, description="a cell is steep when at least half the cells within terrain_radius have a "
                                       "steeper provisional DEM (of the steep pass) than this (rise over run)")
    terrain_radius: float = Field(20.0, ge=0, le=100, description="half-width (m) of the square of the terrain rule")
    last_returns_only: bool = Field(
        True, description="only last (and only) returns can be ground, when return numbers are given")

    def smrf_params(self, which: str) -> SmrfParams:
        """The SMRF parameters of the ``"flat"`` or the ``"steep"`` pass."""
        return SmrfParams(cell=self.cell, last_returns_only=self.last_returns_only,
                          **{k: getattr(self, f"{which}_{k}") for k in SET_FIELDS})

    def radius_cells(self) -> int:
        return math.ceil(self.terrain_radius / self.cell - 1e-9)

    def neighbourhood(self) -> float:
        # a point: the flat pass's verdict, or the steep pass's; the rule at its cell reads the
        # steep pass's DEM slope within radius_cells, each of which reaches that pass's neighbourhood
        f, s = self.smrf_params("flat"), self.smrf_params("steep")
        return max(f.neighbourhood(), s.neighbourhood() + self.radius_cells() * self.cell)


SET_FIELDS = ("slope", "window", "threshold", "scalar")


def steep_cells(dem: np.ndarray, slope: np.ndarray, terrain_slope: float, radius: int,
                rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """At cells (``rows``, ``cols``): whether at least half of the DEM's cells within ``radius``
    cells (a square) slope more than ``terrain_slope`` (cells without DEM do not count)."""
    valid = np.isfinite(dem)
    n_valid = _box_count(_table(valid), radius, rows, cols)
    n_above = _box_count(_table(valid & (slope > terrain_slope)), radius, rows, cols)
    return (2 * n_above >= n_valid) & (n_above > 0)


def _table(mask: np.ndarray) -> np.ndarray:
    """Summed-area table of a boolean grid (int64, exact), with a leading row and column of 0."""
    s = np.zeros((mask.shape[0] + 1, mask.shape[1] + 1), np.int64)
    np.cumsum(np.cumsum(mask, axis=0, dtype=np.int64), axis=1, out=s[1:, 1:])
    return s


def _box_count(s: np.ndarray, r: int, rows, cols) -> np.ndarray:
    """Number of True cells within ``r`` cells (Chebyshev) of each (row, col), from its table."""
    nr, nc = s.shape[0] - 1, s.shape[1] - 1
    i0, i1 = np.clip(rows - r, 0, nr), np.clip(rows + r + 1, 0, nr)
    j0, j1 = np.clip(cols - r, 0, nc), np.clip(cols + r + 1, 0, nc)
    return s[i1, j1] - s[i0, j1] - s[i1, j0] + s[i0, j0]


def smrf_pass(x, y, z, params: SmrfParams, cand, origin):
    """(grid, ground mask, provisional DEM, its slope) of one SMRF pass (as :func:`smrf.smrf`)."""
    grid, zpro, slope = smrf_surface(x, y, z, params, cand, origin)
    thr = params.threshold + params.scalar * grid.at_points(slope)
    with np.errstate(invalid="ignore"):
        return grid, cand & (np.abs(z - grid.bilinear(zpro, x, y)) <= thr), zpro, slope


@register("auto", AutoParams, description="SMRF with its parameters chosen cell by cell from the terrain's slope",
          reference="Pingel, Clarke & McBride 2013; the rule: bench/bench_ground.py --auto (leave-one-out)")
def auto(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: AutoParams | None = None, *,
         return_number=None, number_of_returns=None, origin=(0.0, 0.0), **_ignored) -> np.ndarray:
    """Boolean ground mask of the points (local float64 coordinates; ``origin`` places the cells)."""
    params = params or AutoParams()
    n = len(x)
    cand = candidates(n, return_number, number_of_returns, params.last_returns_only)
    if not cand.any():
        return np.zeros(n, bool)
    grid, flat, _, _ = smrf_pass(x, y, z, params.smrf_params("flat"), cand, origin)
    _, steep, dem, slope = smrf_pass(x, y, z, params.smrf_params("steep"), cand, origin)
    r = params.radius_cells()
    if dem.size <= n:  # per cell, then gathered: cheaper than per point on dense data (same integers)
        cells = steep_cells(dem, slope, params.terrain_slope, r, np.arange(dem.shape[0])[:, None],
                            np.arange(dem.shape[1])[None, :])
        where = grid.at_points(cells)
    else:
        where = steep_cells(dem, slope, params.terrain_slope, r, grid.row, grid.col)
    return np.where(where, steep, flat)
