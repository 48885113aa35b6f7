"""Rasterisation of a chunk: DSM (highest point), DTM (linear TIN of the ground) and CHM.

All rasters cover the *buffered* chunk on the global cell grid, north-up: with
``n = tile / cell`` and ``b = buffer / cell`` a raster has shape (n + 2b, n + 2b), its
north-west corner sits at local (-buffer, tile + buffer), and the tile proper is
``[b:b+n, b:b+n]`` (see :class:`RasterWindow`). Cell (r, c) covers local
x in [x0 + c·cell, x0 + (c+1)·cell) and y in (y1 − (r+1)·cell, y1 − r·cell].
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class RasterWindow:
    """The buffered raster grid of one chunk, in local coordinates."""

    tile: float
    cell: float
    buffer: float

    @property
    def n(self) -> int:
        return int(round(self.tile / self.cell))

    @property
    def b(self) -> int:
        return int(round(self.buffer / self.cell))

    @property
    def shape(self) -> tuple[int, int]:
        m = self.n + 2 * self.b
        return (m, m)

    @property
    def x0(self) -> float:
        return -self.b * self.cell

    @property
    def y1(self) -> float:
        return self.tile + self.b * self.cell

    @property
    def tile_slice(self) -> tuple[slice, slice]:
        return slice(self.b, self.b + self.n), slice(self.b, self.b + self.n)

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, inside) of local points."""
        col = np.floor((x - self.x0) / self.cell).astype(np.int64)
        row = np.floor((self.y1 - y) / self.cell).astype(np.int64)
        h, w = self.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return row, col, inside

    def flat_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat index row·width + col of the cell of each local point (as :meth:`cell_index`), −1 outside."""
        h, w = self.shape
        return _flat_index(np.asarray(x, np.float64), np.asarray(y, np.float64), float(self.x0), float(self.y1),
                           float(self.cell), h, w)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Local x of column centres and y of row centres."""
        h, w = self.shape
        xs = self.x0 + (np.arange(w) + 0.5) * self.cell
        ys = self.y1 - (np.arange(h) + 0.5) * self.cell
        return xs, ys


@numba.njit(cache=True, nogil=True)
def _flat_index(x, y, x0, y1, cell, h, w):
    out = np.empty(x.shape[0], np.int64)
    for i in range(x.shape[0]):
        c = math.floor((x[i] - x0) / cell)
        r = math.floor((y1 - y[i]) / cell)
        out[i] = r * w + c if (0 <= r < h and 0 <= c < w) else -1
    return out


@numba.njit(cache=True, nogil=True)
def _extreme_per_cell(x, y, z, x0, y1, cell, h, w, sign, out):
    """out[cell] = max (sign 1) or min (sign −1) of z over the points in it, binned as
    :meth:`RasterWindow.cell_index` bins (NaN propagates, as with ``np.maximum.at``)."""
    for i in range(x.shape[0]):
        c = np.floor((x[i] - x0) / cell)
        r = np.floor((y1 - y[i]) / cell)
        if not (r >= 0 and r < h and c >= 0 and c < w):
            continue
        k = int(r) * w + int(c)
        o = out[k]
        v = z[i]
        if o != o:
            continue
        if v != v or sign * v > sign * o:
            out[k] = v


def highest(win: RasterWindow, x, y, z) -> np.ndarray:
    """Highest z per cell (NaN where a cell holds no point)."""
    h, w = win.shape
    flat = np.full(h * w, -np.inf)
    _extreme_per_cell(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64),
                      float(win.x0), float(win.y1), float(win.cell), h, w, 1.0, flat)
    flat[np.isneginf(flat)] = np.nan
    return flat.reshape(h, w)


def lowest(win: RasterWindow, x, y, z) -> np.ndarray:
    """Lowest z per cell (NaN where a cell holds no point)."""
    h, w = win.shape
    flat = np.full(h * w, np.inf)
    _extreme_per_cell(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64),
                      float(win.x0), float(win.y1), float(win.cell), h, w, -1.0, flat)
    flat[np.isposinf(flat)] = np.nan
    return flat.reshape(h, w)


def count(win: RasterWindow, x, y) -> np.ndarray:
    row, col, inside = win.cell_index(x, y)
    h, w = win.shape
    return np.bincount(row[inside] * w + col[inside], minlength=h * w).reshape(h, w)


