"""Buildings and vegetation: per-point classes, then building and vegetation rasters.

:func:`classify_objects` gives every point that stands at least ``height_threshold`` m
above the DTM a class: 6 (building) or 3/4/5 (vegetation, by height). With
``use_classes`` a point that already carries one of these ASPRS classes keeps it; all
others are classified from local geometry:

1. **Covariance features.** On a 1 m grid (on multiples of 1 m in the CRS), the single-return
   elevated point nearest each cell's centre (ties broken by position) stands for the
   cell's single-return points. Its ``knn`` nearest elevated neighbours within
   ``feature_radius`` m (3-D; a grid search in numba, ties broken by position so that the
   neighbours do not depend on point order) give a covariance matrix, its eigenvalues
   λ1 ≥ λ2 ≥ λ3 and normal. The cell's single-return points are *planar* when the change
   of curvature (normal variation) λ3 / (λ1 + λ2 + λ3) is small and at least 90 % of the
   neighbours lie within 0.1 m of the fitted plane (points of multi-return pulses are
   never planar). One query per square metre instead of one per point keeps the
   stage cheap (about a tenth of the queries at 10–20 pts/m²) and gave the same building
   mask on the IGN tiles (IoU 0.939 against 0.938 with every point queried). Cells where
   the vote below cannot pass whatever their planarity (multi-return pulses dominate
   every window they are in) are not queried at all. Planarity (λ2 − λ3)/λ1 and
   scattering λ3/λ1 are available per point too (:func:`point_features`).
2. **Neighbourhood vote.** On a 0.5 m grid (multiples of 0.5 m), a point is a building
   *candidate* when at least 20 % of the elevated points within ``vote_radius`` m
   (horizontally) are planar and less than 70 % of them belong to multi-return pulses
   (vegetation gives multiple returns, roofs one).
3. **Opening.** Candidates survive only within ``opening_radius`` m of a *core* cell,
   where candidates make at least 80 % of all the points (ground included) within
   ``opening_radius``: objects narrower than about twice that (hedges, vehicles, the odd
   flat crown) are not buildings.

Every step is local, so the class of a point depends only on the points within
:meth:`MorphologyParams.classify_radius` of it: chunks agree in their overlaps.

:func:`object_rasters` turns the classes into the building-height and vegetation-height
rasters :func:`workers.morphology.tile_morphology` takes, at the base cell.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .chunk import (
    CLASS_BUILDING,
    CLASS_GROUND,
    CLASS_HIGH_NOISE,
    CLASS_HIGH_VEG,
    CLASS_LOW_VEG,
    CLASS_MED_VEG,
    CLASS_NOISE,
    CLASS_UNCLASSIFIED,
    PointChunk,
)

__all__ = ["classify_objects", "with_object_classes", "point_features", "object_rasters", "veg_class",
           "OBJECT_CLASSES", "VEG_CLASSES"]

VEG_CLASSES = (CLASS_LOW_VEG, CLASS_MED_VEG, CLASS_HIGH_VEG)
OBJECT_CLASSES = VEG_CLASSES + (CLASS_BUILDING,)
# never reclassified: ground, noise, water (9), rail (10), road surface (11), wire (13-16), bridge deck (17)
_KEEP = np.zeros(256, bool)
_KEEP[[CLASS_GROUND, CLASS_NOISE, 9, 10, 11, 13, 14, 15, 16, 17, CLASS_HIGH_NOISE]] = True

_GRID = 0.5  # m, cell of the vote / opening grid, on multiples of it in the CRS (whatever the tile)
_FEATURE_GRID = 1.0  # m, one feature query per cell (likewise)
_PLANE_TOL = 0.1  # m: neighbours this close to the fitted plane are inliers
# m²: squared distances this close are a tie (broken by position). Local coordinates differ
# between chunks by their origin, and so do the last bits of a distance: an exact tie on a
# survey's centimetre grid must not be decided by rounding
_TIE = 1e-9
_MIN_INLIERS = 0.9
_MAX_CURVATURE = 0.02
_REFITS = 2  # refits of a feature plane on its inliers
_DENSITY_WINDOW = 2  # feature cells on each side over which the survey density is counted
# thresholds of the vote and the opening, chosen by leave-one-site-out cross-validation over
# every vendor-classified sample (bench/bench_buildings.py --cv): the candidates and the default
CANDIDATES = tuple({"min_planar_share": a, "max_multi_share": b, "core_share": c}
                   for a in (0.2, 0.25, 0.3) for b in (0.6, 0.7, 0.8) for c in (0.7, 0.8))
THRESHOLDS = {"min_planar_share": 0.2, "max_multi_share": 0.7, "core_share": 0.7}


# ----------------------------------------------------------------------------- features
@numba.njit(cache=True, nogil=True)
def _sym3_eig(a00, a01, a02, a11, a12, a22):
    """Eigenvalues (ascending) of a symmetric 3×3 matrix and the unit eigenvector of the smallest."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    if p2 <= 1e-30:
        return q, q, q, 0.0, 0.0, 1.0
    p = math.sqrt(p2 / 6.0)
    b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    if r <= -1.0:
        phi = math.pi / 3.0
    elif r >= 1.0:
        phi = 0.0
    else:
        phi = math.acos(r) / 3.0
    e1 = q + 2.0 * p * math.cos(phi)  # largest
    e3 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)  # smallest
    e2 = 3.0 * q - e1 - e3
    # eigenvector of e3: the largest cross product of two rows of (A − e3 I)
    r0x, r0y, r0z = a00 - e3, a01, a02
    r1x, r1y, r1z = a01, a11 - e3, a12
    r2x, r2y, r2z = a02, a12, a22 - e3
    c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    if n0 >= n1 and n0 >= n2:
        vx, vy, vz, nn = c0x, c0y, c0z, n0
    elif n1 >= n2:
        vx, vy, vz, nn = c1x, c1y, c1z, n1
    else:
        vx, vy, vz, nn = c2x, c2y, c2z, n2
    if nn <= 1e-30:
        return e3, e2, e1, 0.0, 0.0, 1.0
    s = 1.0 / math.sqrt(nn)
    return e3, e2, e1, vx * s, vy * s, vz * s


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
def _knn_features(x, y, z, multi, dest, cstart, ccount, cx, cy, gx0, gy0, ncx, ncy, cell, k, radii, tol, out):
    """Covariance features of the k nearest neighbours (within ``radius``) of every point.

    Points are sorted by grid cell (``cstart``/``ccount`` per cell, cell of each point in
    ``cx``, ``cy``; cell (cx, cy) spans x in [(gx0 + cx)·cell, (gx0 + cx + 1)·cell)) and
    by z within a cell; rings of cells are searched until the k-th
    distance is certain, each cell only in the z slab that can still hold a neighbour.
    Features are computed for the points whose ``dest`` is not negative, within
    ``radii[dest]``, and written to row ``dest`` of ``out``; its columns: count, λ1, λ2, λ3,
    normal z, inlier share, multi-return share. The plane is refitted twice on the
    neighbours within 2·``tol`` of it, so that a point near a ridge gets its roof face's
    plane rather than the compromise across both faces."""
    n = x.shape[0]
    bd = np.empty(k)
    bj = np.empty(k, np.int64)
    for i in range(n):
        o = dest[i]
        if o < 0:
            continue
        radius = radii[o]
        r2max = radius * radius
        maxring = int(math.ceil(radius / cell))
        m = 0
        ring = 0
        while True:
            for gy in range(cy[i] - ring, cy[i] + ring + 1):
                if gy < 0 or gy >= ncy:
                    continue
                edge_y = gy == cy[i] - ring or gy == cy[i] + ring
                for gx in range(cx[i] - ring, cx[i] + ring + 1):
                    if gx < 0 or gx >= ncx:
                        continue
                    if not edge_y and gx != cx[i] - ring and gx != cx[i] + ring:
                        continue  # inner cells were searched in earlier rings
                    c = gy * ncx + gx
                    # cells are sorted by z: only the slab within the current bound
                    rb = math.sqrt(bd[k - 1]) if m == k else radius
                    lo_ = cstart[c]
                    hi_ = cstart[c] + ccount[c]
                    zlo = z[i] - rb
                    while lo_ < hi_:
                        mid = (lo_ + hi_) // 2
                        if z[mid] < zlo:
                            lo_ = mid + 1
                        else:
                            hi_ = mid
                    zhi = z[i] + rb
                    for j in range(lo_, cstart[c] + ccount[c]):
                        if z[j] > zhi:
                            break
                        dx = x[j] - x[i]
                        dy = y[j] - y[i]
                        dz = z[j] - z[i]
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 > r2max:
                            continue
                        if m == k and (d2 > bd[k - 1] + _TIE or (abs(d2 - bd[k - 1]) <= _TIE
                                                                  and not _before(x, y, z, j, bj[k - 1]))):
                            continue
                        # insert, keeping (d2, position) sorted
                        p = m if m < k else k - 1
                        while p > 0 and (bd[p - 1] > d2 + _TIE or (abs(bd[p - 1] - d2) <= _TIE
                                                                    and _before(x, y, z, j, bj[p - 1]))):
                            if p < k:
                                bd[p] = bd[p - 1]
                                bj[p] = bj[p - 1]
                            p -= 1
                        bd[p] = d2
                        bj[p] = j
                        if m < k:
                            m += 1
            # every point closer than the block's nearest side has been seen
            done_r = min(x[i] - (gx0 + cx[i] - ring) * cell, (gx0 + cx[i] + ring + 1) * cell - x[i],
                         y[i] - (gy0 + cy[i] - ring) * cell, (gy0 + cy[i] + ring + 1) * cell - y[i])
            if ring >= maxring or (m == k and bd[k - 1] <= done_r * done_r):
                break
            ring += 1
        out[o, 0] = m
        if m < 3:
            for t in range(1, 8):
                out[o, t] = np.nan
            continue
        mx = 0.0
        my = 0.0
        mz = 0.0
        for t in range(m):
            j = bj[t]
            mx += x[j]
            my += y[j]
            mz += z[j]
        mx /= m
        my /= m
        mz /= m
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        mu = 0.0
        for t in range(m):
            j = bj[t]
            dx = x[j] - mx
            dy = y[j] - my
            dz = z[j] - mz
            a00 += dx * dx
            a01 += dx * dy
            a02 += dx * dz
            a11 += dy * dy
            a12 += dy * dz
            a22 += dz * dz
            mu += multi[j]
        e3, e2, e1, nx, ny, nz = _sym3_eig(a00 / m, a01 / m, a02 / m, a11 / m, a12 / m, a22 / m)
        out[o, 1] = e1
        out[o, 2] = e2
        out[o, 3] = e3
        out[o, 4] = abs(nz)
        out[o, 6] = mu / m
        s_all = e1 + e2 + e3
        out[o, 7] = e3 / s_all if s_all > 0 else np.nan
        for _ in range(_REFITS):
            c = 0
            px = 0.0
            py = 0.0
            pz = 0.0
            for t in range(m):
                j = bj[t]
                if abs((x[j] - mx) * nx + (y[j] - my) * ny + (z[j] - mz) * nz) < 2.0 * tol:
                    c += 1
                    px += x[j]
                    py += y[j]
                    pz += z[j]
            if c < 5 or c == m:
                break
            px /= c
            py /= c
            pz /= c
            b00 = b01 = b02 = b11 = b12 = b22 = 0.0
            for t in range(m):
                j = bj[t]
                if abs((x[j] - mx) * nx + (y[j] - my) * ny + (z[j] - mz) * nz) < 2.0 * tol:
                    dx = x[j] - px
                    dy = y[j] - py
                    dz = z[j] - pz
                    b00 += dx * dx
                    b01 += dx * dy
                    b02 += dx * dz
                    b11 += dy * dy
                    b12 += dy * dz
                    b22 += dz * dz
            f3, f2, f1, nx, ny, nz = _sym3_eig(b00 / c, b01 / c, b02 / c, b11 / c, b12 / c, b22 / c)
            mx = px
            my = py
            mz = pz
            out[o, 7] = f3 / (f1 + f2 + f3) if f1 + f2 + f3 > 0 else np.nan
        inl = 0
        for t in range(m):
            j = bj[t]
            d = (x[j] - mx) * nx + (y[j] - my) * ny + (z[j] - mz) * nz
            if abs(d) < tol:
                inl += 1
        out[o, 5] = inl / m


