"""Noise classification before ground filtering (points become class 7; nothing is deleted).

Four tests, each *local*: the verdict for a point depends only on points within
:meth:`NoiseParams.neighbourhood` metres of it (in x and in y), so a chunked run equals a
single run.

- **Statistical outliers** (as PDAL's ``filters.outlier`` ``statistical``, made local): the
  mean 3-D distance ``d`` to the ``sor_k`` nearest neighbours (neighbours further than
  ``sor_max_distance`` count as that distance) is compared with the mean μ and standard
  deviation σ of ``d`` over the points in a moving window of ``(2·sor_window_cells+1)²``
  cells of ``sor_cell`` m (cells floor(X / sor_cell) of the *absolute* coordinates, so
  every chunk has the same windows whatever its tile size); a point is an outlier when
  ``d > μ + sor_multiplier·σ`` and ``d > sor_min_ratio·μ``. A global μ, σ would change
  with the chunk, hence the window; the sums are fixed-point integers, so they do not
  depend on the order the chunk holds its points in.
- **Isolated points**: fewer than ``isolated_min_neighbours`` other points within
  ``isolated_radius`` m (3-D) *and* within ``isolated_ratio`` times the local mean k-NN
  distance μ, in a window where most points do have such neighbours (so that a sparse or
  thinned cloud is not isolated everywhere).
- **Low outliers**: the lowest point of each ``low_cell`` cell (floor(X / low_cell) of the
  absolute coordinates) is what counts; a point is low noise when fewer than
  ``low_rank − 1`` of the other cells within ``low_radius`` m (and the lowest other point
  of its own cell) have their lowest point below ``z + low_threshold``: a lone point, or a
  cluster in fewer than ``low_rank − 1`` cells, far below everything around it. Canopy and
  roof returns never hide the ground this way; real depressions, ditches and valleys
  span many cells and are kept.
- **High outliers**: the same upside down with ``high_threshold`` and ``high_rank``
  (birds, clouds, multipath above roofs).
"""
from __future__ import annotations

