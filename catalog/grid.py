"""The fixed, origin-aligned tile grid of a mosaic.

Tiles are squares of ``tile`` metres whose corners sit on integer multiples of ``tile``
in the mosaic CRS. Raster cells are squares of ``cell`` metres, and ``tile`` must be an
integer multiple of ``cell`` so that every tile holds whole cells and one Zarr chunk is
exactly one tile. Tile indices (ti, tj) count columns eastwards and rows northwards:
tile (ti, tj) covers x in [ti*tile, (ti+1)*tile) and y in [tj*tile, (tj+1)*tile).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import GridError


@dataclass(frozen=True)
class TileGrid:
    tile: float
    cell: float

    def __post_init__(self):
        if not (self.tile > 0 and self.cell > 0):
            raise GridError(f"tile ({self.tile}) and cell ({self.cell}) must be positive")
        n = self.tile / self.cell
        if abs(n - round(n)) > 1e-9 * max(1.0, n):
            raise GridError(f"tile size {self.tile} m is not a whole multiple of cell size {self.cell} m")

    @property
    def cells_per_tile(self) -> int:
        return int(round(self.tile / self.cell))

    def tile_bounds(self, ti: int, tj: int) -> tuple[float, float, float, float]:
        t = self.tile
        return (ti * t, tj * t, (ti + 1) * t, (tj + 1) * t)

    def tiles_covering(self, bbox, closed: bool = False) -> tuple[int, int, int, int]:
        """Inclusive tile index range (ti0, tj0, ti1, tj1) covering ``bbox`` (xmin, ymin, xmax, ymax).

        Tiles are half-open, so a half-open area [xmin, xmax) ends in the tile holding the
        last point before xmax. ``closed``: the area includes its east and north edges (a
        data extent: the bounds of the points, which may lie exactly on them), so it ends
        in the tile holding xmax itself.
        """
        xmin, ymin, xmax, ymax = bbox
        if not (xmax > xmin and ymax > ymin):
            raise GridError(f"empty area {bbox}")
        t = self.tile
        ti0 = math.floor(xmin / t)
        tj0 = math.floor(ymin / t)
        if closed:
            ti1 = math.floor(xmax / t)
            tj1 = math.floor(ymax / t)
        else:
            ti1 = math.ceil(xmax / t) - 1
            tj1 = math.ceil(ymax / t) - 1
        return ti0, tj0, max(ti0, ti1), max(tj0, tj1)


@dataclass(frozen=True)
class MosaicLayout:
    """The raster extent of a mosaic: a block of whole tiles of ``grid``.

    Row 0 of the arrays is the northern edge (north-up), as GeoTIFF and rioxarray expect.
    """

    grid: TileGrid
    ti0: int
    tj0: int
    ti1: int
    tj1: int

    @classmethod
    def covering(cls, grid: TileGrid, bbox, closed: bool = False) -> "MosaicLayout":
        """The tiles covering ``bbox`` (``closed``: see :meth:`TileGrid.tiles_covering`)."""
        return cls(grid, *grid.tiles_covering(bbox, closed))

    @property
    def ntiles_x(self) -> int:
        return self.ti1 - self.ti0 + 1

    @property
    def ntiles_y(self) -> int:
        return self.tj1 - self.tj0 + 1

    @property
    def shape(self) -> tuple[int, int]:
        n = self.grid.cells_per_tile
        return (self.ntiles_y * n, self.ntiles_x * n)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        t = self.grid.tile
        return (self.ti0 * t, self.tj0 * t, (self.ti1 + 1) * t, (self.tj1 + 1) * t)

    @property
    def transform(self) -> tuple[float, float, float, float, float, float]:
        """Affine (a, b, c, d, e, f) as rasterio/affine order: x = a*col + b*row + c."""
        xmin, _, _, ymax = self.bounds
        c = self.grid.cell
        return (c, 0.0, xmin, 0.0, -c, ymax)

    @property
    def geotransform(self) -> tuple[float, float, float, float, float, float]:
        """GDAL order: (xmin, cell, 0, ymax, 0, -cell)."""
        xmin, _, _, ymax = self.bounds
        c = self.grid.cell
        return (xmin, c, 0.0, ymax, 0.0, -c)

    def tiles(self):
        """Every tile of the layout, row-major from the south-west."""
        for tj in range(self.tj0, self.tj1 + 1):
            for ti in range(self.ti0, self.ti1 + 1):
                yield ti, tj

    def tile_slices(self, ti: int, tj: int) -> tuple[slice, slice]:
        """Array (row, col) slices of tile (ti, tj); exactly one Zarr chunk."""
        n = self.grid.cells_per_tile
        col0 = (ti - self.ti0) * n
        row0 = (self.tj1 - tj) * n
        return slice(row0, row0 + n), slice(col0, col0 + n)

    def x_centres(self):
        import numpy as np

        xmin = self.bounds[0]
        return xmin + (np.arange(self.shape[1]) + 0.5) * self.grid.cell

    def y_centres(self):
        import numpy as np

        ymax = self.bounds[3]
        return ymax - (np.arange(self.shape[0]) + 0.5) * self.grid.cell