@numba.njit(cache=True, nogil=True)
def _order_by_cell_then_z(key, z, ncell):
    """Indices sorting points by ``key`` (counting sort), then by ``z`` within a key."""
    n = key.shape[0]
    count = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        count[key[i] + 1] += 1
    for c in range(ncell):
        count[c + 1] += count[c]
    start = count.copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[start[key[i]]] = i
        start[key[i]] += 1
    for c in range(ncell):  # insertion sort by z: cells hold a few dozen points
        lo, hi = count[c], count[c + 1]
        for a in range(lo + 1, hi):
            v = order[a]
            zv = z[v]
            b = a - 1
            while b >= lo and z[order[b]] > zv:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = v
    return order


def point_features(x, y, z, multi, k: int = 16, radius: float = 1.5, tol: float = _PLANE_TOL,
                   query: np.ndarray | None = None) -> dict:
    """Covariance features of each point's ``k`` nearest neighbours within ``radius`` m (3-D).

    ``multi``: 1 for points of multi-return pulses. Returns arrays: ``count``, ``l1``,
    ``l2``, ``l3`` (eigenvalues, descending), ``planarity`` (λ2 − λ3)/λ1, ``scattering``
    λ3/λ1, ``linearity`` (λ1 − λ2)/λ1, ``curvature`` λ3/(λ1+λ2+λ3) (normal variation),
    ``normal_z`` (|nz|, 1 = horizontal plane), ``inliers`` (share of the neighbours within
    ``tol`` of the fitted plane), ``multi`` (share of them from multi-return pulses). NaN
    where fewer than 3 neighbours, or for points outside ``query`` (a boolean mask: the
    points whose features are wanted; all points serve as neighbours). The neighbours
    are chosen by (distance, position), so
    the result for a point does not depend on the order or on points beyond ``radius``.
    """
    n = len(x)
    out = np.full((n, 8), np.nan)
    q = np.nonzero(np.ones(n, np.bool_) if query is None else np.asarray(query, np.bool_))[0]
    out[q] = _features(x, y, z, multi, q, k, radius, tol)
    return _feature_dict(out)