import math

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class NoiseParams(BaseModel):
    """Options of the noise stage (``[noise]`` in a job file)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(True, description="run the noise stage at all")
    # statistical outlier removal
    sor: bool = Field(True, description="statistical outlier removal (k-NN mean distance above μ + kσ)")
    sor_k: int = Field(8, ge=1, le=64, description="neighbours in the mean distance (PDAL mean_k)")
    sor_multiplier: float = Field(3.0, gt=0, le=20, description="k in μ + kσ")
    sor_min_ratio: float = Field(3.0, ge=1, le=50, description="the mean distance must also exceed this multiple of μ")
    sor_max_distance: float = Field(10.0, gt=0, le=100, description="neighbours further than this (m) count as this far")
    sor_cell: float = Field(10.0, gt=0, le=200, description="cell (m) of the window over which μ and σ are taken")
    sor_window_cells: int = Field(2, ge=0, le=20, description="the window spans this many cells on each side")
    # isolated points
    isolated: bool = Field(False, description="flag points with too few neighbours (off by default: on the "
                                               "synthetic and IGN clouds every isolated point is also a statistical "
                                               "outlier, and the test costs as much as the SOR; switch it on when "
                                               "sor is off)")
    isolated_radius: float = Field(10.0, gt=0, le=100, description="search radius (m, 3-D) for isolated points")
    isolated_min_neighbours: int = Field(1, ge=1, le=64, description="fewer other points than this within the radius: isolated")
    isolated_ratio: float = Field(3.0, ge=1, le=100, description="…and the radius must also exceed this multiple of the local mean k-NN distance")
    # low and high outliers
    low: bool = Field(True, description="flag points well below their neighbours' lowest points")
    low_threshold: float = Field(3.0, gt=0, le=100, description="depth (m) below every other nearby point that makes a low outlier")
    low_rank: int = Field(2, ge=2, le=32, description="a point is low noise when fewer than low_rank − 1 cells around it are not far above it")
    low_cell: float = Field(1.0, gt=0, le=50, description="cell (m) of the grid of lowest/highest points the low/high tests use")
    low_radius: float = Field(3.0, gt=0, le=100, description="the low/high tests look this far (m) around the point's cell")
    low_passes: int = Field(3, ge=1, le=10, description="repeat the low/high tests without the points already flagged (peels clusters)")
    high: bool = Field(True, description="flag points well above their neighbours' highest points")
    high_threshold: float = Field(15.0, gt=0, le=1000, description="height (m) above every other nearby point that makes a high outlier")
    high_rank: int = Field(2, ge=2, le=32, description="the same for high noise")

    def neighbourhood(self) -> float:
        """How far (m, in x and in y: the chunk buffer is a box) a point's verdict depends
        on other points.

        SOR and isolated: the window reaches ``sor_window_cells`` cells beyond the point's
        own cell, and every point in it needs its k-NN distances (within the bound).
        Low/high: each pass looks h = ceil(low_radius / low_cell) cells around the
        point's cell, at cells whose lowest point the previous pass may have removed.
        """
        r = 0.0
        if self.enabled:
            if self.sor or self.isolated:  # both use the windowed statistics of k-NN distances
                bound = max(self.sor_max_distance, self.isolated_radius)
                r = max(r, (self.sor_window_cells + 1) * self.sor_cell + bound)
            if self.low or self.high:
                h = max(1, math.ceil(self.low_radius / self.low_cell - 1e-9))
                r = max(r, (self.low_passes * h + 1) * self.low_cell)
        return r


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


@numba.njit(cache=True, nogil=True)
def _grid_sort(px, py, pz, cell, ncx, ncy):
    """Points sorted by grid cell (counting sort; cell (i, j) holds int(px / cell) == i,
    int(py / cell) == j, clamped to the grid) and by z within a cell.

    Returns the order, the cell starts (ncx·ncy + 1), the sorted coordinates and the
    bounding box of each cell's points (x min, x max, y min, y max, z min, z max; empty
    cells: +inf, −inf, so that every distance to them is inf)."""
    n = px.shape[0]
    ncell = ncx * ncy
    cid = np.empty(n, np.int64)
    start = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        c = min(int(px[i] / cell), ncx - 1) + min(int(py[i] / cell), ncy - 1) * ncx
        cid[i] = c
        start[c + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    pos = start[:-1].copy()
    order = np.empty(n, np.int64)
    zs = np.empty(n)
    for i in range(n):
        c = cid[i]
        order[pos[c]] = i
        zs[pos[c]] = pz[i]
        pos[c] += 1
    for c in range(ncell):  # by z within a cell (stable: ties keep the input order)
        lo, hi = start[c], start[c + 1]
        if hi - lo <= 48:
            for a in range(lo + 1, hi):
                v = order[a]
                zv = zs[a]
                b = a - 1
                while b >= lo and zs[b] > zv:
                    order[b + 1] = order[b]
                    zs[b + 1] = zs[b]
                    b -= 1
                order[b + 1] = v
                zs[b + 1] = zv
        else:
            o = np.argsort(zs[lo:hi], kind="mergesort")
            seg = order[lo:hi][o]
            zseg = zs[lo:hi][o]
            order[lo:hi] = seg
            zs[lo:hi] = zseg
    xs = np.empty(n)
    ys = np.empty(n)
    for a in range(n):
        i = order[a]
        xs[a] = px[i]
        ys[a] = py[i]
    box = np.empty((ncell, 6))
    for c in range(ncell):
        x0 = np.inf
        x1 = -np.inf
        y0 = np.inf
        y1 = -np.inf
        for a in range(start[c], start[c + 1]):
            x0 = min(x0, xs[a])
            x1 = max(x1, xs[a])
            y0 = min(y0, ys[a])
            y1 = max(y1, ys[a])
        box[c, 0] = x0
        box[c, 1] = x1
        box[c, 2] = y0
        box[c, 3] = y1
        box[c, 4] = zs[start[c]] if start[c + 1] > start[c] else np.inf
        box[c, 5] = zs[start[c + 1] - 1] if start[c + 1] > start[c] else -np.inf
    return order, start, xs, ys, zs, box


@numba.njit(cache=True, nogil=True, inline="always")
def _mean_as_numpy(v, m):
    """``v[:m].mean()`` with numpy's own summation order (pairwise: eight partial sums for
    8 <= m <= 128), so that the result is bit-for-bit numpy's."""
    if m < 8:
        s = 0.0
        for t in range(m):
            s += v[t]
        return s / m
    r0, r1, r2, r3, r4, r5, r6, r7 = v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]
    t = 8
    while t < m - (m % 8):
        r0 += v[t]
        r1 += v[t + 1]
        r2 += v[t + 2]
        r3 += v[t + 3]
        r4 += v[t + 4]
        r5 += v[t + 5]
        r6 += v[t + 6]
        r7 += v[t + 7]
        t += 8
    s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while t < m:
        s += v[t]
        t += 1
    return s / m


@numba.njit(cache=True, nogil=True, inline="always")
def _lower_bound(zs, a0, a1, v):
    """First index in [a0, a1) (a0 < a1) with zs >= v, a1 if none (branch-free halving)."""
    n = a1 - a0
    base = a0
    while n > 1:
        half = n >> 1
        base = base + half if zs[base + half] < v else base
        n -= half
    return base + (1 if zs[base] < v else 0)


