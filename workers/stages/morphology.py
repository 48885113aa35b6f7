"""The morphology stage: object classes, building and vegetation rasters, and the coarse morphology grid.

The work is :func:`workers.morphology_stage.morphology_layers`; this is its place among the stages.
"""
from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace
from typing import ClassVar

from .base import Grid, Layer, Stage
from .registry import register
from pointmill.workers.morphology.params import MorphologyParams


@register
class MorphologyStage(Stage, MorphologyParams):
    """λp, λf(θ), building heights, walls, vegetation, zd and z0 on a coarse grid, and building
    and vegetation masks at the base cell."""

    type: ClassVar[str] = "morphology"
    description: ClassVar[str] = ("urban morphology: building and vegetation classes, λp, λf per wind direction, "
                                  "height statistics, wall area, zd and z0 on a coarse grid")
    reads: ClassVar[tuple[str, ...]] = ("noise", "ground", "dsm", "dtm")
    requires: ClassVar[tuple[str, ...]] = ("dsm", "dtm")

    def neighbourhood(self, cell: float = 1.0) -> float:
        """The layers' and the classes' reach (:meth:`MorphologyParams.neighbourhood`) and 3 cells
        for the height above the bilinear DTM."""
        return MorphologyParams.neighbourhood(self, cell) + 3 * cell

    def min_buffer(self, cell: float = 1.0) -> float:
        """The wall fits' and the building raster's margin (:func:`~pointmill.workers.morphology.buffer_cells_needed`)."""
        from pointmill.workers.morphology import buffer_cells_needed

        return buffer_cells_needed(self, cell) * cell

    def _arrays(self, layout):
        from pointmill.workers.morphology_stage import morphology_arrays

        return morphology_arrays(layout, self)

    def outputs(self, layout) -> tuple[Layer, ...]:
        return tuple(self._arrays(layout)[0])

    def grids(self, layout) -> tuple[Grid, ...]:
        return (self._arrays(layout)[1],)

    def mosaic_attrs(self, layout) -> dict:
        return self._arrays(layout)[2]

    def binning_cells(self) -> tuple[float, ...]:
        return (float(self.cell),)

    def check_grid(self, tile: float, cell: float) -> None:
        MorphologyParams.check_grid(self, tile, cell)

    def __call__(self, chunk, layers, window):
        from pointmill.workers.morphology_stage import morphology_layers
        from pointmill.workers.raster import RasterWindow

        # the stage writes the object classes into its chunk's classification: a copy of its own
        chunk = replace(chunk, classification=chunk.classification.copy())
        ctx = SimpleNamespace(morphology_params=self, window=RasterWindow(window.tile, window.cell, window.buffer))
        for name, v in morphology_layers(chunk, layers, ctx).items():
            layers[name.removeprefix("morph:")] = v
        return chunk, layers
