"""Grids on the global cell grid: the chunk's raster window, a point set's cells, and the bilinear sampler.

Every cell is ``floor(X / cell)`` of an absolute coordinate (local + origin), an integer no
chunk sees differently. :class:`RasterWindow` is the chunk's buffered, north-up raster (the
products); :class:`CellGrid` the cells of a point set's extent, row growing north (the
ground filters' and the noise tests' working grids).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["CellGrid", "RasterWindow", "cells_near_box", "global_cells", "sample_bilinear"]


def global_cells(v, origin: float, cell: float) -> np.ndarray:
    """Global cell indices ``floor((v + origin) / cell)`` (int64) of local coordinates ``v``."""
    return np.floor((np.asarray(v, np.float64) + origin) / cell).astype(np.int64)


def cells_near_box(x, y, origin, cell: float, box, reach: int) -> np.ndarray:
    """Mask of the points whose global cell (:func:`global_cells`) is within ``reach`` cells (in x and
    in y) of a cell that meets the local box (x0, y0, x1, y1), closed: whole cells."""
    x = np.ascontiguousarray(x, np.float64)
    y = np.ascontiguousarray(y, np.float64)
    if not len(x):
        return np.zeros(0, bool)
    ox, oy = float(origin[0]), float(origin[1])
    a = global_cells(np.array([box[0], box[2]]), ox, cell)
    b = global_cells(np.array([box[1], box[3]]), oy, cell)
    col, row, _, c0, r0, _, _ = _bin(x, y, ox, oy, float(cell), 0)  # the cells less (c0, r0)
    return ((col >= a[0] - reach - c0) & (col <= a[1] + reach - c0) & (row >= b[0] - reach - r0)
            & (row <= b[1] + reach - r0))


@dataclass(frozen=True)
class RasterWindow:
    """The buffered raster grid of one chunk, in local coordinates.

    A stage is given the chunk's window with ``final`` (how far, in metres beyond the tile,
    its inputs are final: the buffer less the reach of the stages before it; None: the whole
    buffer) and ``margin`` (how far beyond the tile later stages need its results).
    """

    tile: float
    cell: float
    buffer: float
    origin: tuple[float, float] = (0.0, 0.0)  # absolute south-west corner of the tile
    final: float | None = None
    margin: float = 0.0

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

    @property
    def global_corner(self) -> tuple[int, int]:
        """Global cell indices (floor(X / cell), floor(Y / cell)) of column 0 and of row 0."""
        c0 = int(round(self.origin[0] / self.cell)) - self.b
        r0 = int(round(self.origin[1] / self.cell)) + self.n + self.b - 1
        return c0, r0

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, inside) of local points."""
        c0, r0 = self.global_corner
        col = global_cells(x, self.origin[0], self.cell) - c0
        row = r0 - global_cells(y, self.origin[1], self.cell)
        h, w = self.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return row, col, inside

    def flat_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat index row·width + col of the cell of each local point (as :meth:`cell_index`), −1 outside."""
        h, w = self.shape
        c0, r0 = self.global_corner
        return _flat_index(np.asarray(x, np.float64), np.asarray(y, np.float64), float(self.origin[0]),
                           float(self.origin[1]), c0, r0, float(self.cell), h, w)

    def sample(self, grid: np.ndarray, x, y) -> np.ndarray:
        """Bilinear interpolation of a raster of this window at local points (:func:`sample_bilinear`)."""
        return sample_bilinear(self, grid, x, y)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Local x of column centres and y of row centres."""
        h, w = self.shape
        xs = self.x0 + (np.arange(w) + 0.5) * self.cell
        ys = self.y1 - (np.arange(h) + 0.5) * self.cell
        return xs, ys


@numba.njit(cache=True, nogil=True)
def _flat_index(x, y, ox, oy, c0, r0, cell, h, w):
    out = np.empty(x.shape[0], np.int64)
    for i in range(x.shape[0]):
        c = np.int64(math.floor((x[i] + ox) / cell)) - c0
        r = r0 - np.int64(math.floor((y[i] + oy) / cell))
        out[i] = r * w + c if (0 <= r < h and 0 <= c < w) else -1
    return out


@numba.njit(cache=True, nogil=True)
def _extreme_per_cell(x, y, z, ox, oy, c0, r0, cell, h, w, sign, out):
    """out[cell] = max (sign 1) or min (sign −1) of z over the points in it, binned as
    :meth:`RasterWindow.cell_index` bins (NaN propagates, as with ``np.maximum.at``)."""
    for i in range(x.shape[0]):
        c = np.int64(math.floor((x[i] + ox) / cell)) - c0
        r = r0 - np.int64(math.floor((y[i] + oy) / cell))
        if not (0 <= r < h and 0 <= c < w):
            continue
        k = r * w + c
        o = out[k]
        v = z[i]
        if o != o:
            continue
        if v != v or sign * v > sign * o:
            out[k] = v


