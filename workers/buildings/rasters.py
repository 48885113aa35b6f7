"""Building-height and vegetation-height rasters at the base cell from classified points."""
from __future__ import annotations

import math

import numba
import numpy as np

from ..chunk import (
    CLASS_BUILDING,
    CLASS_HIGH_NOISE,
    CLASS_HIGH_VEG,
    CLASS_LOW_VEG,
    CLASS_MED_VEG,
    CLASS_NOISE,
)
from ..knn import TIE as _TIE
from ..knn import _before

__all__ = ["object_rasters"]


def object_rasters(win, x: np.ndarray, y: np.ndarray, height_above_ground: np.ndarray, classification: np.ndarray,
                   params, return_number: np.ndarray | None = None, fill_passes: int = 2, with_offset: bool = False
                   ) -> tuple[np.ndarray, ...]:
    """Building-height and vegetation-height rasters at the base cell of ``win``.

    ``win`` is the chunk's :class:`workers.raster.RasterWindow` (buffered, north-up).
    Each cell takes the class of the first return nearest its centre among the points
    of its 3 × 3 block of cells (of all points when ``return_number`` is not given; noise
    excluded): a *building* cell when that point is a building point at least
    ``params.height_threshold`` above ground, with that point's height; a *vegetation*
    cell when it is a vegetation point that high, with the highest vegetation point of
    the cell (that point's height when the cell has none of its own); 0 otherwise. This
    samples the Voronoi regions of the points at the cell centres, so that a wall
    between two cell centres is placed without bias whatever the point density (a
    majority vote per cell, with its ties, makes buildings about a third of a cell too
    wide on each side, and its empty cells too narrow). Cells without any point in
    their block are NaN (no data), except that holes up to ``fill_passes`` cells across
    take the majority of their 8 neighbours (a building neighbour majority gives the
    mean of those buildings' heights). Local: a cell depends only on the points within
    ``fill_passes + 1`` cells of it.

    ``with_offset`` adds a third raster: the signed distance (m) from each cell centre to
    the boundary between the building points and the others, to the bisector of the
    nearest of each among the block's first returns (positive on the building side; NaN
    where the block holds only one kind). It places a wall between two cell centres to a
    fraction of a cell (:func:`workers.walls.edge_offsets`).
    """
    h, w = win.shape
    cls = np.asarray(classification, np.uint8)
    hag = np.asarray(height_above_ground, np.float64)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    flat = win.flat_index(x, y)
    rn = np.ones(len(flat), np.uint8) if return_number is None else np.asarray(return_number, np.uint8)
    bh, vh, off = _object_cells(flat, x, y, cls, hag, rn, float(params.height_threshold), h, w, float(win.x0),
                                float(win.y1), float(win.cell))
    bh = _fill_majority(bh.reshape(h, w), fill_passes)
    vh = _fill_majority(vh.reshape(h, w), fill_passes)
    return (bh, vh, off.reshape(h, w)) if with_offset else (bh, vh)


@numba.njit(cache=True, nogil=True, inline="always")
def _nearer(x, y, z, j, d2, best, bd):
    """Point j at squared distance d2 beats the current best (ties broken by position)."""
    return best < 0 or d2 < bd - _TIE or (abs(d2 - bd) <= _TIE and _before(x, y, z, j, best))


