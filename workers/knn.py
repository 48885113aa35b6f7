"""Exact k nearest neighbours of airborne point clouds: a numba grid search (the noise tests and the building features).

Points are sorted by cell and by z within a cell; cells are pruned by their points' bounding
boxes and scanned only in the z slab that can still hold a neighbour, ring by ring until the
k-th distance is certain. Several times faster than a k-d tree on airborne clouds; the result
does not depend on the cell size.
"""
from __future__ import annotations

import math
import os

import numba
import numpy as np

__all__ = ["knn", "knn_mean", "knn_within", "Neighbours", "TIE"]


# m²: squared distances this close are a tie (broken by position). Local coordinates differ
# between chunks by their origin, and so do the last bits of a distance: an exact tie on a
# survey's centimetre grid must not be decided by rounding
TIE = 1e-9


@numba.njit(cache=True, nogil=True, inline="always")
def _before(x, y, z, a, b):
    """Point a comes before point b in (x, y, z) order: ties in distance are broken by
    position, not by the order points happen to come in."""
    if x[a] != x[b]:
        return x[a] < x[b]
    if y[a] != y[b]:
        return y[a] < y[b]
    return z[a] < z[b]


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
def _ring_cells(ring, slots, r, ci, cj, ncx, ncy, ex0, ex1, ey0, ey1):
    """The cells of ring ``r`` around cell (ci, cj) into ``ring``; their number. For ring 1,
    ``slots`` gets each cell's place (di + 1)·3 + dj + 1 in the 3×3 block (−1 further out)."""
    nring = 0
    if r == 1:
        sx = 1 if ex0 < ex1 else -1
        sy = 1 if ey0 < ey1 else -1
        for q in range(8):
            di = sx * _RING1[q, 0]
            dj = sy * _RING1[q, 1]
            ii = ci + di
            jj = cj + dj
            if 0 <= ii < ncx and 0 <= jj < ncy:
                ring[nring] = jj * ncx + ii
                slots[nring] = (di + 1) * 3 + dj + 1
                nring += 1
        return nring
    for jj in range(max(cj - r, 0), min(cj + r, ncy - 1) + 1):
        step = 1 if (jj == cj - r or jj == cj + r) else 2 * r
        ii = ci - r
        while ii <= ci + r:
            if 0 <= ii < ncx:
                ring[nring] = jj * ncx + ii
                slots[nring] = -1
                nring += 1
            ii += step
    return nring