# ring 1 around a cell, nearest cells first for a point in the cell's (−x, −y) quarter
# (mirrored for the other quarters)
_RING1 = np.array([[-1, 0], [0, -1], [-1, -1], [1, 0], [0, 1], [-1, 1], [1, -1], [1, 1]], np.int64)


@numba.njit(cache=True, nogil=True, inline="always")
def _ring_cells(ring, r, ci, cj, ncx, ncy, ex0, ex1, ey0, ey1):
    """The cells of ring ``r`` around cell (ci, cj) into ``ring``; their number."""
    nring = 0
    if r == 1:
        sx = 1 if ex0 < ex1 else -1
        sy = 1 if ey0 < ey1 else -1
        for q in range(8):
            ii = ci + sx * _RING1[q, 0]
            jj = cj + sy * _RING1[q, 1]
            if 0 <= ii < ncx and 0 <= jj < ncy:
                ring[nring] = jj * ncx + ii
                nring += 1
        return nring
    for jj in range(max(cj - r, 0), min(cj + r, ncy - 1) + 1):
        step = 1 if (jj == cj - r or jj == cj + r) else 2 * r
        ii = ci - r
        while ii <= ci + r:
            if 0 <= ii < ncx:
                ring[nring] = jj * ncx + ii
                nring += 1
            ii += step
    return nring


@numba.njit(cache=True, nogil=True, inline="always")
def _unvisited_reach(r, ci, cj, ncx, ncy, cell, ex0, ex1, ey0, ey1):
    """Every point outside rings 0..r lies further (horizontally) than this; inf when no
    cell is left."""
    reach = np.inf
    if ci - r > 0:
        reach = min(reach, ex0 + r * cell)
    if ci + r < ncx - 1:
        reach = min(reach, ex1 + r * cell)
    if cj - r > 0:
        reach = min(reach, ey0 + r * cell)
    if cj + r < ncy - 1:
        reach = min(reach, ey1 + r * cell)
    return reach


# Both kernels below visit the point's own cell, then rings of cells around it until the
# k-th distance is certain. A cell is skipped when the bounding box of its points is
# already further than the current k-th distance; otherwise it is scanned from the
# point's height up and down (cells are sorted by z), each way until the z offset alone
# rules out the rest. These tests are exact in floating point (a bound computed from
# coordinates no further than a point's is never above that point's distance); only the
# ring bound, derived from cell indices, gets a 1 µm slack.
_SLACK = 1e-6


