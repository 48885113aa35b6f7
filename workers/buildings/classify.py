"""Per-point classes of elevated points: 6 building, 3/4/5 vegetation (features, vote, opening).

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
   never planar). Where the survey is too sparse for ``knn`` points within
   ``feature_radius`` (the radius grew), a few points per roof face, they are also planar
   when a plane through the point and two neighbours (sloping at most 60°) holds at least
   ``sparse_anchored_share`` of the other neighbours: one neighbour across a ridge spoils
   a least-squares plane, not this. One query per square metre instead of one per point keeps the
   stage cheap (about a tenth of the queries at 10–20 pts/m²) and gave the same building
   mask on the IGN tiles (IoU 0.939 against 0.938 with every point queried). Cells where
   the vote below cannot pass whatever their planarity (multi-return pulses dominate
   every window they are in) are not queried at all. Planarity (λ2 − λ3)/λ1 and
   scattering λ3/λ1 are available per point too (:func:`point_features`).
2. **Neighbourhood vote.** On a 0.5 m grid (multiples of 0.5 m), a point is a building
   *candidate* when at least 25 % of the elevated points within ``vote_radius`` m
   (horizontally) are planar and less than 70 % of them belong to multi-return pulses
   (vegetation gives multiple returns, roofs one).
3. **Opening.** Candidates survive only within ``opening_radius`` m of a *core* cell,
   where candidates make at least 70 % of all the points (ground included) within
   ``opening_radius``: objects narrower than about twice that (hedges, vehicles, the odd
   flat crown) are not buildings.

Every step is local, so the class of a point depends only on the points within
:meth:`MorphologyParams.classify_radius` of it: chunks agree in their overlaps.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ..chunk import (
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
from ..knn import TIE as _TIE
from ..knn import _before
from .features import _MAX_CURVATURE, _MIN_INLIERS, _PLANE_TOL, _features

__all__ = ["classify_objects", "with_object_classes", "veg_class", "OBJECT_CLASSES", "VEG_CLASSES", "THRESHOLDS",
           "CANDIDATES"]

VEG_CLASSES = (CLASS_LOW_VEG, CLASS_MED_VEG, CLASS_HIGH_VEG)
OBJECT_CLASSES = VEG_CLASSES + (CLASS_BUILDING,)
# never reclassified: ground, noise, water (9), rail (10), road surface (11), wire (13-16), bridge deck (17)
_KEEP = np.zeros(256, bool)
_KEEP[[CLASS_GROUND, CLASS_NOISE, 9, 10, 11, 13, 14, 15, 16, 17, CLASS_HIGH_NOISE]] = True

_GRID = 0.5  # m, cell of the vote / opening grid, on multiples of it in the CRS (whatever the tile)
_FEATURE_GRID = 1.0  # m, one feature query per cell (likewise)
_DENSITY_WINDOW = 2  # feature cells on each side over which the survey density is counted
# thresholds of the vote and the opening, chosen by leave-one-site-out cross-validation over
# every vendor-classified sample (bench/bench_buildings.py --cv): the candidates and the default
CANDIDATES = tuple({"min_planar_share": a, "max_multi_share": b, "core_share": c, "sparse_anchored_share": d}
                   for a in (0.2, 0.25, 0.3) for b in (0.6, 0.7, 0.8) for c in (0.7, 0.8)
                   for d in (math.inf, 0.5, 0.25, 0.0))
THRESHOLDS = {"min_planar_share": 0.25, "max_multi_share": 0.7, "core_share": 0.7, "sparse_anchored_share": 0.25}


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
    # where the survey is too sparse for knn points within feature_radius, a few points per
    # roof face: the plane through the point and two neighbours that holds most of the others
    sparse = radii > params.feature_radius + 1e-9
    if not any(math.isfinite(t["sparse_anchored_share"]) for t in th):
        sparse[:] = False
    f = _features(x[E[nb]], y[E[nb]], z[E[nb]], multi[nb], pos[ri], params.knn, radii, _PLANE_TOL, sparse)
    rep_planar = (f[:, 5] >= _MIN_INLIERS) & (f[:, 7] < _MAX_CURVATURE)  # NaN (< 3 neighbours): not planar
    anchored = f[:, 8]  # NaN where not sparse
    share_planar_of = {}

    def planar_share(t_sparse):
        if t_sparse not in share_planar_of:
            with np.errstate(invalid="ignore"):
                rp = rep_planar | (anchored >= t_sparse)  # NaN: no
            cell_planar = np.zeros(FW * FH, bool)
            cell_planar[ffE[ri[rp]]] = True
            planar = np.where(tb, cls[E] == CLASS_BUILDING, single & cell_planar[ffE])
            n_planar = np.bincount(fE, weights=planar.astype(np.float64), minlength=W * H).reshape(H, W)
            with np.errstate(divide="ignore", invalid="ignore"):
                share_planar_of[t_sparse] = np.where(se > 0, _box_sum(n_planar, rv) / se, 0.0)
        return share_planar_of[t_sparse]

    # 2. vote over vote_radius (square window), 3. opening over opening_radius (disc)
    veg = veg_class(hag[E], params)
    t = todo[E]
    out = []
    for thr in th:
        share_planar = planar_share(float(thr["sparse_anchored_share"]))
        multi_ok = (share_multi < thr["max_multi_share"]).ravel()[fE]
        cand = multi_ok & (share_planar >= thr["min_planar_share"]).ravel()[fE]
        cand |= tb & (cls[E] == CLASS_BUILDING)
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