@numba.njit(cache=True, nogil=True, inline="always")
def _block_cursors(cur, start, ci, cj, ncx, ncy):
    """Start the 3×3 block's cursors (slot (di + 1)·3 + dj + 1) at their cells' first points. The
    points of a cell are searched in z order, so the first point of a neighbouring cell at or above
    the one searched only ever moves up: a cursor replaces the binary search (the same index)."""
    for dj in range(-1, 2):
        for di in range(-1, 2):
            ii = ci + di
            jj = cj + dj
            if 0 <= ii < ncx and 0 <= jj < ncy:
                cur[(di + 1) * 3 + dj + 1] = start[jj * ncx + ii]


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
def _knn8_kernel(xs, ys, zs, order, start, box, ncx, ncy, cell, k, bound, nmean, cap, jcol, out_mean, out_j,
                 cj0, cj1, query):
    """The SOR's k-NN statistics for k <= 8, the k smallest squared distances held in
    registers (b0 <= … <= b7, branch-free insertion; for k < 8 the first 8 − k slots
    hold −inf). Writes, at row ``order[i]``, ``out_mean`` = mean of min(distance,
    ``cap``) over the ``nmean`` nearest and, when ``jcol`` >= 0, ``out_j`` = distance of
    neighbour ``jcol`` (inf beyond ``bound``), for the points of the cell rows cj0 … cj1 − 1
    (only those where ``query``, in sorted order, is true, when it is not empty)."""
    b2 = bound * bound
    thr0 = np.nextafter(b2, np.inf)  # "none yet": every point within the bound gets in
    maxring = int(math.ceil((bound + _SLACK) / cell)) + 1
    vals = np.empty(8)
    ring = np.empty(8 * maxring + 8, np.int64)
    slots = np.full(8 * maxring + 8, -1, np.int64)
    cur = np.zeros(9, np.int64)
    lo_slot = 8 - k
    ninf = -np.inf
    every = query.shape[0] == 0
    for cj in range(cj0, cj1):
        for ci in range(ncx):
            c0 = cj * ncx + ci
            s0 = start[c0]
            s1 = start[c0 + 1]
            _block_cursors(cur, start, ci, cj, ncx, ncy)
            for i in range(s0, s1):
                if not every and not query[i]:
                    continue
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
                    nring = _ring_cells(ring, slots, r, ci, cj, ncx, ncy, ex0, ex1, ey0, ey1)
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
                        sl = slots[q]
                        if sl >= 0:  # a cell of the 3×3 block: its cursor, moved up (zi never decreases)
                            m = cur[sl]
                            while m < a1 and zs[m] < zi:
                                m += 1
                            cur[sl] = m
                        else:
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
                nmean, cap, jcol, out_mean, out_j, cj0, cj1, query):
    """The same search for any k, with the neighbours' indices. ``full``: write the k
    distances (inf beyond ``bound``) and original indices (−1) to row ``order[i]`` of
    ``out_d`` / ``out_i``; otherwise what :func:`_knn8_kernel` writes (``query``: as there)."""
    b2 = bound * bound
    thr0 = np.nextafter(b2, np.inf)
    maxring = int(math.ceil((bound + _SLACK) / cell)) + 1
    bd = np.empty(k)
    bi = np.empty(k, np.int64)
    vals = np.empty(k)
    ring = np.empty(8 * maxring + 8, np.int64)
    slots = np.full(8 * maxring + 8, -1, np.int64)
    cur = np.zeros(9, np.int64)
    every = query.shape[0] == 0
    for cj in range(cj0, cj1):
        for ci in range(ncx):
            c0 = cj * ncx + ci
            s0 = start[c0]
            s1 = start[c0 + 1]
            _block_cursors(cur, start, ci, cj, ncx, ncy)
            for i in range(s0, s1):
                if not every and not query[i]:
                    continue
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
                slots[0] = 4  # the cell itself: the middle of the 3×3 block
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
                        sl = slots[q]
                        if sl >= 0:  # a cell of the 3×3 block: its cursor, moved up (zi never decreases)
                            m = cur[sl]
                            while m < a1 and zs[m] < zi:
                                m += 1
                            cur[sl] = m
                        else:
                            m = _lower_bound(zs, a0, a1, zi)
                        _scan_slab(xs, ys, zs, i, xi, yi, zi, g2, m, a1, 1, k, bd, bi)  # upwards from zi
                        _scan_slab(xs, ys, zs, i, xi, yi, zi, g2, m - 1, a0 - 1, -1, k, bd, bi)  # downwards
                    reach = _unvisited_reach(r, ci, cj, ncx, ncy, cell, ex0, ex1, ey0, ey1) - _SLACK
                    if reach == np.inf or r >= maxring or (reach > 0.0 and reach * reach >= bd[k - 1]):
                        break
                    r += 1
                    nring = _ring_cells(ring, slots, r, ci, cj, ncx, ncy, ex0, ex1, ey0, ey1)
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
             jcol: int = -1, query=None, corner=None):
    """Grid, sort and search for :func:`knn` and the SOR (1 <= ``k``; fewer points: inf beyond them).

    ``query`` (a mask): search for those points only (the others' rows are left unset).
    ``corner`` (x0, y0): the local origin the distances are computed in (default: the points'
    minimum; a caller searching a subset passes the whole set's, so that the distances keep
    their bits)."""
    n = len(x)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    x0, y0 = (float(x.min()), float(y.min())) if corner is None else (float(corner[0]), float(corner[1]))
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
    q = np.zeros(0, np.bool_) if query is None else np.asarray(query, np.bool_)[order]
    out_mean = np.empty(0 if full else n)
    out_j = np.empty(n if (jcol >= 0 and not full) else 0)
    rows = _row_bands(start, ncx, ncy, n)
    if not full and k <= 8:
        _in_threads(lambda a, b: _knn8_kernel(xs, ys, zs, order, start, box, ncx, ncy, cell, int(k), float(bound),
                                              int(nmean), float(cap), int(jcol), out_mean, out_j, a, b, q), rows)
        return None, None, out_mean, out_j
    out_d = np.empty((n if full else 0, k))
    out_i = np.empty((n if full else 0, k), np.int64)
    _in_threads(lambda a, b: _knn_kernel(xs, ys, zs, order, start, box, ncx, ncy, cell, int(k), float(bound),
                                         bool(full), out_d, out_i, int(nmean), float(cap), int(jcol), out_mean, out_j,
                                         a, b, q), rows)
    return out_d, out_i, out_mean, out_j


#: below this many points a search runs on one thread (threads cost more than they give)
THREAD_POINTS = 200_000
_POOL = None