@numba.njit(cache=True, nogil=True)
def _knn8_kernel(xs, ys, zs, order, start, box, ncx, ncy, cell, k, bound, nmean, cap, jcol, out_mean, out_j):
    """The SOR's k-NN statistics for k <= 8, the k smallest squared distances held in
    registers (b0 <= … <= b7, branch-free insertion; for k < 8 the first 8 − k slots
    hold −inf). Writes, at row ``order[i]``, ``out_mean`` = mean of min(distance,
    ``cap``) over the ``nmean`` nearest and, when ``jcol`` >= 0, ``out_j`` = distance of
    neighbour ``jcol`` (inf beyond ``bound``)."""
    b2 = bound * bound
    thr0 = np.nextafter(b2, np.inf)  # "none yet": every point within the bound gets in
    maxring = int(math.ceil((bound + _SLACK) / cell)) + 1
    vals = np.empty(8)
    ring = np.empty(8 * maxring + 8, np.int64)
    lo_slot = 8 - k
    ninf = -np.inf
    for cj in range(ncy):
        for ci in range(ncx):
            c0 = cj * ncx + ci
            s0 = start[c0]
            s1 = start[c0 + 1]
            for i in range(s0, s1):
                b0 = ninf if lo_slot > 0 else thr0
                b1 = ninf if lo_slot > 1 else thr0
                b2_ = ninf if lo_slot > 2 else thr0
                b3 = ninf if lo_slot > 3 else thr0
                b4 = ninf if lo_slot > 4 else thr0
                b5 = ninf if lo_slot > 5 else thr0
                b6 = ninf if lo_slot > 6 else thr0
                b7 = thr0
                xi, yi, zi = xs[i], ys[i], zs[i]
                # own cell, from the point up, then down
                for j in range(i + 1, s1):
                    dz = zs[j] - zi
                    if dz * dz >= b7:
                        break
                    dx = xs[j] - xi
                    dy = ys[j] - yi
                    d2 = dx * dx + dy * dy
                    d2 += dz * dz
                    b7 = min(b7, max(b6, d2))
                    b6 = min(b6, max(b5, d2))
                    b5 = min(b5, max(b4, d2))
                    b4 = min(b4, max(b3, d2))
                    b3 = min(b3, max(b2_, d2))
                    b2_ = min(b2_, max(b1, d2))
                    b1 = min(b1, max(b0, d2))
                    b0 = min(b0, d2)
                for j in range(i - 1, s0 - 1, -1):
                    dz = zs[j] - zi
                    if dz * dz >= b7:
                        break
                    dx = xs[j] - xi
                    dy = ys[j] - yi
                    d2 = dx * dx + dy * dy
                    d2 += dz * dz
                    b7 = min(b7, max(b6, d2))
                    b6 = min(b6, max(b5, d2))
                    b5 = min(b5, max(b4, d2))
                    b4 = min(b4, max(b3, d2))
                    b3 = min(b3, max(b2_, d2))
                    b2_ = min(b2_, max(b1, d2))
                    b1 = min(b1, max(b0, d2))
                    b0 = min(b0, d2)
                ex0 = xi - ci * cell
                ex1 = (ci + 1) * cell - xi
                ey0 = yi - cj * cell
                ey1 = (cj + 1) * cell - yi
                r = 0
                while True:
                    reach = _unvisited_reach(r, ci, cj, ncx, ncy, cell, ex0, ex1, ey0, ey1) - _SLACK
                    if reach == np.inf or r >= maxring or (reach > 0.0 and reach * reach >= b7):
                        break
                    r += 1
                    nring = _ring_cells(ring, r, ci, cj, ncx, ncy, ex0, ex1, ey0, ey1)
                    for q in range(nring):
                        c = ring[q]
                        gx = max(max(box[c, 0] - xi, xi - box[c, 1]), 0.0)
                        gy = max(max(box[c, 2] - yi, yi - box[c, 3]), 0.0)
                        g2 = gx * gx + gy * gy
                        gz = max(max(box[c, 4] - zi, zi - box[c, 5]), 0.0)
                        if g2 + gz * gz >= b7:
                            continue
                        a0 = start[c]
                        a1 = start[c + 1]
                        m = _lower_bound(zs, a0, a1, zi)
                        for j in range(m, a1):
                            dz = zs[j] - zi
                            if g2 + dz * dz >= b7:
                                break
                            dx = xs[j] - xi
                            dy = ys[j] - yi
                            d2 = dx * dx + dy * dy
                            d2 += dz * dz
                            b7 = min(b7, max(b6, d2))
                            b6 = min(b6, max(b5, d2))
                            b5 = min(b5, max(b4, d2))
                            b4 = min(b4, max(b3, d2))
                            b3 = min(b3, max(b2_, d2))
                            b2_ = min(b2_, max(b1, d2))
                            b1 = min(b1, max(b0, d2))
                            b0 = min(b0, d2)
                        for j in range(m - 1, a0 - 1, -1):
                            dz = zs[j] - zi
                            if g2 + dz * dz >= b7:
                                break
                            dx = xs[j] - xi
                            dy = ys[j] - yi
                            d2 = dx * dx + dy * dy
                            d2 += dz * dz
                            b7 = min(b7, max(b6, d2))
                            b6 = min(b6, max(b5, d2))
                            b5 = min(b5, max(b4, d2))
                            b4 = min(b4, max(b3, d2))
                            b3 = min(b3, max(b2_, d2))
                            b2_ = min(b2_, max(b1, d2))
                            b1 = min(b1, max(b0, d2))
                            b0 = min(b0, d2)
                vals[0] = b0
                vals[1] = b1
                vals[2] = b2_
                vals[3] = b3
                vals[4] = b4
                vals[5] = b5
                vals[6] = b6
                vals[7] = b7
                for t in range(k):  # the k real slots, as distances
                    d2 = vals[lo_slot + t]
                    vals[t] = math.sqrt(d2) if d2 <= b2 else np.inf
                o = order[i]
                if jcol >= 0:
                    out_j[o] = vals[jcol]
                for t in range(nmean):
                    vals[t] = min(vals[t], cap)
                out_mean[o] = _mean_as_numpy(vals, nmean)


@numba.njit(cache=True, nogil=True, inline="always")
def _scan_slab(xs, ys, zs, i, xi, yi, zi, g2, j0, j1, step, k, bd, bi):
    """Candidates j0, j0 + step, … (not j1) of a z-sorted cell, away from zi, until the z
    gap alone (with g2, the cell's squared horizontal distance) beats the k-th distance;
    closer ones are inserted into the sorted (bd, bi)."""
    for j in range(j0, j1, step):
        dz = zs[j] - zi
        if g2 + dz * dz >= bd[k - 1]:
            break
        if j == i:
            continue
        dx = xs[j] - xi
        dy = ys[j] - yi
        d2 = dx * dx + dy * dy
        d2 += dz * dz
        if d2 < bd[k - 1]:
            t = k - 1
            while t > 0 and bd[t - 1] > d2:
                bd[t] = bd[t - 1]
                bi[t] = bi[t - 1]
                t -= 1
            bd[t] = d2
            bi[t] = j