def _features(x, y, z, multi, query_idx, k: int, radius, tol: float) -> np.ndarray:
    """The raw features (columns of :func:`_knn_features`) of the points ``query_idx``, each
    within ``radius`` (one value, or one per query point)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    n = len(x)
    res = np.full((len(query_idx), 8), np.nan)
    if n == 0 or len(query_idx) == 0:
        return res
    radii = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, np.float64), (len(query_idx),)))
    cell = max(float(radii.min()) / 3.0, 0.25)
    gx = np.floor(x / cell).astype(np.int64)
    gy = np.floor(y / cell).astype(np.int64)
    gx0, gy0 = gx.min(), gy.min()
    gx -= gx0
    gy -= gy0
    ncx, ncy = int(gx.max()) + 1, int(gy.max()) + 1
    # by cell, then by height (the kernel searches z slabs; ties are broken by position)
    key = gy * ncx + gx
    order = _order_by_cell_then_z(key, z, ncx * ncy)
    ccount = np.bincount(key, minlength=ncx * ncy).astype(np.int64)
    cstart = np.concatenate([[0], np.cumsum(ccount)[:-1]]).astype(np.int64)
    dest = np.full(n, -1, np.int64)
    dest[query_idx] = np.arange(len(query_idx))
    _knn_features(x[order], y[order], z[order], np.asarray(multi, np.float64)[order], dest[order], cstart, ccount,
                  gx[order], gy[order], int(gx0), int(gy0), ncx, ncy, cell, int(k), radii, float(tol), res)
    return res


def _feature_dict(out: np.ndarray) -> dict:
    l1, l2, l3 = out[:, 1], out[:, 2], out[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = l1 + l2 + l3
        l1p = np.where(l1 > 0, l1, np.nan)
        return {
            "count": out[:, 0].astype(np.int64),
            "l1": l1, "l2": l2, "l3": l3,
            "planarity": (l2 - l3) / l1p,
            "scattering": l3 / l1p,
            "linearity": (l1 - l2) / l1p,
            "curvature": np.where(s > 0, l3 / np.where(s > 0, s, 1.0), np.nan),
            "normal_z": out[:, 4],
            "inliers": out[:, 5],
            "multi": out[:, 6],
        }


# ----------------------------------------------------------------------------- classification
def _box_sum(a: np.ndarray, r: int) -> np.ndarray:
    """Sum of ``a`` over the (2r+1)² window around each cell (zeros outside); exact for counts."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    if r <= 0:
        return a.copy()
    return _box_sum_nb(a, int(r))


