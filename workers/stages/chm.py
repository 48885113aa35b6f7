"""The CHM stage: canopy (and building) height, DSM − DTM clamped at 0."""
from __future__ import annotations

from typing import ClassVar

from .base import Stage
from .dsm import base_layer
from .registry import register


@register
class ChmStage(Stage):
    """Canopy height model: DSM − DTM, clamped at 0 (cell by cell: no reach of its own)."""

    type: ClassVar[str] = "chm"
    split_mode: ClassVar[str] = "rasters"
    description: ClassVar[str] = "canopy height model: DSM - DTM, clamped at 0"
    reads: ClassVar[tuple[str, ...]] = ("dsm", "dtm")
    requires: ClassVar[tuple[str, ...]] = ("dsm", "dtm")

    def outputs(self, layout):
        return (base_layer(layout, "chm", "Canopy height model: DSM - DTM, clamped at 0", "max"),)

    def __call__(self, chunk, layers, window):
        from pointmill.workers import raster

        layers["chm"] = raster.chm(layers["dsm"], layers["dtm"])
        return chunk, layers