def fill_small_holes(grid: np.ndarray, max_width: int) -> np.ndarray:
    """Fill NaN holes no wider than ``max_width`` cells with the mean of their valid neighbours.

    Runs ceil(max_width / 2) passes of an 8-neighbour mean, each filling only cells that
    touch a valid one, then puts back NaN in any hole wider than ``max_width`` (a hole is
    a connected NaN region; its width is twice its largest distance to a valid cell).
    Local: a cell's value depends only on cells within ``max_width`` of it.
    """
    if max_width <= 0:
        return grid
    out = grid.copy()
    nan = np.isnan(out)
    if not nan.any() or nan.all():
        return out
    # holes wider than max_width: cells farther than max_width/2 from any valid cell, and
    # every NaN cell connected to them
    dist = ndimage.distance_transform_edt(nan)
    wide_core = dist > (max_width / 2.0 + 0.5)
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
    if wide_core.any():
        labels, _ = ndimage.label(np.isnan(grid), structure=np.ones((3, 3)))
        wide_labels = np.unique(labels[wide_core])
        wide_labels = wide_labels[wide_labels > 0]
        out[np.isin(labels, wide_labels)] = np.nan
    return out


def dsm(win: RasterWindow, x, y, z, fill_holes: int = 3) -> np.ndarray:
    """Digital surface model: the highest point in each cell, small holes filled."""
    return fill_small_holes(highest(win, x, y, z), fill_holes)


# -- DTM ---------------------------------------------------------------------------

def _spread_bits(v: np.ndarray) -> np.ndarray:
    v = v & np.uint64(0xFFFFFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000FFFF0000FFFF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x00FF00FF00FF00FF)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    v = (v | (v << np.uint64(2))) & np.uint64(0x3333333333333333)
    v = (v | (v << np.uint64(1))) & np.uint64(0x5555555555555555)
    return v


def morton_dedupe(x, y, z, tol: float = 1e-3):
    """Points in Z-order (fast incremental Delaunay insertion), one per ``tol`` xy cell: the lowest.

    The Z-order key is computed on the global ``tol`` grid (local coordinates are offsets
    from a tile corner, so the key of a point differs between chunks only by a constant
    bit pattern and duplicates are adjacent in any chunk). Keeping the lowest of
    coincident points is order-independent, which keeps chunked runs identical.
    """
    kx = np.floor(x / tol).astype(np.int64)
    ky = np.floor(y / tol).astype(np.int64)
    kx -= kx.min()
    ky -= ky.min()
    code = _spread_bits(kx.astype(np.uint64)) | (_spread_bits(ky.astype(np.uint64)) << np.uint64(1))
    order = np.argsort(code)
    sc = code[order]
    dup = sc[1:] == sc[:-1]
    if dup.any():
        # coincident points (rare): keep each group's lowest z; groups are already contiguous,
        # so a stable sort by (group, z) keeps the Z-order between groups
        gid = np.cumsum(np.r_[True, ~dup]) - 1
        o2 = np.lexsort((z[order], gid))
        g2 = gid[o2]
        order = order[o2[np.r_[True, g2[1:] != g2[:-1]]]]
    return x[order], y[order], z[order]


def thin_nearest_centre(x, y, z, size: float):
    """At most one point per ``size`` square of the global grid: the one nearest its centre.

    Deterministic and local (squares are aligned on multiples of ``size`` in local
    coordinates, which are offsets from a tile corner, and exact ties go to the lowest z),
    so chunked runs stay identical. One integer sort: square index in the high bits,
    the squared distance to the centre (quantised to 2^-30 of the square) in the low bits.
    """
    kx = np.floor(x / size).astype(np.int64)
    ky = np.floor(y / size).astype(np.int64)
    fx = x / size - kx - 0.5
    fy = y / size - ky - 0.5
    q = np.minimum((fx * fx + fy * fy) * (2.0 ** 30 / 0.5), 2.0 ** 30 - 1).astype(np.int64)
    kx -= kx.min()
    ky -= ky.min()
    key = (kx * (int(ky.max()) + 1) + ky) << 30 | q
    order = np.argsort(key)
    k = key[order]
    sq = k >> 30
    first = np.r_[True, sq[1:] != sq[:-1]]
    tie = np.r_[k[1:] == k[:-1], False] & first  # the nearest point shares its distance with another
    if tie.any():
        # resolve exact ties (duplicates in xy) by the lowest z: re-sort just those squares
        tied_sq = np.isin(sq, sq[tie])
        idx = np.nonzero(tied_sq)[0]
        sub = order[idx]
        o2 = np.lexsort((z[sub], k[idx]))
        order[idx] = sub[o2]
    sel = order[first]
    return x[sel], y[sel], z[sel]