@numba.njit(cache=True, nogil=True)
def _box_sum_nb(a, r):
    h, w = a.shape
    s = np.zeros((h + 2 * r + 1, w + 2 * r + 1))  # summed-area table of a zero-padded by r
    for i in range(h):
        acc = 0.0
        for j in range(w + r):
            if j < w:
                acc += a[i, j]
            s[i + r + 1, j + r + 1] = s[i + r, j + r + 1] + acc
        for j in range(w + r, w + 2 * r):
            s[i + r + 1, j + 1] = s[i + r, j + 1] + acc
    for i in range(h + r, h + 2 * r):
        s[i + 1, :] = s[i, :]
    out = np.empty((h, w))
    d = 2 * r + 1
    for i in range(h):
        for j in range(w):
            out[i, j] = s[i + d, j + d] - s[i, j + d] - s[i + d, j] + s[i, j]
    return out


def _disc_half_widths(r_cells: float) -> np.ndarray:
    """Half-width (cells) of each row dy = −n…n of the disc of radius ``r_cells``."""
    n = int(math.floor(r_cells))
    return np.array([int(math.floor(math.sqrt(max(0.0, r_cells * r_cells - dy * dy + 1e-9))))
                     for dy in range(-n, n + 1)], np.int64)


def _opening_zone(n_cand: np.ndarray, n_all: np.ndarray, r_cells: float, core_share: float) -> np.ndarray:
    """Cells holding candidates within the disc of radius ``r_cells`` of a *core* cell.

    A core cell holds candidates, and candidates make at least ``core_share`` of all
    the points in the disc around it (zeros beyond the grid): a binary dilation of the
    cores by the disc, evaluated only where there are candidates (False elsewhere)."""
    return _opening_zone_nb(np.ascontiguousarray(n_cand, np.float64), np.ascontiguousarray(n_all, np.float64),
                            _disc_half_widths(r_cells) if r_cells >= 1 else np.zeros(1, np.int64), core_share)


