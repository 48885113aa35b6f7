"""Rasterisation of a chunk: DSM (highest point), DTM (linear TIN of the ground) and CHM.

All rasters cover the *buffered* chunk on the global cell grid, north-up: with
``n = tile / cell`` and ``b = buffer / cell`` a raster has shape (n + 2b, n + 2b), its
north-west corner sits at local (-buffer, tile + buffer), and the tile proper is
``[b:b+n, b:b+n]`` (see :class:`RasterWindow`). Cell (r, c) covers local
x in [x0 + c·cell, x0 + (c+1)·cell) and y in [y1 − (r+1)·cell, y1 − r·cell), half-open
like the tiles. A point's cell comes from its *absolute* coordinate (local + origin,
which recovers the file's float exactly), ``floor(X / cell)``, an integer no chunk can
see differently.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from .grids import RasterWindow, _extreme_per_cell, _highest_except, sample_bilinear  # noqa: F401 - the chunk's window, and sampling it


def _extremes(win: RasterWindow, x, y, z, sign: float, fill: float) -> np.ndarray:
    h, w = win.shape
    c0, r0 = win.global_corner
    flat = np.full(h * w, fill)
    _extreme_per_cell(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64),
                      float(win.origin[0]), float(win.origin[1]), c0, r0, float(win.cell), h, w, sign, flat)
    flat[flat == fill] = np.nan
    return flat.reshape(h, w)


def highest(win: RasterWindow, x, y, z) -> np.ndarray:
    """Highest z per cell (NaN where a cell holds no point)."""
    return _extremes(win, x, y, z, 1.0, -np.inf)


def highest_except(win: RasterWindow, x, y, z, cls, skip: int) -> np.ndarray:
    """:func:`highest` of the points whose class ``cls`` is not ``skip`` (the same bits, no copies)."""
    h, w = win.shape
    c0, r0 = win.global_corner
    flat = np.full(h * w, -np.inf)
    _highest_except(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64),
                    np.asarray(cls), int(skip), float(win.origin[0]), float(win.origin[1]), c0, r0, float(win.cell),
                    h, w, flat)
    flat[flat == -np.inf] = np.nan
    return flat.reshape(h, w)


def highest_into(win: RasterWindow, x, y, z, flat: np.ndarray) -> None:
    """Raise ``flat`` (the window's cells, row-major; −inf where none yet) to the highest z of the
    points in each cell: over several point sets, :func:`highest` of their union (−inf for NaN)."""
    h, w = win.shape
    c0, r0 = win.global_corner
    _extreme_per_cell(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64),
                      float(win.origin[0]), float(win.origin[1]), c0, r0, float(win.cell), h, w, 1.0, flat)


def lowest(win: RasterWindow, x, y, z) -> np.ndarray:
    """Lowest z per cell (NaN where a cell holds no point)."""
    return _extremes(win, x, y, z, -1.0, np.inf)


def count(win: RasterWindow, x, y) -> np.ndarray:
    row, col, inside = win.cell_index(x, y)
    h, w = win.shape
    return np.bincount(row[inside] * w + col[inside], minlength=h * w).reshape(h, w)


def fill_small_holes(grid: np.ndarray, max_width: int) -> np.ndarray:
    """Fill NaN holes no wider than ``max_width`` cells with the mean of their valid neighbours.

    Runs ceil(max_width / 2) passes of an 8-neighbour mean, each filling only cells that
    touch a valid one, then puts back NaN in the wide parts of holes: every cell covered
    by a square of (max_width + 1)² cells holding no valid cell (a morphological opening
    of the NaN mask). Local: a cell's value depends only on cells within
    :func:`dsm_reach` of it (a hole's connectivity, which can run anywhere, plays no part).
    """
    if max_width <= 0:
        return grid
    out = grid.copy()
    nan = np.isnan(out)
    if not nan.any() or nan.all():
        return out
    k = np.ones((3, 3))
    passes = int(np.ceil(max_width / 2.0))
    for _ in range(passes):
        nan = np.isnan(out)
        if not nan.any():
            break
        v = np.where(nan, 0.0, out)
        s = ndimage.convolve(v, k, mode="constant", cval=0.0)
        c = ndimage.convolve((~nan).astype(np.float64), k, mode="constant", cval=0.0)
        fill = nan & (c > 0)
        out[fill] = s[fill] / c[fill]
    wide = ndimage.binary_opening(np.isnan(grid), structure=np.ones((max_width + 1, max_width + 1), bool))
    out[wide] = np.nan
    return out


def dsm_reach(fill_holes: int, cell: float) -> float:
    """How far (m) a DSM cell depends on points: the opening's two passes and the cell itself."""
    return (2 * fill_holes + 2) * cell if fill_holes > 0 else cell


def dsm(win: RasterWindow, x, y, z, fill_holes: int = 3) -> np.ndarray:
    """Digital surface model: the highest point in each cell, small holes filled."""
    return fill_small_holes(highest(win, x, y, z), fill_holes)


# -- DTM ---------------------------------------------------------------------------
#
# The DTM at a cell must depend only on the ground points near it, whatever the chunk.
# A Delaunay triangle is kept only when its circumscribed circle (which holds no other
# ground point) is at most ``max_gap`` across: such a triangle, and the fact that it
# covers a cell centre, depend only on the ground points within ``max_gap`` of that
# centre (removing points elsewhere never destroys an empty circle, and any point that
# could break it lies inside the circle). Every other cell within ``max_fill`` of a ground
# point takes the nearest one's height and is flagged; beyond, NaN. Keys and ties are
# integers or absolute coordinates, never floats relative to a chunk.

DEDUPE_TOL = 1e-3


def _abs(v, o: float) -> np.ndarray:
    """Absolute coordinates of local ones: exactly the reader's floats (local = absolute − origin
    is exact, since both are close multiples of the absolute value's ulp)."""
    return np.asarray(v, np.float64) + float(o)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    v = v & np.uint64(0xFFFFFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000FFFF0000FFFF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x00FF00FF00FF00FF)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    v = (v | (v << np.uint64(2))) & np.uint64(0x3333333333333333)
    v = (v | (v << np.uint64(1))) & np.uint64(0x5555555555555555)
    return v


def morton_dedupe(x, y, z, tol: float = DEDUPE_TOL, origin=(0.0, 0.0)):
    """Points in Z-order (fast incremental Delaunay insertion), one per ``tol`` xy cell: the lowest.

    Cells and the Z-order key come from absolute coordinates (``origin`` + local), so two
    points are in the same relative order in every chunk that holds both: startinpy then
    resolves co-circular and near-duplicate points the same way everywhere. Among
    coincident points the lowest is kept (then the lowest x, then y): a rule no chunk can
    see differently.
    """
    X, Y = _abs(x, origin[0]), _abs(y, origin[1])
    kx = np.floor(X / tol).astype(np.int64)
    ky = np.floor(Y / tol).astype(np.int64)
    # the low 32 bits of the global keys (a wrap every 4295 km only slows insertion there)
    code = _spread_bits(kx.astype(np.uint64)) | (_spread_bits(ky.astype(np.uint64)) << np.uint64(1))
    order = np.argsort(code, kind="stable")
    sc = code[order]
    dup = sc[1:] == sc[:-1]
    if dup.any():
        # coincident points (rare): keep each group's lowest z (ties: lowest x, then y); groups
        # are contiguous, so a sort by (group, z, x, y) keeps the Z-order between groups
        gid = np.cumsum(np.r_[True, ~dup]) - 1
        o2 = np.lexsort((Y[order], X[order], z[order], gid))
        g2 = gid[o2]
        order = order[o2[np.r_[True, g2[1:] != g2[:-1]]]]
    return x[order], y[order], z[order]


def thin_nearest_centre(x, y, z, size: float, origin=(0.0, 0.0)):
    """At most one point per ``size`` square of the global grid: the one nearest its centre.

    Squares are floor(X / size) of the absolute coordinates and the distance is taken
    from them too, so every chunk picks the same point; exact ties go to the lowest z, then
    the lowest x, then y. The squared distance to the centre is quantised to 2^-30 of the
    square. In numba, one pass over a dense array of the squares (one integer sort when the
    squares far outnumber the points); the points come out by square, x-major.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    if not len(x):
        return x, y, z
    ox, oy = float(origin[0]), float(origin[1])
    kx, ky, q = _thin_keys(x, y, ox, oy, float(size))
    kx -= kx.min()
    ky -= ky.min()
    ny = int(ky.max()) + 1
    nsq = (int(kx.max()) + 1) * ny
    if nsq <= 4 * len(kx) + (1 << 20):
        sel = _thin_dense(kx, ky, ny, q, x, y, z, ox, oy, nsq)
    else:
        sel = _thin_sorted(kx, ky, q, z, _abs(x, ox), _abs(y, oy))
    return x[sel], y[sel], z[sel]


@numba.njit(cache=True, nogil=True)
def _thin_keys(x, y, ox, oy, size):
    """Per point: its square floor(X / size), floor(Y / size) and its quantised squared distance
    to the square's centre (the float operations of numpy's ``floor(X / size)``, ``X / size - kx
    - 0.5`` and ``clip(d² · 2^31, 0, 2^30 − 1)``)."""
    n = x.shape[0]
    kx = np.empty(n, np.int64)
    ky = np.empty(n, np.int64)
    q = np.empty(n, np.int64)
    top = 2.0 ** 30 - 1
    for i in range(n):
        ux = (x[i] + ox) / size
        uy = (y[i] + oy) / size
        a = math.floor(ux)
        b = math.floor(uy)
        fx = ux - a - 0.5
        fy = uy - b - 0.5
        kx[i] = np.int64(a)
        ky[i] = np.int64(b)
        q[i] = np.int64(min(max((fx * fx + fy * fy) * (2.0 ** 30 / 0.5), 0.0), top))
    return kx, ky, q


@numba.njit(cache=True, nogil=True)
def _thin_dense(kx, ky, ny, q, x, y, z, ox, oy, nsq):
    """Per square (kx·ny + ky < nsq) the point first in (q, z, X, Y) order; their indices, by square."""
    best = np.full(nsq, -1, np.int64)
    for i in range(kx.shape[0]):
        s = kx[i] * ny + ky[i]
        b = best[s]
        if b < 0 or q[i] < q[b]:
            best[s] = i
        elif q[i] == q[b]:
            xi, xb = x[i] + ox, x[b] + ox
            if z[i] < z[b] or (z[i] == z[b] and (xi < xb or (xi == xb and y[i] + oy < y[b] + oy))):
                best[s] = i
    m = 0
    for s in range(nsq):
        if best[s] >= 0:
            m += 1
    out = np.empty(m, np.int64)
    m = 0
    for s in range(nsq):
        if best[s] >= 0:
            out[m] = best[s]
            m += 1
    return out


def _thin_sorted(kx, ky, q, z, X, Y):
    """:func:`_thin_dense` by one integer sort: the square in the high bits, ``q`` in the low 30."""
    key = (kx * (int(ky.max()) + 1) + ky) << 30 | q
    order = np.argsort(key)
    k = key[order]
    sq = k >> 30
    first = np.r_[True, sq[1:] != sq[:-1]]
    tie = np.r_[k[1:] == k[:-1], False] & first  # the nearest point shares its distance with another
    if tie.any():
        # resolve exact ties by the lowest z, then x, then y: re-sort just those squares
        tied_sq = np.isin(sq, sq[tie])
        idx = np.nonzero(tied_sq)[0]
        sub = order[idx]
        o2 = np.lexsort((Y[sub], X[sub], z[sub], k[idx]))
        order[idx] = sub[o2]
    return order[first]


# dtm_filled values
INTERPOLATED, FILLED, NO_DATA = 0, 1, 255


@dataclass
class Dtm:
    """A DTM raster, and how each cell got its value (``flag``: 0 interpolated in the TIN,
    1 filled from the nearest ground point, 255 NaN)."""

    z: np.ndarray
    flag: np.ndarray

    @property
    def filled(self) -> np.ndarray:
        """True where the value does not come from the TIN (filled, or NaN)."""
        return self.flag != INTERPOLATED


def dtm_reach(max_gap: float, max_fill: float, cell: float, thin: float) -> float:
    """How far (m, in x and in y) the DTM at a cell depends on ground points."""
    return max(max_gap, max_fill) + thin * cell + DEDUPE_TOL


@numba.njit(cache=True, nogil=True)
def _tin_cells(tri, px, py, pz, x0, y1, cell, r0, r1, c0, c1, gap2, edge2, out):
    """Linear interpolation at the centres of cells [r0, r1) × [c0, c1) inside the kept
    triangles (circumcircle diameter² <= gap2, longest edge² <= edge2) into ``out``
    (NaN elsewhere). Every quantity is a difference of exactly represented coordinates,
    so a centre on an edge is inside at least one of the two triangles."""
    for t in range(tri.shape[0]):
        a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
        ax, ay, bx, by, cx, cy = px[a], py[a], px[b], py[b], px[c], py[c]
        xmin = min(ax, min(bx, cx))
        xmax = max(ax, max(bx, cx))
        ymin = min(ay, min(by, cy))
        ymax = max(ay, max(by, cy))
        cc0 = max(int(math.ceil((xmin - x0) / cell - 0.5)), c0)
        cc1 = min(int(math.floor((xmax - x0) / cell - 0.5)), c1 - 1)
        rr0 = max(int(math.ceil((y1 - ymax) / cell - 0.5)), r0)
        rr1 = min(int(math.floor((y1 - ymin) / cell - 0.5)), r1 - 1)
        if cc0 > cc1 or rr0 > rr1:
            continue
        eab = (bx - ax) * (bx - ax) + (by - ay) * (by - ay)
        ebc = (cx - bx) * (cx - bx) + (cy - by) * (cy - by)
        eca = (ax - cx) * (ax - cx) + (ay - cy) * (ay - cy)
        if max(eab, max(ebc, eca)) > edge2:
            continue
        area2 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)  # twice the signed area
        if area2 == 0.0:
            continue
        # (2R)² = a²b²c² / (2·area)²
        if eab * ebc * eca > gap2 * area2 * area2:
            continue
        sgn = 1.0 if area2 > 0 else -1.0
        for r in range(rr0, rr1 + 1):
            yc = y1 - (r + 0.5) * cell
            for col in range(cc0, cc1 + 1):
                if out[r, col] == out[r, col]:
                    continue
                xc = x0 + (col + 0.5) * cell
                d1 = sgn * ((bx - xc) * (cy - yc) - (by - yc) * (cx - xc))
                d2 = sgn * ((cx - xc) * (ay - yc) - (cy - yc) * (ax - xc))
                d3 = sgn * ((ax - xc) * (by - yc) - (ay - yc) * (bx - xc))
                if d1 < 0.0 or d2 < 0.0 or d3 < 0.0:
                    continue
                s = d1 + d2 + d3
                out[r, col] = (d1 * pz[a] + d2 * pz[b] + d3 * pz[c]) / s


@numba.njit(cache=True, nogil=True)
def _nearest_fill(gx, gy, gz, ox, oy, cell, gc0, gr0, r0, r1, c0, c1, max_fill, max_data, data, z, flag):
    """Cells [r0, r1) × [c0, c1) not yet set: the height of the nearest ground point within
    ``max_fill`` (``max_data`` for cells where ``data`` is true; ties: the lowest, then the
    lowest x, then y), flagged 1; distances from absolute coordinates (global cell index ×
    cell against local + origin). Buckets are searched ring by ring until no unseen point
    can be as near (the result does not depend on the bucket size)."""
    n = gx.shape[0]
    if n == 0:
        return
    g = max(4.0 * cell, 2.0)
    xmin, ymin = gx.min(), gy.min()
    nbx = int((gx.max() - xmin) / g) + 1
    nby = int((gy.max() - ymin) / g) + 1
    start = np.zeros(nbx * nby + 1, np.int64)
    bid = np.empty(n, np.int64)
    for i in range(n):
        bid[i] = int((gx[i] - xmin) / g) + int((gy[i] - ymin) / g) * nbx
        start[bid[i] + 1] += 1
    for k in range(nbx * nby):
        start[k + 1] += start[k]
    pos = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[pos[bid[i]]] = i
        pos[bid[i]] += 1
    for r in range(r0, r1):
        yc = (gr0 - r + 0.5) * cell  # absolute
        for col in range(c0, c1):
            if flag[r, col] != 255:
                continue
            f = max_data if data[r, col] else max_fill
            if f <= 0.0:
                continue
            f2 = f * f
            xc = (gc0 + col + 0.5) * cell
            bi = int(math.floor((xc - ox - xmin) / g))
            bj = int(math.floor((yc - oy - ymin) / g))
            best = -1
            bd = np.inf
            ring = 0
            while True:
                for jj in range(bj - ring, bj + ring + 1):
                    if jj < 0 or jj >= nby:
                        continue
                    edge = jj == bj - ring or jj == bj + ring
                    step = 1 if edge else 2 * ring
                    ii = bi - ring
                    while ii <= bi + ring:
                        if 0 <= ii < nbx:
                            k = jj * nbx + ii
                            for q in range(start[k], start[k + 1]):
                                i = order[q]
                                dx = xc - (gx[i] + ox)
                                dy = yc - (gy[i] + oy)
                                d2 = dx * dx + dy * dy
                                if d2 > f2 or d2 > bd:
                                    continue
                                if d2 == bd:  # exact tie: lowest z, then x, then y
                                    j = best
                                    if gz[i] > gz[j] or (gz[i] == gz[j] and (
                                            gx[i] > gx[j] or (gx[i] == gx[j] and gy[i] >= gy[j]))):
                                        continue
                                bd = d2
                                best = i
                        ii += step if step > 0 else 1
                # every point beyond this ring is at least ring·g away
                lim = ring * g
                if lim * lim > min(bd, f2):
                    break
                if bi - ring < 0 and bj - ring < 0 and bi + ring >= nbx - 1 and bj + ring >= nby - 1:
                    break
                ring += 1
            if best >= 0:
                z[r, col] = gz[best]
                flag[r, col] = 1


def dtm(win: RasterWindow, x, y, z, *, max_gap: float = 50.0, max_edge: float | None = None,
        max_fill: float = 10.0, fill: str = "nearest", margin: float | None = None, thin: float = 0.0,
        data: np.ndarray | None = None) -> Dtm:
    """Digital terrain model from ground points (local coordinates): linear TIN at cell centres.

    A cell is interpolated (flag 0) inside a Delaunay triangle whose circumscribed circle
    is at most ``max_gap`` m across (and, with ``max_edge``, whose edges are at most that
    long). When ``fill == "nearest"``, the other cells take the height of the nearest
    ground point within ``max_fill`` m, or within ``max_gap`` m for the cells where
    ``data`` (a raster of the window) is true: cells that hold returns, such as the roof
    of a hall too wide for the TIN (flag 1). The rest are NaN (flag 255): no terrain is
    invented further than ``max_fill`` from the data. So the value of a cell depends only
    on the ground points within :func:`dtm_reach` of it (and on ``data`` there). With
    ``margin`` (metres) only the cells of the tile plus that margin are computed; with
    ``thin`` > 0 the TIN keeps at most one point per square of ``thin × cell`` (the one
    nearest its centre).
    """
    import startinpy

    h, w = win.shape
    out = np.full((h, w), np.nan)
    flag = np.full((h, w), NO_DATA, np.uint8)
    if margin is None:
        r0, r1, c0, c1 = 0, h, 0, w
    else:
        m = int(np.ceil(margin / win.cell - 1e-9))
        r0, r1 = max(win.b - m, 0), min(win.b + win.n + m, h)
        c0, c1 = r0, min(win.b + win.n + m, w)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    if len(x) == 0:
        return Dtm(out, flag)
    # only the ground points that can matter to the wanted cells (the TIN is the costliest step)
    reach = max(max_gap, max_fill) + win.cell
    lx0, lx1 = win.x0 + c0 * win.cell - reach, win.x0 + c1 * win.cell + reach
    ly1, ly0 = win.y1 - r0 * win.cell + reach, win.y1 - r1 * win.cell - reach
    if thin > 0:
        # thinned after a looser cut: every square that meets the box keeps all its points, so
        # the box then holds the points a thinning of all of them keeps there
        s = 2.0 * thin * win.cell
        pre = (x >= lx0 - s) & (x <= lx1 + s) & (y >= ly0 - s) & (y <= ly1 + s)
        x, y, z = thin_nearest_centre(x[pre], y[pre], z[pre], thin * win.cell, win.origin)
    keep = (x >= lx0) & (x <= lx1) & (y >= ly0) & (y <= ly1)
    x, y, z = x[keep], y[keep], z[keep]
    x, y, z = morton_dedupe(x, y, z, origin=win.origin)
    if len(x) >= 3:
        dt = startinpy.DT()
        dt.insert(np.column_stack([x, y, z]), insertionstrategy="AsIs")
        if dt.number_of_triangles() > 0:
            if dt.number_of_vertices() == len(x):
                # vertex i of the DT is input point i - 1 (0 is the infinite vertex)
                px, py, pz = np.r_[0.0, x], np.r_[0.0, y], np.r_[0.0, z]
            else:  # startinpy snapped some points together: ask it
                pts = np.asarray(dt.points, np.float64)
                px, py, pz = (np.ascontiguousarray(pts[:, k]) for k in range(3))
            tri = np.ascontiguousarray(np.asarray(dt.triangles, dtype=np.int64))
            e2 = np.inf if max_edge is None else float(max_edge) ** 2
            _tin_cells(tri, px, py, pz, float(win.x0), float(win.y1), float(win.cell), r0, r1, c0, c1,
                       float(max_gap) ** 2, e2, out)
        # startinpy's DT must be freed by the thread that made it: drop it now, even if a
        # sampling profiler (Dask's) still holds this frame
        dt = None
    flag[np.isfinite(out)] = INTERPOLATED
    if fill == "nearest" and (max_fill > 0 or data is not None):
        gc0, gr0 = win.global_corner
        has = np.zeros((h, w), bool) if data is None else np.asarray(data, bool)
        _nearest_fill(x, y, z, float(win.origin[0]), float(win.origin[1]), float(win.cell), gc0, gr0,
                      r0, r1, c0, c1, float(max_fill), float(max_gap) if data is not None else 0.0, has, out, flag)
    return Dtm(out, flag)


def chm(dsm_grid: np.ndarray, dtm_grid: np.ndarray) -> np.ndarray:
    """Canopy (and building) height model: DSM − DTM, clamped at 0."""
    with np.errstate(invalid="ignore"):
        return np.maximum(dsm_grid - dtm_grid, 0.0)