@numba.njit(cache=True, nogil=True)
def _knn_kernel(xs, ys, zs, order, start, box, ncx, ncy, cell, k, bound, full, out_d, out_i,
                nmean, cap, jcol, out_mean, out_j):
    """The same search for any k, with the neighbours' indices. ``full``: write the k
    distances (inf beyond ``bound``) and original indices (−1) to row ``order[i]`` of
    ``out_d`` / ``out_i``; otherwise what :func:`_knn8_kernel` writes."""
    b2 = bound * bound
    thr0 = np.nextafter(b2, np.inf)
    maxring = int(math.ceil((bound + _SLACK) / cell)) + 1
    bd = np.empty(k)
    bi = np.empty(k, np.int64)
    vals = np.empty(k)
    ring = np.empty(8 * maxring + 8, np.int64)
    for cj in range(ncy):
        for ci in range(ncx):
            c0 = cj * ncx + ci
            s0 = start[c0]
            s1 = start[c0 + 1]
            for i in range(s0, s1):
                for t in range(k):
                    bd[t] = thr0
                    bi[t] = -1
                xi, yi, zi = xs[i], ys[i], zs[i]
                ex0 = xi - ci * cell
                ex1 = (ci + 1) * cell - xi
                ey0 = yi - cj * cell
                ey1 = (cj + 1) * cell - yi
                r = 0
                nring = 1
                ring[0] = c0
                while True:
                    for q in range(nring):
                        c = ring[q]
                        gx = max(max(box[c, 0] - xi, xi - box[c, 1]), 0.0)
                        gy = max(max(box[c, 2] - yi, yi - box[c, 3]), 0.0)
                        g2 = gx * gx + gy * gy
                        gz = max(max(box[c, 4] - zi, zi - box[c, 5]), 0.0)
                        if g2 + gz * gz >= bd[k - 1]:
                            continue
                        a0 = start[c]
                        a1 = start[c + 1]
                        m = _lower_bound(zs, a0, a1, zi)
                        _scan_slab(xs, ys, zs, i, xi, yi, zi, g2, m, a1, 1, k, bd, bi)  # upwards from zi
                        _scan_slab(xs, ys, zs, i, xi, yi, zi, g2, m - 1, a0 - 1, -1, k, bd, bi)  # downwards
                    reach = _unvisited_reach(r, ci, cj, ncx, ncy, cell, ex0, ex1, ey0, ey1) - _SLACK
                    if reach == np.inf or r >= maxring or (reach > 0.0 and reach * reach >= bd[k - 1]):
                        break
                    r += 1
                    nring = _ring_cells(ring, r, ci, cj, ncx, ncy, ex0, ex1, ey0, ey1)
                o = order[i]
                for t in range(k):
                    vals[t] = math.sqrt(bd[t]) if bd[t] <= b2 else np.inf
                if full:
                    for t in range(k):
                        out_d[o, t] = vals[t]
                        out_i[o, t] = order[bi[t]] if bd[t] <= b2 else -1
                else:
                    if jcol >= 0:
                        out_j[o] = vals[jcol]
                    for t in range(nmean):
                        vals[t] = min(vals[t], cap)
                    out_mean[o] = _mean_as_numpy(vals, nmean)


def _knn_run(x, y, z, k: int, bound: float, use_z: bool, full: bool, nmean: int = 0, cap: float = 0.0,
             jcol: int = -1):
    """Grid, sort and search for :func:`knn` and the SOR (1 <= ``k`` <= n − 1)."""
    n = len(x)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    x0, y0 = float(x.min()), float(y.min())
    w = max(float(x.max()) - x0, 1e-6)
    h = max(float(y.max()) - y0, 1e-6)
    # cells of ~2.5 k points: the z slab keeps the search 3-D, and fewer, fuller cells
    # cost less per point than many nearly empty ones (the result does not depend on it)
    cell = max(math.sqrt(w * h * 2.5 * k / n), 1e-3)
    ncx, ncy = int(w / cell) + 1, int(h / cell) + 1
    # the same local coordinates as ever: distances are bit-for-bit those of x - x.min()
    px, py = x - x0, y - y0
    pz = np.asarray(z, np.float64) if use_z else np.zeros(n)
    order, start, xs, ys, zs, box = _grid_sort(px, py, pz, cell, ncx, ncy)
    out_mean = np.empty(0 if full else n)
    out_j = np.empty(n if (jcol >= 0 and not full) else 0)
    if not full and k <= 8:
        _knn8_kernel(xs, ys, zs, order, start, box, ncx, ncy, cell, int(k), float(bound), int(nmean), float(cap),
                     int(jcol), out_mean, out_j)
        return None, None, out_mean, out_j
    out_d = np.empty((n if full else 0, k))
    out_i = np.empty((n if full else 0, k), np.int64)
    _knn_kernel(xs, ys, zs, order, start, box, ncx, ncy, cell, int(k), float(bound), bool(full), out_d, out_i,
                int(nmean), float(cap), int(jcol), out_mean, out_j)
    return out_d, out_i, out_mean, out_j