@numba.njit(cache=True, nogil=True)
def _highest_except(x, y, z, cls, skip, ox, oy, c0, r0, cell, h, w, out):
    """:func:`_extreme_per_cell` (sign 1) of the points whose class is not ``skip``, without copying them."""
    for i in range(x.shape[0]):
        if cls[i] == skip:
            continue
        c = np.int64(math.floor((x[i] + ox) / cell)) - c0
        r = r0 - np.int64(math.floor((y[i] + oy) / cell))
        if not (0 <= r < h and 0 <= c < w):
            continue
        k = r * w + c
        o = out[k]
        v = z[i]
        if o != o:
            continue
        if v != v or v > o:
            out[k] = v


@dataclass
class CellGrid:
    """Point → cell binning of a point set at ``cell`` metres, globally aligned.

    ``col0``/``row0`` are the global cell indices (floor(X / cell), X = x + origin x) of
    column/row 0; row index grows northwards (internal rasters, not the north-up output
    rasters).
    """

    cell: float
    col0: int
    row0: int
    nrows: int
    ncols: int
    col: np.ndarray  # per point, int64
    row: np.ndarray
    flat: np.ndarray  # per point, row * ncols + col
    origin: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def of(cls, x: np.ndarray, y: np.ndarray, cell: float, pad: int = 1, origin=(0.0, 0.0)) -> "CellGrid":
        """The points' bounding box of cells plus ``pad`` cells on every side. Operations on
        the grid treat an empty cell as no data, the same as a cell outside the grid, so the
        result does not depend on the extent (which follows the chunk's points)."""
        ox, oy = float(origin[0]), float(origin[1])
        x = np.ascontiguousarray(x, np.float64)
        y = np.ascontiguousarray(y, np.float64)
        if not len(x):
            e = np.zeros(0, np.int64)
            return cls(cell, 0, 0, 1, 1, e, e.copy(), e.copy(), (ox, oy))
        col, row, flat, c0, r0, nr, nc = _bin(x, y, ox, oy, float(cell), int(pad))
        return cls(cell, int(c0), int(r0), int(nr), int(nc), col, row, flat, (ox, oy))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.nrows, self.ncols)

    def reduce_min(self, z: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Lowest z per cell (NaN where the cell holds no point, or no point of ``mask``)."""
        out = np.full(self.nrows * self.ncols, np.inf)
        _scatter_extreme(self.flat, np.asarray(z, np.float64), _mask_or_all(mask, len(self.flat)), -1.0, out)
        out[np.isinf(out)] = np.nan
        return out.reshape(self.shape)

    def reduce_max(self, z: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        out = np.full(self.nrows * self.ncols, -np.inf)
        _scatter_extreme(self.flat, np.asarray(z, np.float64), _mask_or_all(mask, len(self.flat)), 1.0, out)
        out[np.isinf(out)] = np.nan
        return out.reshape(self.shape)

    def at_points(self, grid: np.ndarray) -> np.ndarray:
        """Value of the cell holding each point."""
        return grid.reshape(-1)[self.flat]

    def by_cell(self) -> tuple[np.ndarray, np.ndarray]:
        """The points in cell order (a stable counting sort): ``order`` and the cell starts
        (``nrows·ncols + 1``; cell c holds ``order[start[c]:start[c + 1]]``)."""
        return _counting_sort(np.ascontiguousarray(self.flat, np.int64), self.nrows * self.ncols)

    def bilinear(self, grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear interpolation between cell centres; NaN cells are left out and the
        remaining weights renormalised (NaN only if all four are NaN)."""
        return _sample(grid, x, y, 1.0, self.origin[0], float(self.col0), 1.0, self.origin[1], float(self.row0),
                       self.cell, True)


def _mask_or_all(mask, n: int) -> np.ndarray:
    return np.ones(n, np.bool_) if mask is None else np.asarray(mask, np.bool_)


@numba.njit(cache=True, nogil=True)
def _scatter_extreme(flat, z, mask, sign, out):
    """``np.maximum.at(out, flat[mask], z[mask])`` (sign 1) or ``np.minimum.at`` (sign −1), NaN propagating."""
    for i in range(flat.shape[0]):
        if not mask[i]:
            continue
        k = flat[i]
        o = out[k]
        v = z[i]
        if o != o:
            continue
        if v != v or sign * v > sign * o:
            out[k] = v


@numba.njit(cache=True, nogil=True)
def _bin(x, y, ox, oy, cell, pad):
    """Global cells floor((x + ox) / cell) of each point, in one pass: column, row and flat index
    in the points' bounding box of cells plus ``pad``, its first column and row, its shape."""
    n = x.shape[0]
    col = np.empty(n, np.int64)
    row = np.empty(n, np.int64)
    for i in range(n):
        col[i] = np.int64(math.floor((x[i] + ox) / cell))
        row[i] = np.int64(math.floor((y[i] + oy) / cell))
    c0 = col.min() - pad
    r0 = row.min() - pad
    nc = col.max() - c0 + 1 + pad
    nr = row.max() - r0 + 1 + pad
    flat = np.empty(n, np.int64)
    for i in range(n):
        col[i] -= c0
        row[i] -= r0
        flat[i] = row[i] * nc + col[i]
    return col, row, flat, c0, r0, nr, nc


@numba.njit(cache=True, nogil=True)
def _counting_sort(flat, ncell):
    start = np.zeros(ncell + 1, np.int64)
    for i in range(flat.shape[0]):
        start[flat[i] + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    pos = start[:-1].copy()
    order = np.empty(flat.shape[0], np.int64)
    for i in range(flat.shape[0]):
        c = flat[i]
        order[pos[c]] = i
        pos[c] += 1
    return order, start


# -- the bilinear sampler -----------------------------------------------------------

def sample_bilinear(win: RasterWindow, grid: np.ndarray, x, y) -> np.ndarray:
    """Bilinear interpolation of a raster of ``win`` (values at cell centres) at local points.
    Beyond the outer centres the edge values are held (``scipy.ndimage.map_coordinates(...,
    order=1, mode="nearest")``); a NaN among the four cells around a point gives NaN."""
    return _sample(grid, x, y, 1.0, -float(win.x0), 0.0, -1.0, float(win.y1), 0.0, float(win.cell), False)


def _sample(grid, x, y, sx, px, qx, sy, py, qy, cell, skip_nan):
    """The one bilinear kernel, at column ``(sx·x + px) / cell − 0.5 − qx`` and row
    ``(sy·y + py) / cell − 0.5 − qy`` of ``grid`` (positions from the centre of cell (0, 0));
    with ``skip_nan`` NaN cells are left out and the other weights renormalised."""
    g = np.ascontiguousarray(grid, dtype=np.float64)
    if g.ndim != 2 or g.size == 0:
        raise ValueError(f"bilinear sampling needs a non-empty 2-D raster, not shape {g.shape}")
    return _bilinear(g, np.asarray(x, np.float64), np.asarray(y, np.float64), float(sx), float(px), float(qx),
                     float(sy), float(py), float(qy), float(cell), bool(skip_nan))


@numba.njit(cache=True, nogil=True)
def _bilinear(g, x, y, sx, px, qx, sy, py, qy, cell, skip_nan):
    h, w = g.shape
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        # from absolute coordinates (the same in every chunk); sx·x is exact for sx = ±1, and
        # −y + y1 equals y1 − y, so these are the bits of the two samplers this one replaced
        cx = (sx * x[i] + px) / cell - 0.5 - qx
        cy = (sy * y[i] + py) / cell - 0.5 - qy
        if not (math.isfinite(cx) and math.isfinite(cy)):
            out[i] = np.nan
            continue
        c0 = math.floor(cx)
        r0 = math.floor(cy)
        tx = cx - c0
        ty = cy - r0
        ca = min(max(c0, 0), w - 1)
        cb = min(max(c0 + 1, 0), w - 1)
        ra = min(max(r0, 0), h - 1)
        rb = min(max(r0 + 1, 0), h - 1)
        if not skip_nan:
            out[i] = ((1.0 - ty) * ((1.0 - tx) * g[ra, ca] + tx * g[ra, cb])
                      + ty * ((1.0 - tx) * g[rb, ca] + tx * g[rb, cb]))
            continue
        acc = 0.0
        ws = 0.0
        v = g[ra, ca]
        if v == v:
            wt = (1 - tx) * (1 - ty)
            acc += wt * v
            ws += wt
        v = g[ra, cb]
        if v == v:
            wt = tx * (1 - ty)
            acc += wt * v
            ws += wt
        v = g[rb, ca]
        if v == v:
            wt = (1 - tx) * ty
            acc += wt * v
            ws += wt
        v = g[rb, cb]
        if v == v:
            wt = tx * ty
            acc += wt * v
            ws += wt
        out[i] = acc / ws if ws > 1e-12 else np.nan
    return out