@numba.njit(cache=True, nogil=True)
def _opening_zone_nb(n_cand, n_all, half, share):
    h, w = n_cand.shape
    n = (half.shape[0] - 1) // 2
    core = np.zeros((h, w), np.bool_)
    for i in range(h):
        for j in range(w):
            if n_cand[i, j] <= 0:
                continue
            sc = 0.0
            sa = 0.0
            for t in range(2 * n + 1):
                ii = i + t - n
                if ii < 0 or ii >= h:
                    continue
                for jj in range(max(0, j - half[t]), min(w, j + half[t] + 1)):
                    sc += n_cand[ii, jj]
                    sa += n_all[ii, jj]
            core[i, j] = sc >= share * sa
    zone = np.zeros((h, w), np.bool_)
    for i in range(h):
        for j in range(w):
            if n_cand[i, j] <= 0:
                continue
            hit = False
            for t in range(2 * n + 1):
                ii = i + t - n
                if ii < 0 or ii >= h:
                    continue
                for jj in range(max(0, j - half[t]), min(w, j + half[t] + 1)):
                    if core[ii, jj]:
                        hit = True
                        break
                if hit:
                    break
            zone[i, j] = hit
    return zone


@numba.njit(cache=True, nogil=True)
def _grid_flat(x, y, g, c0, r0, W, H):
    """Flat index row·W + col of each point's cell (col = ⌊x/g⌋ − c0, row = ⌊y/g⌋ − r0; 0 outside the grid)
    and whether it is inside."""
    n = x.shape[0]
    flat = np.zeros(n, np.int64)
    inside = np.zeros(n, np.bool_)
    for i in range(n):
        c = math.floor(x[i] / g) - c0
        r = math.floor(y[i] / g) - r0
        if 0 <= c < W and 0 <= r < H:
            flat[i] = r * W + c
            inside[i] = True
    return flat, inside