def _hull_mask(win: "RasterWindow", hx: np.ndarray, hy: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
    """Cells (within rows × cols) whose centre lies inside the convex polygon (hx, hy)."""
    from matplotlib.path import Path as MplPath

    xs, ys = win.centres()
    gx, gy = np.meshgrid(xs[cols], ys[rows])
    poly = MplPath(np.column_stack([hx, hy]))
    inside = poly.contains_points(np.column_stack([gx.ravel(), gy.ravel()]), radius=1e-9)
    # points exactly on the hull are interpolated too (contains_points is strict)
    return inside.reshape(gx.shape)


@dataclass
class Dtm:
    """A DTM raster, and where its values were filled rather than interpolated."""

    z: np.ndarray
    filled: np.ndarray  # bool: True where the value does not come from the TIN


def tin_surface(win: RasterWindow, x, y, z, max_edge: float | None = None, margin: float | None = None,
                thin: float = 0.0) -> np.ndarray:
    """Linear interpolation at cell centres in the Delaunay TIN of (x, y, z); NaN outside it.

    With ``max_edge``, cells inside triangles having an edge longer than ``max_edge`` are
    NaN too (lidR's ``tin(max_edge)``). With ``margin`` (metres), only the cells of the
    tile plus that margin are interpolated; the others are NaN (the TIN itself is still
    built from every point, so the interpolated cells are exact). With ``thin`` > 0 the TIN
    keeps at most one point per square of ``thin × cell`` (the one nearest its centre).
    """
    import startinpy

    h, w = win.shape
    out = np.full((h, w), np.nan)
    if len(x) < 3:
        return out
    if thin > 0:
        x, y, z = thin_nearest_centre(x, y, z, thin * win.cell)
    x, y, z = morton_dedupe(x, y, z)
    if len(x) < 3:
        return out
    dt = startinpy.DT()
    dt.insert(np.column_stack([x, y, z]), insertionstrategy="AsIs")
    if dt.number_of_triangles() == 0:
        del dt
        return out
    if margin is None:
        rows, cols = slice(0, h), slice(0, w)
    else:
        m = int(np.ceil(margin / win.cell))
        lo, hi = max(win.b - m, 0), min(win.b + win.n + m, h)
        rows, cols = slice(lo, hi), slice(lo, min(win.b + win.n + m, w))
    if dt.number_of_vertices() == len(x):
        # vertex i of the DT is input point i - 1 (0 is the infinite vertex): no copy needed
        px = np.r_[np.inf, x]
        py = np.r_[np.inf, y]
    else:  # startinpy snapped some points together: ask it
        pts = np.asarray(dt.points)
        px, py = pts[:, 0], pts[:, 1]
    hull = np.asarray(dt.convex_hull(), dtype=np.int64)
    inside = _hull_mask(win, px[hull], py[hull], rows, cols)
    xs, ys = win.centres()
    gx, gy = np.meshgrid(xs[cols], ys[rows])
    sub = np.full(gx.shape, np.nan)
    if inside.any():
        loc = np.column_stack([gx[inside], gy[inside]])
        sub[inside] = np.asarray(dt.interpolate({"method": "TIN"}, loc), np.float64)
    out[rows, cols] = sub
    if max_edge is not None:
        tri = np.asarray(dt.triangles, dtype=np.int64)
        pxy = np.column_stack([px, py])
        a, b, c = pxy[tri[:, 0]], pxy[tri[:, 1]], pxy[tri[:, 2]]
        longest = np.maximum.reduce([np.hypot(*(a - b).T), np.hypot(*(b - c).T), np.hypot(*(c - a).T)])
        long_tri = longest > max_edge
        if long_tri.any():
            out[_rasterise_triangles(win, a[long_tri], b[long_tri], c[long_tri])] = np.nan
    # startinpy's DT must be freed by the thread that made it: drop it now, even if a
    # sampling profiler (Dask's) still holds this frame
    del dt
    return out


def _rasterise_triangles(win: RasterWindow, a, b, c) -> np.ndarray:
    """Mask of the cells whose centre lies inside any of the triangles (vectorised)."""
    h, w = win.shape
    mask = np.zeros(h * w, bool)
    cell = win.cell
    xmin = np.minimum.reduce([a[:, 0], b[:, 0], c[:, 0]])
    xmax = np.maximum.reduce([a[:, 0], b[:, 0], c[:, 0]])
    ymin = np.minimum.reduce([a[:, 1], b[:, 1], c[:, 1]])
    ymax = np.maximum.reduce([a[:, 1], b[:, 1], c[:, 1]])
    c0 = np.clip(np.ceil((xmin - win.x0) / cell - 0.5).astype(np.int64), 0, w)
    c1 = np.clip(np.floor((xmax - win.x0) / cell - 0.5).astype(np.int64), -1, w - 1)
    r0 = np.clip(np.ceil((win.y1 - ymax) / cell - 0.5).astype(np.int64), 0, h)
    r1 = np.clip(np.floor((win.y1 - ymin) / cell - 0.5).astype(np.int64), -1, h - 1)
    nc = np.maximum(c1 - c0 + 1, 0)
    nr = np.maximum(r1 - r0 + 1, 0)
    n = nc * nr
    if n.sum() == 0:
        return mask.reshape(h, w)
    t = np.repeat(np.arange(len(a)), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    col = c0[t] + k % nc[t]
    row = r0[t] + k // nc[t]
    px = win.x0 + (col + 0.5) * cell
    py = win.y1 - (row + 0.5) * cell

    def side(p, q):
        return (q[t, 0] - p[t, 0]) * (py - p[t, 1]) - (q[t, 1] - p[t, 1]) * (px - p[t, 0])

    s1, s2, s3 = side(a, b), side(b, c), side(c, a)
    inside = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    mask[row[inside] * w + col[inside]] = True
    return mask.reshape(h, w)


def fill_nearest(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill NaN cells with the value of the nearest valid cell; returns (grid, filled mask)."""
    nan = np.isnan(grid)
    if not nan.any() or nan.all():
        return grid, nan
    idx = ndimage.distance_transform_edt(nan, return_distances=False, return_indices=True)
    return grid[tuple(idx)], nan


def dtm(win: RasterWindow, x, y, z, *, max_edge: float | None = None, fill: str = "nearest",
        margin: float | None = None, thin: float = 0.0) -> Dtm:
    """Digital terrain model from ground points: linear TIN at cell centres.

    Cells outside the triangulation (or in triangles longer than ``max_edge``) are filled
    with the nearest interpolated value when ``fill == "nearest"`` and flagged in
    :attr:`Dtm.filled`; with ``fill == "none"`` they stay NaN.
    """
    surf = tin_surface(win, x, y, z, max_edge=max_edge, margin=margin, thin=thin)
    if fill == "nearest":
        filled_z, filled = fill_nearest(surf)
        return Dtm(filled_z, filled)
    return Dtm(surf, np.isnan(surf))


def chm(dsm_grid: np.ndarray, dtm_grid: np.ndarray) -> np.ndarray:
    """Canopy (and building) height model: DSM − DTM, clamped at 0."""
    with np.errstate(invalid="ignore"):
        return np.maximum(dsm_grid - dtm_grid, 0.0)


def sample_bilinear(win: RasterWindow, grid: np.ndarray, x, y) -> np.ndarray:
    """Bilinear interpolation of a raster (values at cell centres) at local points.

    Beyond the outer cell centres the edge values are held (like
    ``scipy.ndimage.map_coordinates(..., order=1, mode="nearest")``); a NaN among the
    four cells around a point gives NaN."""
    g = np.ascontiguousarray(grid, dtype=np.float64)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if g.ndim != 2 or g.size == 0:
        raise ValueError(f"sample_bilinear needs a non-empty 2-D raster, not shape {g.shape}")
    return _bilinear(g, x, y, float(win.x0), float(win.y1), float(win.cell))


@numba.njit(cache=True, nogil=True)
def _bilinear(g, x, y, x0, y1, cell):
    h, w = g.shape
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        cx = (x[i] - x0) / cell - 0.5
        cy = (y1 - y[i]) / cell - 0.5
        if not (math.isfinite(cx) and math.isfinite(cy)):
            out[i] = np.nan
            continue
        c0 = math.floor(cx)
        r0 = math.floor(cy)
        fx = cx - c0
        fy = cy - r0
        ca = min(max(c0, 0), w - 1)
        cb = min(max(c0 + 1, 0), w - 1)
        ra = min(max(r0, 0), h - 1)
        rb = min(max(r0 + 1, 0), h - 1)
        out[i] = ((1.0 - fy) * ((1.0 - fx) * g[ra, ca] + fx * g[ra, cb])
                  + fy * ((1.0 - fx) * g[rb, ca] + fx * g[rb, cb]))
    return out
