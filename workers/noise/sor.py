"""Statistical outliers and isolated points: k-NN distances against their local window statistics."""
from __future__ import annotations

import math

import numba
import numpy as np

from ..grids import CellGrid, cells_near_box
from ..knn import _knn_mean
from ..stages.noise import NoiseStage as NoiseParams


@numba.njit(cache=True, nogil=True)
def _box_sums(grid, h):
    nr, nc = grid.shape[0], grid.shape[1]
    out = np.zeros_like(grid)
    for i in range(nr):
        for j in range(nc):
            for di in range(-h, h + 1):
                ii = i + di
                if ii < 0 or ii >= nr:
                    continue
                for dj in range(-h, h + 1):
                    jj = j + dj
                    if jj < 0 or jj >= nc:
                        continue
                    for k in range(grid.shape[2]):
                        out[i, j, k] += grid[ii, jj, k]
    return out


# fixed-point scales of the window sums (d <= 100 m: sums stay exact up to ~2·10^7 points
# per window); integers add up to the same total in any order, floats do not
_S1 = 2.0 ** 32
_S2 = 2.0 ** 24


@numba.njit(cache=True, nogil=True)
def _cell_sums(flat, ncell, d):
    """Per cell: number of points, sum of d, sum of d², in fixed point (int64)."""
    acc = np.zeros((ncell, 3), np.int64)
    for i in range(flat.shape[0]):
        c = flat[i]
        v = d[i]
        acc[c, 0] += 1
        acc[c, 1] += np.int64(math.floor(v * _S1 + 0.5))
        acc[c, 2] += np.int64(math.floor(v * v * _S2 + 0.5))
    return acc


def _local_stats(x, y, d, p: NoiseParams, cells=None, origin=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of ``d`` (0 <= d <= 100) over the points in each point's
    window of (2·sor_window_cells+1)² cells of ``sor_cell`` m (``cells``: the points'
    :class:`~workers.grids.CellGrid` of ``sor_cell``, if already known)."""
    if cells is None:
        cells = CellGrid.of(x, y, float(p.sor_cell), pad=0, origin=origin)
    flat, nr, nc = cells.flat, cells.nrows, cells.ncols
    acc = _cell_sums(flat, nr * nc, np.asarray(d, np.float64))
    box = _box_sums(acc.reshape(nr, nc, 3), p.sor_window_cells).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):  # windows without points
        cnt = box[:, 0].astype(np.float64)
        mu = box[:, 1] / _S1 / cnt
        sd = np.sqrt(np.maximum(box[:, 2] / _S2 / cnt - mu * mu, 0.0))
    return mu[flat], sd[flat]


def _sor_isolated(x, y, z, p: NoiseParams, origin=(0.0, 0.0), need=None) -> tuple[np.ndarray, np.ndarray]:
    """(statistical outliers, isolated points). With ``need`` (a local box, closed), only the
    verdicts of the points in it are computed (the others are False): the k-NN distances of
    the points in the windows of its cells, among the points within the bound of those."""
    n = len(x)
    if n < 2 or not (p.sor or p.isolated):
        return np.zeros(n, bool), np.zeros(n, bool)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    k = max(p.sor_k, p.isolated_min_neighbours)
    bound = max(p.sor_max_distance, p.isolated_radius)
    kk = int(max(1, min(k, n - 1)))  # as knn clamps k
    j = p.isolated_min_neighbours - 1
    jcol = j if (p.isolated and j < kk) else -1
    if need is not None:
        # the points in the windows of the cells of ``need`` (whole cells, so that their sums are those
        # of all the points) are searched, among those within the bound of them
        c = float(p.sor_cell)
        w = p.sor_window_cells
        data = cells_near_box(x, y, origin, c, need, w + math.ceil(bound / c - 1e-9))
        xd, yd = x[data], y[data]
        query = cells_near_box(xd, yd, origin, c, need, w)
        sor = np.zeros(n, bool)
        iso = np.zeros(n, bool)
        if not query.any():
            return sor, iso
        corner = (float(x.min()), float(y.min()))  # the whole set's: the distances keep their bits
        d, dist_j = _knn_mean(xd, yd, z[data], kk, bound, min(p.sor_k, kk), p.sor_max_distance, jcol,
                              query=query, corner=corner)
        d[~query] = 0.0  # not searched: they weigh only in windows outside ``need``
        if jcol >= 0:
            dist_j[~query] = 0.0
        sd, id_ = _verdicts(xd, yd, d, dist_j, jcol, p, origin)
        inside = (xd >= need[0]) & (xd <= need[2]) & (yd >= need[1]) & (yd <= need[3])
        sor[data] = sd & inside
        iso[data] = id_ & inside
        return sor, iso
    # d = mean of min(knn distance, sor_max_distance) over the sor_k nearest, without the (n, k) arrays
    d, dist_j = _knn_mean(x, y, z, kk, bound, min(p.sor_k, kk), p.sor_max_distance, jcol)
    return _verdicts(x, y, d, dist_j, jcol, p, origin)


def _verdicts(x, y, d, dist_j, jcol: int, p: NoiseParams, origin) -> tuple[np.ndarray, np.ndarray]:
    """(sor, isolated) of points with their k-NN statistics ``d`` and ``dist_j``."""
    n = len(x)
    cells = CellGrid.of(x, y, float(p.sor_cell), pad=0, origin=origin)
    mu, sd = _local_stats(x, y, d, p, cells)
    sor = np.zeros(n, bool)
    if p.sor:
        sor = (d > mu + p.sor_multiplier * sd) & (d > p.sor_min_ratio * mu)
    iso = np.zeros(n, bool)
    if p.isolated:
        far = dist_j > p.isolated_radius if jcol >= 0 else np.ones(n, bool)
        # relative to the local spacing, so that sparse (thinned) clouds are not all
        # "isolated": most points around must have neighbours, and this one must be far
        # beyond their typical distance
        far_frac, _ = _local_stats(x, y, far.astype(np.float64), p, cells)
        iso = far & (far_frac < 0.5) & ((dist_j if jcol >= 0 else np.inf) > p.isolated_ratio * mu)
    return sor, iso
