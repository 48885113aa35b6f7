"""Low and high outliers: points far below (above) the lowest (highest) points of nearly every cell around."""
from __future__ import annotations

import math

import numba
import numpy as np

from ..grids import CellGrid, cells_near_box
from ..stages.noise import NoiseStage as NoiseParams


def _cell_grid(x, y, cell: float, origin=(0.0, 0.0)):
    """The points in order of their cell floor(X / cell), floor(Y / cell) (X absolute; the grid of
    their extent, shifted to start at 0; stable): (order, cell starts, ncx, ncy)."""
    g = CellGrid.of(x, y, float(cell), pad=0, origin=origin)
    order, start = g.by_cell()
    return order, start, g.ncols, g.nrows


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
    order, start, ncx, ncy = grid if grid is not None else _cell_grid(x, y, cell, origin)
    fs = _outside_kernel(np.asarray(z, np.float64)[order], int(ncx), int(ncy), start, h, float(dz), int(rank),
                         int(passes))
    flagged = np.empty(len(fs), bool)
    flagged[order] = fs
    return flagged


def _low_high(x, y, z, p: NoiseParams, origin=(0.0, 0.0), need=None) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) outliers. With ``need`` (a local box, closed), only the verdicts of the points in
    it are computed (the others are False), from the whole cells within the tests' reach of it."""
    n = len(x)
    low = np.zeros(n, bool)
    high = np.zeros(n, bool)
    if n < 2 or not (p.low or p.high):
        return low, high
    z = np.asarray(z, np.float64)
    if need is not None:
        c = float(p.low_cell)
        reach = p.low_passes * max(1, math.ceil(p.low_radius / c - 1e-9))  # cells (NoiseStage.neighbourhood)
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        sub = cells_near_box(x, y, origin, c, need, reach)
        if n - int(sub.sum()) > n // 8:  # worth a copy
            lo, hi = _low_high(x[sub], y[sub], z[sub], p, origin)
            inside = (x >= need[0]) & (x <= need[2]) & (y >= need[1]) & (y <= need[3])
            low[sub] = lo
            high[sub] = hi
            return low & inside, high & inside
    grid = _cell_grid(x, y, p.low_cell, origin)
    if p.low:
        low = _outside(x, y, z, p.low_cell, p.low_radius, p.low_threshold, p.low_rank, p.low_passes, grid)
    if p.high:
        high = _outside(x, y, -z, p.low_cell, p.low_radius, p.high_threshold, p.high_rank, p.low_passes, grid)
    return low, high
