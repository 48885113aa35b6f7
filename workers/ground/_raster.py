"""Raster helpers shared by the grid-based ground filters (SMRF, PMF).

Everything here is *local*: the value of an output cell depends only on input cells
within a stated number of cells, and grids are binned as ``floor(X / cell)`` of the
absolute coordinates (chunk-local + origin), so a chunk whose buffer covers that reach
computes exactly what a single large run computes, whatever its tile size. Empty cells are NaN and are ignored by
the morphology (they neither erode nor dilate anything) instead of being inpainted first,
which keeps the morphology exact and local.

Morphology on a disk is approximated by an octagon: the Minkowski sum of a square of
half-width ``a`` and a diamond of radius ``b`` with ``a ≈ (√2 − 1) r`` and ``a + b = r``.
Its extent along the axes is ``r`` and along the diagonals ``(a + r)/√2 ≈ r``, so it is
within one cell of the Euclidean disk of radius ``r`` (scipy's ``grey_opening`` with that
footprint gives bit-identical results, at O(r²) per cell). It is computed as ``a``
passes of the 3×3 square (itself two separable 1×3 passes) and ``b`` passes of the 3×3
cross, in numba on buffers padded with one neutral cell (branch-free loops), so a
radius-r dilation costs r passes over the grid. Successive radii reuse the previous
erosion (erosion by a sum of sets is the composition of erosions), so a progressive
opening to radius R costs R unit erosions plus the dilations, all in one fused kernel.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ..grids import CellGrid  # noqa: F401 - the filters' grids

SQRT2M1 = math.sqrt(2.0) - 1.0


# -- morphology with NaN = "no data" -----------------------------------------------------

def octagon_parts(r: int) -> tuple[int, int]:
    """(square half-width, diamond radius) of the octagon approximating a disk of radius r."""
    a = int(round(r * SQRT2M1))
    return a, r - a


@numba.njit(cache=True, nogil=True)
def _cross_max_padded(p, q):
    nr, nc = p.shape
    for i in range(1, nr - 1):
        for j in range(1, nc - 1):
            q[i, j] = max(max(max(p[i, j], p[i - 1, j]), max(p[i + 1, j], p[i, j - 1])), p[i, j + 1])


@numba.njit(cache=True, nogil=True)
def _square3_max_padded(p, q, t):
    nr, nc = p.shape
    for i in range(nr):
        for j in range(1, nc - 1):
            t[i, j] = max(max(p[i, j - 1], p[i, j]), p[i, j + 1])
    for i in range(1, nr - 1):
        for j in range(1, nc - 1):
            q[i, j] = max(max(t[i - 1, j], t[i, j]), t[i + 1, j])


@numba.njit(cache=True, nogil=True)
def _dilate_octagon(a, n_square, n_cross):
    """Dilation by (3×3 square)^n_square ⊕ (cross)^n_cross; outside the array is neutral.

    Works on copies padded by one neutral (−inf) cell so that the loops are branch-free.
    """
    nr, nc = a.shape
    p = np.full((nr + 2, nc + 2), -np.inf)
    p[1:-1, 1:-1] = a
    q = p.copy()
    t = p.copy()
    for _ in range(n_square):
        _square3_max_padded(p, q, t)
        p, q = q, p
    for _ in range(n_cross):
        _cross_max_padded(p, q)
        p, q = q, p
    return p[1:-1, 1:-1].copy()


def _cross(a: np.ndarray, op) -> np.ndarray:
    """One 3×3-cross dilation (op = np.maximum) or erosion (np.minimum)."""
    if op is np.maximum:
        return _dilate_octagon(a, 0, 1)
    return -_dilate_octagon(-a, 0, 1)


def erode(e: np.ndarray, r: int) -> np.ndarray:
    """Erosion by octagon(r) (+inf = no data)."""
    a, b = octagon_parts(r)
    return -_dilate_octagon(-e, a, b)


def dilate(e: np.ndarray, r: int) -> np.ndarray:
    """Dilation by octagon(r) (−inf = no data)."""
    a, b = octagon_parts(r)
    return _dilate_octagon(e, a, b)


@numba.njit(cache=True, nogil=True)
def _cross_min_padded(p, q):
    nr, nc = p.shape
    for i in range(1, nr - 1):
        for j in range(1, nc - 1):
            q[i, j] = min(min(min(p[i, j], p[i - 1, j]), min(p[i + 1, j], p[i, j - 1])), p[i, j + 1])


@numba.njit(cache=True, nogil=True)
def _square3_min_padded(p, q, t):
    nr, nc = p.shape
    for i in range(nr):
        for j in range(1, nc - 1):
            t[i, j] = min(min(p[i, j - 1], p[i, j]), p[i, j + 1])
    for i in range(1, nr - 1):
        for j in range(1, nc - 1):
            q[i, j] = min(min(t[i - 1, j], t[i, j]), t[i + 1, j])


@numba.njit(cache=True, nogil=True)
def _progressive_kernel(surface, radii, thresholds, sq, cr, present):
    """Fused progressive opening (see :func:`progressive_openings`); ``sq[r]``/``cr[r]``
    are the octagon's square and diamond parts for radius r."""
    nr, nc = surface.shape
    e = np.full((nr + 2, nc + 2), np.inf)
    e2 = e.copy()
    t = e.copy()
    d = np.full((nr + 2, nc + 2), -np.inf)
    d2 = d.copy()
    prev = np.empty((nr, nc))
    obj = np.zeros((nr, nc), np.bool_)
    for i in range(nr):
        for j in range(nc):
            v = surface[i, j]
            prev[i, j] = v
            if v == v:
                e[i + 1, j + 1] = v
    r_done = 0
    for k in range(radii.shape[0]):
        r = radii[k]
        while r_done < r:
            r_done += 1
            if sq[r_done] > sq[r_done - 1]:
                _square3_min_padded(e, e2, t)
            else:
                _cross_min_padded(e, e2)
            e, e2 = e2, e
        for i in range(1, nr + 1):
            for j in range(1, nc + 1):
                v = e[i, j]
                # only the erosions of data cells and the empty cells next to them are dilated
                # (near_data): the same whatever the grid's extent
                d[i, j] = -np.inf if (v == np.inf or not present[i - 1, j - 1]) else v
        for _ in range(sq[r]):
            _square3_max_padded(d, d2, t)
            d, d2 = d2, d
        for _ in range(cr[r]):
            _cross_max_padded(d, d2)
            d, d2 = d2, d
        thr = thresholds[k]
        for i in range(nr):
            for j in range(nc):
                o = d[i + 1, j + 1]
                pv = prev[i, j]
                if pv == pv and pv - o > thr:
                    obj[i, j] = True
                prev[i, j] = o if pv == pv else pv
    return obj


