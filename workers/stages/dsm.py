"""The DSM stage: the highest non-noise point per cell, holes up to ``fill_holes`` cells wide filled."""
from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import Field

from .base import Layer, Stage
from .registry import register

HIGHEST = "_highest"  # scratch layer (never stored): the highest non-noise point per cell, before filling


def highest_of_valid(chunk, layers: dict, window) -> np.ndarray:
    """The highest non-noise point of each cell of ``window`` (NaN: none), computed once per chunk."""
    top = layers.get(HIGHEST)
    if top is None:
        from pointmill.workers import raster
        from pointmill.workers.chunk import CLASS_NOISE

        top = layers[HIGHEST] = raster.highest_except(window, chunk.x, chunk.y, chunk.z, chunk.classification,
                                                      CLASS_NOISE)
    return top


def base_layer(layout, name: str, long_name: str, reduction: str, *, dtype: str = "float32", fill=np.nan,
               units: str | None = "m", **attrs) -> Layer:
    """A 2-D layer of the base grid (one tile of cells per chunk)."""
    n = layout.grid.cells_per_tile
    a = {"long_name": long_name, **({"units": units} if units is not None else {}), **attrs}
    return Layer(name, ("y", "x"), dtype, fill, (n, n), a, reduction=reduction)


@register
class DsmStage(Stage):
    """Digital surface model: the highest point per cell; holes up to ``fill_holes`` cells wide are filled."""

    type: ClassVar[str] = "dsm"
    split_mode: ClassVar[str] = "rasters"
    description: ClassVar[str] = "digital surface model: the highest non-noise point per cell, small holes filled"
    reads: ClassVar[tuple[str, ...]] = ("noise",)

    fill_holes: int = Field(3, ge=0, le=50, description="widest hole (in cells) filled from its neighbours")

    def neighbourhood(self, cell: float) -> float:
        from pointmill.workers.raster import dsm_reach

        return dsm_reach(self.fill_holes, cell)

    def outputs(self, layout):
        return (base_layer(layout, "dsm", "Digital surface model: highest return per cell, small holes filled", "max"),)

    def __call__(self, chunk, layers, window):
        from pointmill.workers import raster

        layers["dsm"] = raster.fill_small_holes(highest_of_valid(chunk, layers, window), self.fill_holes)
        return chunk, layers