@numba.njit(cache=True, nogil=True)
def _object_cells(flat, x, y, cls, hag, rn, threshold, h, w, x0, y1, cell):
    """Building and vegetation heights per cell, and the offset raster (see :func:`object_rasters`;
    flat < 0: outside). Two passes over the points: each finds its own cell's nearest first
    return; then only the cells where a neighbour's point may be nearer, or whose block
    holds both building and other first returns, look at their neighbours' points."""
    ncell = h * w
    n = flat.shape[0]
    count = np.zeros(ncell, np.int64)
    nfirst = np.zeros(ncell, np.int64)
    kind = np.zeros(ncell, np.uint8)  # first returns in the cell: 1 building (elevated), 2 other
    own = np.full(ncell, -1, np.int64)
    own_d = np.full(ncell, np.inf)
    vtop = np.full(ncell, -np.inf)  # highest elevated vegetation point of the cell
    for i in range(n):
        f = flat[i]
        if f < 0 or cls[i] == CLASS_NOISE or cls[i] == CLASS_HIGH_NOISE:
            continue
        count[f] += 1
        c = cls[i]
        if (c == CLASS_LOW_VEG or c == CLASS_MED_VEG or c == CLASS_HIGH_VEG) and hag[i] >= threshold:
            vtop[f] = max(vtop[f], hag[i])
        if rn[i] > 1:
            continue
        nfirst[f] += 1
        kind[f] |= 1 if (c == CLASS_BUILDING and hag[i] >= threshold) else 2
        xc = x0 + (f % w + 0.5) * cell
        yc = y1 - (f // w + 0.5) * cell
        d2 = (x[i] - xc) ** 2 + (y[i] - yc) ** 2
        if _nearer(x, y, hag, i, d2, own[f], own_d[f]):
            own[f] = i
            own_d[f] = d2
    # cells that need their block: a neighbour's point may be nearer than the cell's own (those
    # are at least half a cell away), or the block holds both kinds (for the offset)
    half2 = 0.25 * cell * cell
    need = np.zeros(ncell, np.bool_)
    nf_block = np.zeros(ncell, np.int64)
    n_block = np.zeros(ncell, np.int64)
    for f in range(ncell):
        r = f // w
        c = f % w
        kinds = 0
        for rr in range(max(0, r - 1), min(h, r + 2)):
            for cc in range(max(0, c - 1), min(w, c + 2)):
                g = rr * w + cc
                n_block[f] += count[g]
                nf_block[f] += nfirst[g]
                kinds |= kind[g]
        need[f] = n_block[f] > 0 and (not own_d[f] < half2 or kinds == 3)
    best = own.copy()
    bd = own_d.copy()
    db2 = np.full(ncell, np.inf)
    dn2 = np.full(ncell, np.inf)
    bi = np.full(ncell, -1, np.int64)  # the nearest building and other first returns
    ni = np.full(ncell, -1, np.int64)
    for f in range(ncell):
        if need[f]:
            best[f] = -1
            bd[f] = np.inf
    near = np.zeros(ncell, np.bool_)  # a cell of the block needs its block
    for f in range(ncell):
        if not need[f]:
            continue
        r = f // w
        c = f % w
        for rr in range(max(0, r - 1), min(h, r + 2)):
            for cc in range(max(0, c - 1), min(w, c + 2)):
                near[rr * w + cc] = True
    for i in range(n):
        f = flat[i]
        if f < 0 or not near[f] or cls[i] == CLASS_NOISE or cls[i] == CLASS_HIGH_NOISE:
            continue
        first = rn[i] <= 1
        is_b = cls[i] == CLASS_BUILDING and hag[i] >= threshold
        r = f // w
        c = f % w
        for rr in range(max(0, r - 1), min(h, r + 2)):
            for cc in range(max(0, c - 1), min(w, c + 2)):
                g = rr * w + cc
                if not need[g] or not (first or nf_block[g] == 0):
                    continue  # the block's first returns, or all its points when it has none
                xc = x0 + (cc + 0.5) * cell
                yc = y1 - (rr + 0.5) * cell
                d2 = (x[i] - xc) ** 2 + (y[i] - yc) ** 2
                if _nearer(x, y, hag, i, d2, best[g], bd[g]):
                    best[g] = i
                    bd[g] = d2
                if first:
                    if is_b:
                        if _nearer(x, y, hag, i, d2, bi[g], db2[g]):
                            bi[g] = i
                            db2[g] = d2
                    elif _nearer(x, y, hag, i, d2, ni[g], dn2[g]):
                        ni[g] = i
                        dn2[g] = d2
    bh = np.full(ncell, np.nan)
    vh = np.full(ncell, np.nan)
    sdf = np.full(ncell, np.nan)
    for f in range(ncell):
        j = best[f]
        if j < 0:
            continue  # no point in the block: no data
        if bi[f] >= 0 and ni[f] >= 0:
            # signed distance from the centre to the bisector of the nearest building and other points
            sep = math.sqrt((x[bi[f]] - x[ni[f]]) ** 2 + (y[bi[f]] - y[ni[f]]) ** 2)
            if sep > 0:
                sdf[f] = (dn2[f] - db2[f]) / (2.0 * sep)
        bh[f] = 0.0
        vh[f] = 0.0
        if not hag[j] >= threshold:  # NaN: not elevated
            continue
        if cls[j] == CLASS_BUILDING:
            bh[f] = hag[j]
        elif cls[j] == CLASS_LOW_VEG or cls[j] == CLASS_MED_VEG or cls[j] == CLASS_HIGH_VEG:
            vh[f] = vtop[f] if vtop[f] > -np.inf else hag[j]
    return bh, vh, sdf


def _fill_majority(a: np.ndarray, passes: int) -> np.ndarray:
    """Fill NaN cells that touch valid ones: 0 if most valid neighbours are 0, else the mean
    of the positive ones. ``passes`` rounds, each from the previous one's result."""
    return _fill_majority_nb(np.array(a, dtype=np.float64), int(passes))


@numba.njit(cache=True, nogil=True)
def _fill_majority_nb(out, passes):
    h, w = out.shape
    for _ in range(passes):
        prev = out.copy()
        changed = False
        for i in range(h):
            for j in range(w):
                if not np.isnan(prev[i, j]):
                    continue
                n_pos = 0
                n_zero = 0
                s_pos = 0.0
                for di in range(-1, 2):
                    ii = i + di
                    if ii < 0 or ii >= h:
                        continue
                    for dj in range(-1, 2):
                        jj = j + dj
                        if (di == 0 and dj == 0) or jj < 0 or jj >= w:
                            continue
                        v = prev[ii, jj]
                        if np.isnan(v):
                            continue
                        if v > 0:
                            n_pos += 1
                            s_pos += v
                        else:
                            n_zero += 1
                if n_pos > n_zero:
                    out[i, j] = s_pos / n_pos
                    changed = True
                elif n_zero > 0:
                    out[i, j] = 0.0
                    changed = True
        if not changed:
            break
    return out