def knn(x, y, z, k: int, bound: float, use_z: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Exact k nearest other points (3-D, or horizontal when ``use_z`` is false) within
    ``bound`` m: (distances, indices), ascending, inf / −1 where there are fewer.

    A grid search in numba (points sorted by cell and by z within a cell; cells pruned
    by their points' bounding boxes and scanned only in the z slab that can still hold
    a neighbour), several times faster than a k-d tree for airborne point clouds. The
    distances do not depend on the cell size; among equally distant neighbours, which
    index comes first is unspecified.
    """
    n = len(x)
    k = int(max(1, min(k, n - 1))) if n > 1 else 1
    if n < 2:
        return np.full((n, k), np.inf), np.full((n, k), -1, np.int64)
    out_d, out_i, _, _ = _knn_run(x, y, z, k, bound, use_z, True)
    return out_d, out_i


def _knn_mean(x, y, z, k: int, bound: float, nmean: int, cap: float, jcol: int = -1):
    """What the SOR needs of the ``k`` nearest neighbours (3-D, within ``bound``; 1 <= k <=
    n − 1), without (n, k) arrays: per point, bit-for-bit
    ``np.minimum(d[:, :nmean], cap).mean(axis=1)`` and, when ``jcol`` >= 0, ``d[:, jcol]``,
    where ``d`` is :func:`knn`'s distances (``cap`` <= ``bound``, ``nmean`` <= ``k``)."""
    _, _, mean, dj = _knn_run(x, y, z, k, bound, True, False, nmean, cap, jcol)
    return mean, dj


@numba.njit(cache=True, nogil=True)
def _window_cells(x, y, cell, ox, oy):
    """Cell floor(X / cell), floor(Y / cell) of each point (X = x + ox: absolute) as a flat
    index (the grid shifted to start at 0), and the grid's rows and columns."""
    n = x.shape[0]
    gx = np.empty(n, np.int64)
    gy = np.empty(n, np.int64)
    for i in range(n):
        gx[i] = np.int64(np.floor((x[i] + ox) / cell))
        gy[i] = np.int64(np.floor((y[i] + oy) / cell))
    gx0, gy0 = gx.min(), gy.min()
    nc = gx.max() - gx0 + 1
    nr = gy.max() - gy0 + 1
    flat = np.empty(n, np.int64)
    for i in range(n):
        flat[i] = (gy[i] - gy0) * nc + (gx[i] - gx0)
    return flat, nr, nc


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
    window of (2·sor_window_cells+1)² cells of ``sor_cell`` m (``cells``:
    :func:`_window_cells` of the points, if already known)."""
    if cells is None:
        cells = _window_cells(np.asarray(x, np.float64), np.asarray(y, np.float64), float(p.sor_cell),
                              float(origin[0]), float(origin[1]))
    flat, nr, nc = cells
    acc = _cell_sums(flat, nr * nc, np.asarray(d, np.float64))
    box = _box_sums(acc.reshape(nr, nc, 3), p.sor_window_cells).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):  # windows without points
        cnt = box[:, 0].astype(np.float64)
        mu = box[:, 1] / _S1 / cnt
        sd = np.sqrt(np.maximum(box[:, 2] / _S2 / cnt - mu * mu, 0.0))
    return mu[flat], sd[flat]


def _sor_isolated(x, y, z, p: NoiseParams, origin=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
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
    # d = mean of min(knn distance, sor_max_distance) over the sor_k nearest, without the (n, k) arrays
    d, dist_j = _knn_mean(x, y, z, kk, bound, min(p.sor_k, kk), p.sor_max_distance, jcol)
    cells = _window_cells(x, y, float(p.sor_cell), float(origin[0]), float(origin[1]))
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


@numba.njit(cache=True, nogil=True)
def _cell_grid(x, y, cell, ox, oy):
    """Points sorted by cell floor(X / cell), floor(Y / cell) (X = x + ox: absolute; the grid
    shifted to start at 0; counting sort, stable): (order, cell starts, ncx, ncy)."""
    n = x.shape[0]
    gx = np.empty(n, np.int64)
    gy = np.empty(n, np.int64)
    for i in range(n):
        gx[i] = np.int64(np.floor((x[i] + ox) / cell))
        gy[i] = np.int64(np.floor((y[i] + oy) / cell))
    gx0, gy0 = gx.min(), gy.min()
    ncx = gx.max() - gx0 + 1
    ncy = gy.max() - gy0 + 1
    start = np.zeros(ncx * ncy + 1, np.int64)
    for i in range(n):
        gx[i] = (gy[i] - gy0) * ncx + (gx[i] - gx0)  # gx now holds the cell id
        start[gx[i] + 1] += 1
    for c in range(ncx * ncy):
        start[c + 1] += start[c]
    pos = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        c = gx[i]
        order[pos[c]] = i
        pos[c] += 1
    return order, start, ncx, ncy


@numba.njit(cache=True, nogil=True)
def _two_lowest_cells(zs, start, cells, ncells, flagged, m1, m2):
    """Lowest and second-lowest z of the unflagged points of the given cells (+inf where
    absent); points in cell order."""
    for q in range(ncells):
        c = cells[q]
        a1 = np.inf
        a2 = np.inf
        for a in range(start[c], start[c + 1]):
            if flagged[a]:
                continue
            v = zs[a]
            if v < a1:
                a2 = a1
                a1 = v
            elif v < a2:
                a2 = v
        m1[c] = a1
        m2[c] = a2


@numba.njit(cache=True, nogil=True)
def _lowest_other_in_window(m1, ncx, ncy, h, low, nfin):
    """For every cell: the lowest of ``m1`` over the other cells of its (2h+1)² window
    (into ``low``) and how many of them are finite (into ``nfin``). Separable: rows,
    then columns, each a vectorisable pass over the grid."""
    ncell = ncx * ncy
    rmin = np.full(ncell, np.inf)  # row window without the cell itself
    rcnt = np.zeros(ncell, np.int64)
    fin = np.empty(ncell, np.int64)
    for c in range(ncell):
        fin[c] = 1 if m1[c] < np.inf else 0
    for j in range(ncy):
        row = j * ncx
        for di in range(-h, h + 1):
            if di == 0:
                continue
            for i in range(max(0, -di), min(ncx, ncx - di)):
                rmin[row + i] = min(rmin[row + i], m1[row + i + di])
                rcnt[row + i] += fin[row + i + di]
    for c in range(ncell):
        low[c] = rmin[c]
        nfin[c] = rcnt[c]
    for dj in range(-h, h + 1):
        if dj == 0:
            continue
        for j in range(max(0, -dj), min(ncy, ncy - dj)):
            row = j * ncx
            src = (j + dj) * ncx
            for i in range(ncx):
                low[row + i] = min(low[row + i], min(rmin[src + i], m1[src + i]))
                nfin[row + i] += rcnt[src + i] + fin[src + i]


@numba.njit(cache=True, nogil=True)
def _outside_kernel(zs, ncx, ncy, start, h, dz, rank, passes):
    """:func:`_outside` on points in cell order (``zs``, cell c holding start[c]:start[c+1]);
    returns the flags in that order.

    A point is flagged when, among the lowest z of the other cells of its (2h+1)² window
    and the lowest other z of its own cell, at least rank − 1 exist and fewer than
    rank − 1 lie below z + dz. Per cell and pass, the rank − 1 lowest of the other
    cells' values are found once; a point then needs only those and its own cell's value,
    and the verdict is exactly that of counting all (2h+1)² values. After a pass only the
    cells within h of a cell that lost points are tested again: elsewhere nothing a
    verdict depends on has changed (and those points were not flagged)."""
    n = zs.shape[0]
    ncell = ncx * ncy
    rr = rank - 1
    flagged = np.zeros(n, np.bool_)
    m1 = np.empty(ncell)
    m2 = np.empty(ncell)
    todo = np.arange(ncell)
    ntodo = ncell
    _two_lowest_cells(zs, start, todo, ncell, flagged, m1, m2)
    wlow = np.empty((ncell, rr))  # per cell: the rr lowest values of the other cells
    wfin = np.empty(ncell, np.int64)  # …and how many of them are finite
    low1 = np.empty(ncell)
    mark = np.full(ncell, -1, np.int64)
    isdirty = np.zeros(ncell, np.bool_)
    new = np.empty(n, np.int64)
    dirty = np.empty(ncell, np.int64)
    for pss in range(passes):
        if rr == 1:  # the common case: only the lowest counts, for the whole grid at once
            _lowest_other_in_window(m1, ncx, ncy, h, low1, wfin)
            for c in range(ncell):
                wlow[c, 0] = low1[c]
        else:
            for q in range(ntodo):
                c = todo[q]
                if start[c] == start[c + 1]:
                    continue
                ci = c % ncx
                cj = c // ncx
                for t in range(rr):
                    wlow[c, t] = np.inf
                nf = 0
                for jj in range(max(cj - h, 0), min(cj + h, ncy - 1) + 1):
                    for ii in range(max(ci - h, 0), min(ci + h, ncx - 1) + 1):
                        v = m1[jj * ncx + ii]
                        if v < np.inf and not (ii == ci and jj == cj):
                            nf += 1
                            if v < wlow[c, rr - 1]:
                                t = rr - 1
                                while t > 0 and wlow[c, t - 1] > v:
                                    wlow[c, t] = wlow[c, t - 1]
                                    t -= 1
                                wlow[c, t] = v
                wfin[c] = nf
        nnew = 0
        ndirty = 0
        for q in range(ntodo):
            c = todo[q]
            m1c = m1[c]
            for a in range(start[c], start[c + 1]):
                if flagged[a]:
                    continue
                zp = zs[a]
                lim = zp + dz
                v = m2[c] if m1c == zp else m1c
                seen = wfin[c]
                below = 0
                if v < np.inf:
                    seen += 1
                    if v < lim:
                        below += 1
                if seen < rr:
                    continue
                for t in range(rr):
                    if wlow[c, t] < lim:
                        below += 1
                if below < rr:
                    new[nnew] = a
                    nnew += 1
                    if not isdirty[c]:
                        isdirty[c] = True
                        dirty[ndirty] = c
                        ndirty += 1
        for q in range(nnew):
            flagged[new[q]] = True
        if nnew == 0 or pss == passes - 1:
            break
        # the cells that lost points get new lowest values; only their windows are retested
        _two_lowest_cells(zs, start, dirty, ndirty, flagged, m1, m2)
        ntodo = 0
        for q in range(ndirty):
            c = dirty[q]
            isdirty[c] = False
            ci = c % ncx
            cj = c // ncx
            for jj in range(max(cj - h, 0), min(cj + h, ncy - 1) + 1):
                for ii in range(max(ci - h, 0), min(ci + h, ncx - 1) + 1):
                    cc = jj * ncx + ii
                    if mark[cc] != pss:
                        mark[cc] = pss
                        todo[ntodo] = cc
                        ntodo += 1
    return flagged


def _outside(x, y, z, cell: float, radius: float, dz: float, rank: int, passes: int, grid=None,
             origin=(0.0, 0.0)) -> np.ndarray:
    """Points more than ``dz`` below the lowest points of (nearly) every cell around them.

    The window is the (2h+1)² cells of ``cell`` m around the point's cell, h =
    ceil(radius / cell); per cell only its lowest point counts (its own cell: the lowest
    other point), so canopy and roof returns above the ground never hide the ground.
    Each further pass repeats the test without the points already flagged, which peels
    clusters of outliers at different depths (the deepest goes first).
    ``grid``: :func:`_cell_grid` of the points for ``cell``, if already known.
    """
    h = max(1, math.ceil(radius / cell - 1e-9))
    order, start, ncx, ncy = grid if grid is not None else _cell_grid(np.asarray(x, np.float64),
                                                                      np.asarray(y, np.float64), float(cell),
                                                                      float(origin[0]), float(origin[1]))
    fs = _outside_kernel(np.asarray(z, np.float64)[order], int(ncx), int(ncy), start, h, float(dz), int(rank),
                         int(passes))
    flagged = np.empty(len(fs), bool)
    flagged[order] = fs
    return flagged


def _low_high(x, y, z, p: NoiseParams, origin=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    n = len(x)
    low = np.zeros(n, bool)
    high = np.zeros(n, bool)
    if n < 2 or not (p.low or p.high):
        return low, high
    grid = _cell_grid(np.asarray(x, np.float64), np.asarray(y, np.float64), float(p.low_cell),
                      float(origin[0]), float(origin[1]))
    z = np.asarray(z, np.float64)
    if p.low:
        low = _outside(x, y, z, p.low_cell, p.low_radius, p.low_threshold, p.low_rank, p.low_passes, grid)
    if p.high:
        high = _outside(x, y, -z, p.low_cell, p.low_radius, p.high_threshold, p.high_rank, p.low_passes, grid)
    return low, high


def classify_noise(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: NoiseParams | None = None, *,
                   origin: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Boolean noise mask (True → class 7) of points in float64 local coordinates
    (``origin``: the absolute position of local (0, 0), which places the windows)."""
    p = params or NoiseParams()
    n = len(x)
    noise = np.zeros(n, bool)
    if not p.enabled or n == 0:
        return noise
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    if p.low or p.high:
        low, high = _low_high(x, y, z, p, origin)
        noise |= low | high
    if p.sor or p.isolated:
        sor, iso = _sor_isolated(x, y, z, p, origin)
        noise |= sor | iso
    return noise


def noise_report(x, y, z, params: NoiseParams | None = None, *, origin=(0.0, 0.0)) -> dict[str, np.ndarray]:
    """Each test's mask separately (for diagnostics and tests)."""
    p = params or NoiseParams()
    low, high = _low_high(x, y, z, p, origin)
    sor, iso = _sor_isolated(x, y, z, p, origin)
    return {"low": low, "high": high, "isolated": iso, "sor": sor}