def _row_bands(start, ncx: int, ncy: int, n: int) -> list[tuple[int, int]]:
    """The grid's cell rows cut into one band per core, of about equal numbers of points (the
    search of each point is independent of the others: any cut gives the same result)."""
    parts = min(os.cpu_count() or 1, 8) if n >= THREAD_POINTS else 1
    if parts <= 1 or ncy < 2 * parts:
        return [(0, ncy)]
    row_first = start[np.arange(ncy + 1) * ncx]  # points before each row
    cuts = np.searchsorted(row_first, np.arange(1, parts) * (n / parts))
    edges = np.unique(np.r_[0, np.clip(cuts, 1, ncy - 1), ncy])
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def _in_threads(fn, bands) -> None:
    """``fn(a, b)`` for every band, on a process-wide pool of threads (the kernels release the GIL)."""
    global _POOL
    if len(bands) == 1:
        fn(*bands[0])
        return
    if _POOL is None or _POOL[0] != os.getpid():  # a forked child makes its own
        from concurrent.futures import ThreadPoolExecutor

        _POOL = os.getpid(), ThreadPoolExecutor(max_workers=min(os.cpu_count() or 1, 8), thread_name_prefix="pointmill-knn")
    for f in [_POOL[1].submit(fn, a, b) for a, b in bands]:
        f.result()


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


def _knn_mean(x, y, z, k: int, bound: float, nmean: int, cap: float, jcol: int = -1, query=None, corner=None):
    """What the SOR needs of the ``k`` nearest neighbours (3-D, within ``bound``; 1 <= k <=
    n − 1), without (n, k) arrays: per point, bit-for-bit
    ``np.minimum(d[:, :nmean], cap).mean(axis=1)`` and, when ``jcol`` >= 0, ``d[:, jcol]``,
    where ``d`` is :func:`knn`'s distances (``cap`` <= ``bound``, ``nmean`` <= ``k``). With
    ``query`` (a mask) only those points' values are computed (the others are unset);
    ``corner``: see :func:`_knn_run`."""
    _, _, mean, dj = _knn_run(x, y, z, k, bound, True, False, nmean, cap, jcol, query, corner)
    return mean, dj


knn_mean = _knn_mean


# ----------------------------------------------------------------------------- ranked, for subsets
# m²: slack of the ranked search's pruning, whose bounds come from the shifted grid coordinates
# (a few 1e-13 m off the coordinates the distances are computed from)
_PRUNE = 1e-7


@numba.njit(cache=True, nogil=True, inline="always")
def _rank_insert(ox, oy, oz, i, j, r2, tie, k, m, bd, bj):
    """Insert point j into i's sorted (bd, bj) (m of k held) if within r2 and before the
    k-th in (squared distance, position) order, distances within ``tie`` being equal; the new m."""
    dx = ox[j] - ox[i]
    dy = oy[j] - oy[i]
    dz = oz[j] - oz[i]
    d2 = dx * dx + dy * dy + dz * dz
    if d2 > r2:
        return m
    if m == k and (d2 > bd[k - 1] + tie or (abs(d2 - bd[k - 1]) <= tie and not _before(ox, oy, oz, j, bj[k - 1]))):
        return m
    p = m if m < k else k - 1
    while p > 0 and (bd[p - 1] > d2 + tie or (abs(bd[p - 1] - d2) <= tie and _before(ox, oy, oz, j, bj[p - 1]))):
        bd[p] = bd[p - 1]
        bj[p] = bj[p - 1]
        p -= 1
    bd[p] = d2
    bj[p] = j
    return m + 1 if m < k else m