def progressive_openings(surface: np.ndarray, radii, thresholds) -> np.ndarray:
    """Cells of ``surface`` (NaN = empty) flagged as objects by a progressive opening.

    For each radius r (increasing, in cells) the surface is opened with octagon(r); a
    data cell whose opening drops by more than the radius' threshold relative to the
    previous opening is an object (Pingel et al. 2013, eq. 1; Zhang et al. 2003). Each
    output cell depends on input cells within 2·max(radii) cells. One fused numba pass
    per unit erosion/dilation step, on padded buffers (no allocation per radius).
    """
    radii = np.asarray(list(radii), np.int64)
    thresholds = np.asarray(list(thresholds), np.float64)
    if len(radii) == 0:
        return np.zeros(surface.shape, bool)
    rmax = int(radii.max())
    sq = np.array([octagon_parts(r)[0] for r in range(rmax + 1)], np.int64)
    cr = np.array([octagon_parts(r)[1] for r in range(rmax + 1)], np.int64)
    return _progressive_kernel(np.ascontiguousarray(surface, np.float64), radii, thresholds, sq, cr,
                               near_data(surface))


NEAR = 1  # cells: an empty cell this close to a data cell counts in the openings


def near_data(surface: np.ndarray) -> np.ndarray:
    """Data cells and the empty cells within :data:`NEAR` cells (3×3 steps) of one: the cells
    whose erosions the openings dilate. A rule on the data alone, so that the grid's extent
    (which follows a chunk's points, with :data:`NEAR` cells of padding) never matters; the
    gaps between sparse returns count, the far side of a data edge does not."""
    valid = np.isfinite(surface)
    return _dilate_octagon(np.where(valid, 1.0, -np.inf), NEAR, 0) > 0


def close_radius1(surface: np.ndarray) -> np.ndarray:
    """Closing with the 3×3 cross (NaN ignored: only the data cells' dilations are eroded, so
    an empty cell is the same inside the grid as outside it): fills pits one cell wide."""
    valid = np.isfinite(surface)
    d = _cross(np.where(valid, surface, -np.inf), np.maximum)
    return _cross(np.where(np.isinf(d) | ~valid, np.inf, d), np.minimum)


# -- local inpainting ------------------------------------------------------------------

Z_QUANTUM = 2.0 ** -16  # m: heights enter the plane fits as integers of this


