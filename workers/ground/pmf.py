"""PMF: the progressive morphological filter (Zhang, Chen, Whitman, Shan, Yan & Zhang 2003).

1. Minimum surface of the candidate points (last/only returns) on ``cell`` m cells,
   binned as floor(X / cell) of the absolute coordinates (globally aligned).
2. Windows grow exponentially, w_k = 2·b^k + 1 cells (b = 2: 3, 5, 9, 17, 33 …) up to
   ``max_window_size`` m, or linearly (w_k = 2k + 1) when ``exponential`` is false.
3. Height thresholds depend on the slope: dh_0 = ``initial_distance``,
   dh_k = slope · (w_k − w_{k−1}) · cell + initial_distance, capped at ``max_distance``.
4. For each window, the surface is opened with a disk (an octagon, see
   :mod:`workers.ground._raster`) of radius (w_k − 1)/2 and every point more than dh_k
   above the opening is non-ground.

Zhang opens the previous iteration's opened surface; because the elements grow, the
opening of an opening is the opening by the larger element (the granulometry property),
so opening the minimum surface directly with each window gives the same surface up to
the octagon's discretisation, and keeps every cell's result within 2·r_max cells of its
inputs (seam-free with buffer :meth:`PmfParams.neighbourhood`). Defaults are PDAL's
``filters.pmf`` (cell 1, slope 1, initial 0.15 m, max 2.5 m, window 33 m, exponential).
"""
from __future__ import annotations

import numpy as np
from pydantic import Field

from ._raster import CellGrid, dilate, erode, near_data
from .registry import GroundParams, register
from .smrf import candidates


class PmfParams(GroundParams):
    """Parameters of PMF (names and defaults as PDAL's ``filters.pmf``)."""

    cell: float = Field(1.0, gt=0, le=10, description="cell size of the minimum surface (m)")
    slope: float = Field(1.0, gt=0, le=10, description="terrain slope (rise over run) in the height thresholds")
    initial_distance: float = Field(0.15, ge=0, le=10, description="height threshold of the first window (m)")
    max_distance: float = Field(2.5, gt=0, le=100, description="cap on the height threshold (m)")
    max_window_size: float = Field(33.0, gt=0, le=400, description="largest window (m, full width)")
    exponential: bool = Field(True, description="windows grow as 2·2^k + 1 cells (else 2k + 1)")
    last_returns_only: bool = Field(True, description="only last (and only) returns can be ground, when return numbers are given")

    def windows(self) -> list[int]:
        """Window sizes in cells (odd)."""
        wmax = self.max_window_size / self.cell
        out = []
        k = 0
        while True:
            w = 2 * (2 ** k) + 1 if self.exponential else 2 * (k + 1) + 1
            if w > wmax + 1e-9:
                break
            out.append(w)
            k += 1
        return out or [3]

    def thresholds(self) -> list[float]:
        ws = self.windows()
        out = [self.initial_distance]
        for k in range(1, len(ws)):
            out.append(min(self.slope * (ws[k] - ws[k - 1]) * self.cell + self.initial_distance, self.max_distance))
        return out

    def neighbourhood(self) -> float:
        r = (self.windows()[-1] - 1) // 2
        return (2 * r + 2) * self.cell


PRESETS = {
    # chosen on ISPRS 12/31/52, the IGN urban and the forest tiles (bench/bench_ground.py):
    # cities need gentle slopes, 0.3 m first thresholds and windows wider than buildings;
    # forests and steep slopes small windows and high slopes.
    "urban": dict(slope=0.15, initial_distance=0.3, max_distance=3.0, max_window_size=33.0),
    "rural": dict(slope=0.3, initial_distance=0.3, max_distance=3.0, max_window_size=33.0),
    "forest": dict(slope=0.5, initial_distance=0.3, max_distance=3.0, max_window_size=17.0),
    "steep": dict(slope=1.0, initial_distance=0.5, max_distance=4.0, max_window_size=17.0),
}


def _opening(surface: np.ndarray, r: int) -> np.ndarray:
    """Opening by octagon(r), NaN = no data (ignored)."""
    valid = np.isfinite(surface)
    e = erode(np.where(valid, surface, np.inf), r)
    # only the erosions of data cells and the empty cells next to them are dilated: the same
    # whatever the grid's extent (see _raster.near_data)
    return dilate(np.where(np.isinf(e) | ~near_data(surface), -np.inf, e), r)


@register("pmf", PmfParams, description="Progressive Morphological Filter: openings with growing windows",
          reference="Zhang et al. 2003, IEEE Trans. Geosci. Remote Sens. 41(4):872-882", presets=PRESETS)
def pmf(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: PmfParams | None = None, *,
        return_number=None, number_of_returns=None, origin=(0.0, 0.0), **_ignored) -> np.ndarray:
    """Boolean ground mask of the points (float64 local coordinates)."""
    params = params or PmfParams()
    n = len(x)
    cand = candidates(n, return_number, number_of_returns, params.last_returns_only)
    if not cand.any():  # also when there are no points at all
        return np.zeros(n, bool)
    grid = CellGrid.of(x, y, params.cell, origin=origin)
    surface = grid.reduce_min(z, cand)
    ground = cand.copy()
    for w, dh in zip(params.windows(), params.thresholds()):
        o = _opening(surface, (w - 1) // 2)
        with np.errstate(invalid="ignore"):
            ground &= ~((z - grid.at_points(o)) > dh)
    return ground