@numba.njit(cache=True, nogil=True)
def _ranked_kernel(xs, ys, zs, ox, oy, order, start, box, ncx, ncy, cell, k, qpos, qrow, radii, tie, out_i, out_n):
    """For each query point (sorted position ``qpos[q]``, radius ``radii[q]``): its k nearest
    points, itself included, within the radius, in (squared distance, position) order, into row
    ``qrow[q]`` of ``out_i`` (original indices, −1 beyond ``out_n``). Pruned and scanned like
    :func:`_knn_kernel` (a cell is scanned once, in the z slab its distance leaves), with
    bounds loosened by ``tie`` (a point that far beyond the k-th may still come first by
    position) and :data:`_PRUNE`."""
    bd = np.empty(k)
    bj = np.empty(k, np.int64)
    rmax = 0.0
    for q in range(qpos.shape[0]):
        rmax = max(rmax, radii[q])
    ring = np.empty(8 * (int(math.ceil((rmax + _SLACK) / cell)) + 1) + 8, np.int64)
    slots = np.empty(ring.shape[0], np.int64)  # unused: queries come in no z order
    for q in range(qpos.shape[0]):
        i = qpos[q]
        radius = radii[q]
        r2 = radius * radius
        maxring = int(math.ceil((radius + _SLACK) / cell)) + 1
        xi, yi, zi = xs[i], ys[i], zs[i]
        ci = min(int(xi / cell), ncx - 1)
        cj = min(int(yi / cell), ncy - 1)
        ex0 = xi - ci * cell
        ex1 = (ci + 1) * cell - xi
        ey0 = yi - cj * cell
        ey1 = (cj + 1) * cell - yi
        m = 0
        r = 0
        nring = 1
        ring[0] = cj * ncx + ci
        while True:
            for t in range(nring):
                c = ring[t]
                gx = max(max(box[c, 0] - xi, xi - box[c, 1]), 0.0)
                gy = max(max(box[c, 2] - yi, yi - box[c, 3]), 0.0)
                g2 = gx * gx + gy * gy
                gz = max(max(box[c, 4] - zi, zi - box[c, 5]), 0.0)
                if g2 + gz * gz > (r2 if m < k else bd[k - 1] + tie) + _PRUNE:
                    continue
                a0 = start[c]
                a1 = start[c + 1]
                rb = math.sqrt(max((r2 if m < k else bd[k - 1] + tie) + _PRUNE - g2, 0.0))
                j = _lower_bound(zs, a0, a1, zi - rb)
                zhi = zi + rb
                while j < a1 and zs[j] <= zhi:
                    m = _rank_insert(ox, oy, zs, i, j, r2, tie, k, m, bd, bj)
                    j += 1
            reach = _unvisited_reach(r, ci, cj, ncx, ncy, cell, ex0, ex1, ey0, ey1) - _SLACK
            lim = (r2 if m < k else bd[k - 1] + tie) + _PRUNE
            if reach == np.inf or r >= maxring or (reach > 0.0 and reach * reach > lim):
                break
            r += 1
            nring = _ring_cells(ring, slots, r, ci, cj, ncx, ncy, ex0, ex1, ey0, ey1)
        o = qrow[q]
        out_n[o] = m
        for t in range(k):
            out_i[o, t] = order[bj[t]] if t < m else -1


class Neighbours:
    """The search grid of one point set, for the k nearest neighbours of subsets of its points.

    Unlike :func:`knn`, a point is its own nearest neighbour, the radius may differ per
    query, and neighbours are ranked by (squared distance, position): distances within
    ``tie`` m² are equal and the point first in (x, y, z) order comes first, so that the
    neighbours do not depend on the order of the points nor on the last bits of their
    local coordinates. Distances are computed from the coordinates as given.
    """

    def __init__(self, x, y, z, k: int, tie: float = TIE, cell: float | None = None):
        self.x = np.ascontiguousarray(x, np.float64)
        self.y = np.ascontiguousarray(y, np.float64)
        self.z = np.ascontiguousarray(z, np.float64)
        self.k, self.tie = int(k), float(tie)
        n = len(self.x)
        if n == 0:
            return
        x0, y0 = float(self.x.min()), float(self.y.min())
        w = max(float(self.x.max()) - x0, 1e-6)
        h = max(float(self.y.max()) - y0, 1e-6)
        # as knn's by default; the result does not depend on it
        self.cell = float(cell) if cell else max(math.sqrt(w * h * 2.5 * self.k / n), 1e-3)
        self.ncx, self.ncy = int(w / self.cell) + 1, int(h / self.cell) + 1
        self.order, self.start, self.xs, self.ys, self.zs, self.box = _grid_sort(
            self.x - x0, self.y - y0, self.z, self.cell, self.ncx, self.ncy)
        self.pos = np.empty(n, np.int64)
        self.pos[self.order] = np.arange(n)
        self.ox, self.oy = self.x[self.order], self.y[self.order]

    def within(self, query, radius) -> tuple[np.ndarray, np.ndarray]:
        """(indices (nq, k), −1 beyond the count; count (nq,)) of the points ``query``
        (indices), within ``radius`` m (one value, or one per query), 3-D."""
        query = np.asarray(query, np.int64)
        nq, k = len(query), self.k
        out_i = np.full((nq, k), -1, np.int64)
        out_n = np.zeros(nq, np.int64)
        if nq == 0 or len(self.x) == 0:
            return out_i, out_n
        radii = np.broadcast_to(np.asarray(radius, np.float64), (nq,))
        qpos = self.pos[query]
        qrow = np.argsort(qpos, kind="stable")  # queries in grid order: neighbouring queries share cells in cache
        _ranked_kernel(self.xs, self.ys, self.zs, self.ox, self.oy, self.order, self.start, self.box, self.ncx,
                       self.ncy, self.cell, k, qpos[qrow], qrow, np.ascontiguousarray(radii[qrow]), self.tie, out_i,
                       out_n)
        return out_i, out_n


def knn_within(x, y, z, query, k: int, radius, tie: float = TIE) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Neighbours.within` of a point set, built once."""
    return Neighbours(x, y, z, k, tie).within(query, radius)
