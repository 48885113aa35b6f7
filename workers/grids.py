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

__all__ = ["CellGrid", "RasterWindow", "bilinear", "global_cells", "sample_bilinear"]


def global_cells(v, origin: float, cell: float) -> np.ndarray:
    """Global cell indices ``floor((v + origin) / cell)`` (int64) of local coordinates ``v``."""
    return np.floor((np.asarray(v, np.float64) + origin) / cell).astype(np.int64)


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
        gx = global_cells(x, ox, cell)
        gy = global_cells(y, oy, cell)
        if len(x):
            c0, r0 = int(gx.min()) - pad, int(gy.min()) - pad
            nc, nr = int(gx.max()) - c0 + 1 + pad, int(gy.max()) - r0 + 1 + pad
        else:
            c0 = r0 = 0
            nc = nr = 1
        col = gx - c0
        row = gy - r0
        return cls(cell, c0, r0, nr, nc, col, row, row * nc + col, (ox, oy))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.nrows, self.ncols)

    def reduce_min(self, z: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Lowest z per cell (NaN where the cell holds no point, or no point of ``mask``)."""
        out = np.full(self.nrows * self.ncols, np.inf)
        if mask is None:
            np.minimum.at(out, self.flat, z)
        else:
            np.minimum.at(out, self.flat[mask], z[mask])
        out[np.isinf(out)] = np.nan
        return out.reshape(self.shape)

    def reduce_max(self, z: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        out = np.full(self.nrows * self.ncols, -np.inf)
        if mask is None:
            np.maximum.at(out, self.flat, z)
        else:
            np.maximum.at(out, self.flat[mask], z[mask])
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
        fx = (np.asarray(x, np.float64) + self.origin[0]) / self.cell - 0.5 - float(self.col0)
        fy = (np.asarray(y, np.float64) + self.origin[1]) / self.cell - 0.5 - float(self.row0)
        return bilinear(grid, fx, fy, skip_nan=True)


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

def bilinear(grid: np.ndarray, fx, fy, *, skip_nan: bool = False) -> np.ndarray:
    """Bilinear interpolation of ``grid`` (values at cell centres) at fractional cell positions:
    ``fx`` columns and ``fy`` rows from the centre of cell (0, 0). Beyond the outer centres the
    edge values are held (``scipy.ndimage.map_coordinates(..., order=1, mode="nearest")``).
    A NaN among the four cells gives NaN, or with ``skip_nan`` is left out and the other
    weights renormalised (NaN only when all four are)."""
    g = np.ascontiguousarray(grid, dtype=np.float64)
    if g.ndim != 2 or g.size == 0:
        raise ValueError(f"bilinear sampling needs a non-empty 2-D raster, not shape {g.shape}")
    return _bilinear(g, np.asarray(fx, np.float64), np.asarray(fy, np.float64), bool(skip_nan))


def sample_bilinear(win: RasterWindow, grid: np.ndarray, x, y) -> np.ndarray:
    """Bilinear interpolation of a raster of ``win`` at local points; a NaN among the four cells
    around a point gives NaN."""
    fx = (np.asarray(x, np.float64) - float(win.x0)) / float(win.cell) - 0.5
    fy = (float(win.y1) - np.asarray(y, np.float64)) / float(win.cell) - 0.5
    return bilinear(grid, fx, fy)


@numba.njit(cache=True, nogil=True)
def _bilinear(g, fx, fy, skip_nan):
    h, w = g.shape
    out = np.empty(fx.shape[0])
    for i in range(fx.shape[0]):
        cx = fx[i]
        cy = fy[i]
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