def fill_planar(surface: np.ndarray, max_half: int, min_cells: int = 4, block: int = 128) -> np.ndarray:
    """Fill NaN cells with a local plane fitted to the valid cells around them.

    The grid is filled in blocks of ``block`` cells (plus a ``max_half`` margin), which
    keeps the integer summed-area tables small. The moments are exact integers (heights
    quantised to :data:`Z_QUANTUM`) taken about the cell being filled, so a cell's value
    is the same bit for bit however the grid is cut: the same in every chunk.
    """
    nr, nc = surface.shape
    if nr <= block and nc <= block:
        return _fill_planar(surface, max_half, min_cells)
    out = surface.copy()
    m = max_half
    for i0 in range(0, nr, block):
        for j0 in range(0, nc, block):
            i1, j1 = min(i0 + block, nr), min(j0 + block, nc)
            if not np.isnan(surface[i0:i1, j0:j1]).any():
                continue
            a0, b0 = max(i0 - m, 0), max(j0 - m, 0)
            a1, b1 = min(i1 + m, nr), min(j1 + m, nc)
            f = _fill_planar(surface[a0:a1, b0:b1], max_half, min_cells)
            out[i0:i1, j0:j1] = f[i0 - a0:i1 - a0, j0 - b0:j1 - b0]
    return out


def _fill_planar(surface: np.ndarray, max_half: int, min_cells: int = 4) -> np.ndarray:
    """Fill NaN cells with a local plane fitted to the valid cells around them.

    Multi-scale normalised convolution: for half-widths h = 1, 2, 4, … up to
    ``max_half``, every still-empty cell gets the value at its centre of the
    least-squares plane through the valid cells in its (2h+1)² box, once that box holds
    at least ``min_cells`` valid cells spread in both directions (else the next scale is
    tried; at the last scale, their mean). Planes are reproduced (to the height quantum)
    and the fill never reaches further than ``max_half`` cells, so it is seam-free for a
    buffer of that width; cells with no data within ``max_half`` stay NaN. Box sums come
    from int64 summed-area tables of the nine moments, moved to the target cell in
    integers, evaluated only at the cells still empty.
    """
    valid = np.isfinite(surface)
    out = surface.copy()
    if valid.all() or not valid.any():
        return out
    nr, nc = surface.shape
    w = valid.astype(np.int64)
    zz = np.where(valid, np.round(np.where(valid, surface, 0.0) / Z_QUANTUM), 0).astype(np.int64)
    yy, xx = np.indices(surface.shape, dtype=np.int64)
    fields = np.stack([w, w * xx, w * yy, w * xx * xx, w * xx * yy, w * yy * yy, zz, zz * xx, zz * yy])
    sat = np.zeros((9, nr + 1, nc + 1), np.int64)
    np.cumsum(np.cumsum(fields, axis=1), axis=2, out=sat[:, 1:, 1:])
    del fields
    ti, tj = np.nonzero(~valid)
    h = 1
    while len(ti):
        h = min(h, max_half)
        i0 = np.clip(ti - h, 0, nr)
        i1 = np.clip(ti + h + 1, 0, nr)
        j0 = np.clip(tj - h, 0, nc)
        j1 = np.clip(tj + h + 1, 0, nc)
        m = sat[:, i1, j1] - sat[:, i0, j1] - sat[:, i1, j0] + sat[:, i0, j0]
        # moments about the target cell (xt, yt), exactly, in integers
        xt, yt = tj.astype(np.int64), ti.astype(np.int64)
        s0 = m[0]
        s1x = m[1] - xt * s0
        s1y = m[2] - yt * s0
        sxx = m[3] - 2 * xt * m[1] + xt * xt * s0
        sxy = m[4] - xt * m[2] - yt * m[1] + xt * yt * s0
        syy = m[5] - 2 * yt * m[2] + yt * yt * s0
        sz = m[6]
        sxz = m[7] - xt * m[6]
        syz = m[8] - yt * m[6]
        last = h >= max_half
        sel = s0 >= min_cells
        with np.errstate(invalid="ignore", divide="ignore"):
            f0 = s0.astype(np.float64)
            mx, my = s1x / f0, s1y / f0
            cxx = sxx / f0 - mx * mx
            cxy = sxy / f0 - mx * my
            cyy = syy / f0 - my * my
            mz = sz / f0
            cxz = sxz / f0 - mx * mz
            cyz = syz / f0 - my * mz
            det = cxx * cyy - cxy * cxy
            # spread in both directions: smaller eigenvalue ≥ 5 % of a full box's variance
            lam_min = 0.5 * (cxx + cyy) - np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
            good = sel & (lam_min >= 0.05 * h * (h + 1) / 3.0)
            bx = np.where(good, (cxz * cyy - cyz * cxy) / det, 0.0)
            by = np.where(good, (cyz * cxx - cxz * cxy) / det, 0.0)
            val = (mz - bx * mx - by * my) * Z_QUANTUM
        take = good | (last & (s0 > 0))
        out[ti[take], tj[take]] = val[take]
        if last:
            break
        ti, tj = ti[~take], tj[~take]
        h *= 2
    return out


def slope_of(surface: np.ndarray, cell: float) -> np.ndarray:
    """Gradient magnitude (rise over run) by central differences; 0 where undefined."""
    gy, gx = np.gradient(surface / cell)
    s = np.hypot(gx, gy)
    s[~np.isfinite(s)] = 0.0
    return s
