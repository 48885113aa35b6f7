"""The DTM stage: linear interpolation in a Delaunay TIN of the ground points, local by construction."""
from __future__ import annotations

from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator

from .base import Stage
from .dsm import base_layer, highest_of_valid
from .registry import register

DTM_FILLED = "dtm_filled"


@register
class DtmStage(Stage):
    """Digital terrain model: linear interpolation in a Delaunay TIN of the ground points.

    A cell is interpolated inside a triangle whose circumscribed circle (which holds no
    ground point) is at most ``max_gap`` across; other cells within ``max_fill`` of a ground
    point (within ``max_gap``, for cells that hold returns) take the nearest one's height
    and are flagged in ``dtm_filled``; the rest are NaN. Both rules are local, so the DTM
    is the same in every tiling.
    """

    type: ClassVar[str] = "dtm"
    split_mode: ClassVar[str] = "rasters"
    description: ClassVar[str] = ("digital terrain model: linear TIN of the ground points within max_gap, "
                                  "nearest ground value within max_fill (flagged in dtm_filled)")
    reads: ClassVar[tuple[str, ...]] = ("noise", "ground")
    requires: ClassVar[tuple[str, ...]] = ("ground",)

    max_gap: float = Field(50.0, gt=0, le=1000, description=(
        "widest gap in the ground (m) the TIN interpolates across: only triangles whose circumcircle is at "
        "most this wide are used (so the DTM at a cell depends only on the ground within max_gap of it)"))
    max_edge: float | None = Field(None, gt=0, description="also drop triangles with an edge longer than this (m)")
    max_fill: float = Field(10.0, ge=0, le=1000, description=(
        "other cells within this distance (m) of a ground point take the nearest one's height (flagged in "
        "dtm_filled; cells that hold returns, such as a wide roof, within max_gap); further out the DTM is NaN"))
    fill: Literal["nearest", "none"] = Field(
        "nearest", description="cells outside the kept triangles: nearest ground value within max_fill, or left NaN")
    thin: float = Field(1.0, ge=0, le=1, description=(
        "keep at most one ground point per square of thin × cell (the one nearest its centre) in the TIN; "
        "0 keeps every ground point"))

    @field_validator("thin")
    @classmethod
    def _thin(cls, v):
        if v > 0 and abs(1 / v - round(1 / v)) > 1e-9:
            raise ValueError("thin must be 0 or 1/k for a whole k (1, 0.5, 0.25...), so squares tile the cell")
        return v

    def reach(self, cell: float) -> float:
        """How far (m) a DTM cell depends on the ground points."""
        from pointmill.workers.raster import dtm_reach

        return dtm_reach(self.max_gap, self.max_fill, cell, self.thin)

    def neighbourhood(self, cell: float) -> float:
        return self.reach(cell)

    def outputs(self, layout):
        return (base_layer(layout, "dtm", "Digital terrain model: linear TIN of the ground points", "mean"),
                base_layer(layout, DTM_FILLED, "1 where the DTM value was filled (no ground nearby: outside the TIN "
                                               "or past max_edge), 0 where interpolated in the TIN, 255 where no data",
                           "mode", dtype="uint8", fill=255, units=None, flag_values=[0, 1],
                           flag_meanings="interpolated filled"))

    def __call__(self, chunk, layers, window):
        """Only the tile is interpolated (plus ``window.margin``, when a later stage needs heights
        above ground across the buffer); cells with returns are filled as far as ``max_gap``."""
        from pointmill.workers import raster
        from pointmill.workers.chunk import CLASS_GROUND

        top = highest_of_valid(chunk, layers, window)
        g = chunk.classification == CLASS_GROUND
        d = raster.dtm(window, chunk.x[g], chunk.y[g], chunk.z[g], max_gap=self.max_gap, max_edge=self.max_edge,
                       max_fill=self.max_fill, fill=self.fill, margin=window.margin, thin=self.thin,
                       data=np.isfinite(top))
        layers["dtm"] = d.z
        layers[DTM_FILLED] = d.flag
        return chunk, layers