def _cell_representatives(x, y, z, flat, eligible, g, c0, r0, W) -> np.ndarray:
    """Mask of one ``eligible`` point per grid cell ``flat``: the nearest the cell's centre,
    ties broken by position (so the choice does not depend on the order of the points)."""
    return _representatives(x, y, z, np.asarray(flat, np.int64), np.asarray(eligible, np.bool_), float(g),
                            int(c0), int(r0), int(W), int(flat.max()) + 1 if len(flat) else 0)


@numba.njit(cache=True, nogil=True)
def _representatives(x, y, z, flat, eligible, g, c0, r0, W, ncell):
    best = np.full(ncell, -1, np.int64)
    bd = np.empty(ncell)
    for i in range(x.shape[0]):
        if not eligible[i]:
            continue
        f = flat[i]
        dx = x[i] - (c0 + f % W + 0.5) * g
        dy = y[i] - (r0 + f // W + 0.5) * g
        d2 = dx * dx + dy * dy
        j = best[f]
        if j < 0 or d2 < bd[f] - _TIE or (abs(d2 - bd[f]) <= _TIE and _before(x, y, z, i, j)):
            best[f] = i
            bd[f] = d2
    rep = np.zeros(x.shape[0], np.bool_)
    for f in range(ncell):
        if best[f] >= 0:
            rep[best[f]] = True
    return rep


def veg_class(hag: np.ndarray, params) -> np.ndarray:
    """ASPRS vegetation class (3 low, 4 medium, 5 high) from the height above ground."""
    return np.where(hag < params.low_veg_max, CLASS_LOW_VEG,
                    np.where(hag < params.medium_veg_max, CLASS_MED_VEG, CLASS_HIGH_VEG)).astype(np.uint8)


def classify_objects(chunk: PointChunk, height_above_ground: np.ndarray, params, thresholds=None) -> np.ndarray:
    """New classification of every point of ``chunk``: 6 building, 3/4/5 vegetation, others unchanged.

    ``height_above_ground`` (m, one value per point; NaN where unknown) decides which
    points are objects: those at least ``params.height_threshold`` above the DTM that are
    not ground, noise, water, rail, road, wire or bridge. With ``params.use_classes`` a
    point already in class 3, 4, 5 or 6 keeps it and only the others (0, 1) are
    classified; without it, every such point is classified from geometry (see the module
    docstring), and points below the threshold that the file put in 3–6 become 1
    (unclassified), since their class came from the vendor. ``params`` is a
    :class:`workers.morphology.MorphologyParams`; ``thresholds`` overrides
    :data:`THRESHOLDS` (a dict, or a list of dicts: then one classification per dict,
    from the same features).
    """
    many = isinstance(thresholds, (list, tuple))
    grid = list(thresholds) if many else [thresholds or {}]
    cls = np.asarray(chunk.classification, np.uint8).copy()
    n = len(cls)
    if n == 0:
        return [cls.copy() for _ in grid] if many else cls
    hag = np.asarray(height_above_ground, np.float64)
    if hag.shape != (n,):
        raise ValueError(f"height_above_ground has shape {hag.shape}, the chunk {n} points")
    x, y, z = chunk.x, chunk.y, chunk.z
    keep = _KEEP[cls]
    objectish = ~keep & np.isfinite(hag)
    elev = objectish & (hag >= params.height_threshold)
    is_obj_cls = np.isin(cls, OBJECT_CLASSES)
    if params.use_classes:
        trusted = elev & is_obj_cls
    else:
        trusted = np.zeros(n, bool)
        cls[~elev & is_obj_cls & ~keep] = CLASS_UNCLASSIFIED
    todo = elev & ~trusted
    if not todo.any():
        return [cls.copy() for _ in grid] if many else cls
    th = [{**THRESHOLDS, **t} for t in grid]
    max_multi = max(t["max_multi_share"] for t in th)

    E = np.nonzero(elev)[0]
    multi = (chunk.number_of_returns[E] > 1).astype(np.float64)
    single = multi == 0
    tb = trusted[E]

    # grids on multiples of their cell in the CRS (not on the tile's corner: 37.5 m tiles
    # would move a 1 m grid by half a cell), covering the buffered chunk
    g = _GRID
    xg, yg = _on_global_grid(chunk, x, y, g)
    x0, y0, x1, y1 = _on_global_grid(chunk, *chunk.local_bounds, g)
    c0, r0 = math.floor(x0 / g), math.floor(y0 / g)
    W, H = math.floor(x1 / g) - c0 + 1, math.floor(y1 / g) - r0 + 1
    valid = ~_KEEP[cls] | (cls == CLASS_GROUND)  # every point but noise & co. counts in the densities
    flat, inside = _grid_flat(xg, yg, g, c0, r0, W, H)
    fE = flat[E]

    n_elev = np.bincount(fE, minlength=W * H).reshape(H, W).astype(np.float64)
    n_multi = np.bincount(fE, weights=multi, minlength=W * H).reshape(H, W)
    n_all = np.bincount(flat[valid & inside], minlength=W * H).reshape(H, W).astype(np.float64)
    rv = max(1, int(round(params.vote_radius / g)))
    se = _box_sum(n_elev, rv)
    with np.errstate(divide="ignore", invalid="ignore"):
        share_multi = np.where(se > 0, _box_sum(n_multi, rv) / se, 1.0)
    # the vote can only pass in cells with elevated points where multi-return pulses are few
    # enough: only the planarity of points within rv cells of such a cell can change anything
    open_vote = (share_multi < max_multi) & (n_elev > 0)
    matters = (_box_sum(open_vote, rv) > 0).ravel()[fE]

    # 1. features of one single-return point per feature cell (the nearest the cell's
    # centre), which stands for the cell's single-return points; all elevated points are
    # neighbours. Cells none of whose single-return points matters are skipped. The
    # neighbourhood grows where the survey is sparse: the radius that holds about knn
    # points at the density of the surrounding 5 x 5 cells (all points), between
    # feature_radius and feature_radius_max.
    gf = _FEATURE_GRID
    xf, yf = _on_global_grid(chunk, x, y, gf)
    fx0, fy0, fx1, fy1 = _on_global_grid(chunk, *chunk.local_bounds, gf)
    fc0, fr0 = math.floor(fx0 / gf), math.floor(fy0 / gf)
    FW, FH = math.floor(fx1 / gf) - fc0 + 1, math.floor(fy1 / gf) - fr0 + 1
    ffE = _feature_cell(xf[E], yf[E], gf, fc0, fr0, FW, FH)
    wanted = np.bincount(ffE[single & matters], minlength=FW * FH) > 0
    rep = _cell_representatives(xf[E], yf[E], z[E], ffE, single & ~tb & wanted[ffE], gf, fc0, fr0, FW)
    ri = np.nonzero(rep)[0]
    n_all_f = np.bincount(_feature_cell(xf[valid], yf[valid], gf, fc0, fr0, FW, FH), minlength=FW * FH)
    dens = _box_sum(n_all_f.reshape(FH, FW).astype(np.float64), _DENSITY_WINDOW).ravel() / (
        (2 * _DENSITY_WINDOW + 1) * gf) ** 2
    radii = np.clip(1.6 * np.sqrt(params.knn / (math.pi * np.maximum(dens[ffE[ri]], 1e-3))),
                    params.feature_radius, max(params.feature_radius, params.feature_radius_max))
    # neighbours can only come from the feature cells within the largest radius of a queried one
    reach = int(math.ceil(float(radii.max(initial=params.feature_radius)) / gf)) + 1
    queried = np.zeros(FW * FH, np.float64)
    queried[ffE[ri]] = 1.0
    nb = np.nonzero((_box_sum(queried.reshape(FH, FW), reach) > 0).ravel()[ffE])[0]
    pos = np.full(len(E), -1, np.int64)
    pos[nb] = np.arange(len(nb))
    f = _features(x[E[nb]], y[E[nb]], z[E[nb]], multi[nb], pos[ri], params.knn, radii, _PLANE_TOL)
    rep_planar = (f[:, 5] >= _MIN_INLIERS) & (f[:, 7] < _MAX_CURVATURE)  # NaN (< 3 neighbours): not planar
    cell_planar = np.zeros(FW * FH, bool)
    cell_planar[ffE[ri[rep_planar]]] = True
    planar = single & cell_planar[ffE]
    planar = np.where(tb, cls[E] == CLASS_BUILDING, planar)

    # 2. vote over vote_radius (square window), 3. opening over opening_radius (disc)
    n_planar = np.bincount(fE, weights=planar.astype(np.float64), minlength=W * H).reshape(H, W)
    with np.errstate(divide="ignore", invalid="ignore"):
        share_planar = np.where(se > 0, _box_sum(n_planar, rv) / se, 0.0)
    veg = veg_class(hag[E], params)
    t = todo[E]
    out = []
    for thr in th:
        cand_cell = (share_planar >= thr["min_planar_share"]) & (share_multi < thr["max_multi_share"])
        cand = cand_cell.ravel()[fE] | (tb & (cls[E] == CLASS_BUILDING))
        cand &= ~(tb & (cls[E] != CLASS_BUILDING))
        n_cand = np.bincount(fE, weights=cand.astype(np.float64), minlength=W * H).reshape(H, W)
        if params.opening_radius > 0:
            bld = cand & _opening_zone(n_cand, n_all, params.opening_radius / g, thr["core_share"]).ravel()[fE]
        else:  # no opening
            bld = cand.copy()
        bld |= tb & (cls[E] == CLASS_BUILDING)
        new = np.where(bld, CLASS_BUILDING, veg).astype(np.uint8)
        res = cls.copy()
        res[E[t]] = new[t]
        out.append(res)
    return out if many else out[0]


def _on_global_grid(chunk: PointChunk, x, y, *rest):
    """Local coordinates shifted so that multiples of the grid cell (the last argument) are
    multiples of it in the CRS: (x, y) or (x0, y0, x1, y1) for a bounds tuple."""
    *vals, g = (x, y, *rest)
    sx, sy = math.fmod(chunk.origin[0], g), math.fmod(chunk.origin[1], g)
    return tuple(v + (sx if k % 2 == 0 else sy) for k, v in enumerate(vals))


def _feature_cell(x, y, gf, fc0, fr0, FW, FH):
    """Flat index of each point's feature cell (clipped to the grid)."""
    return np.clip(np.floor(y / gf).astype(np.int64) - fr0, 0, FH - 1) * FW + np.clip(
        np.floor(x / gf).astype(np.int64) - fc0, 0, FW - 1)


def with_object_classes(chunk: PointChunk, height_above_ground: np.ndarray, params) -> PointChunk:
    """A copy of ``chunk`` whose classification is :func:`classify_objects`' (to export them)."""
    from dataclasses import replace

    return replace(chunk, classification=classify_objects(chunk, height_above_ground, params))


# ----------------------------------------------------------------------------- rasters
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
