"""The noise stage: statistical, isolated, low and high outliers become class 7 (:mod:`workers.noise`)."""
from __future__ import annotations

import math
from dataclasses import replace
from typing import ClassVar

from pydantic import Field

from .base import Stage
from .registry import register


@register
class NoiseStage(Stage):
    """Flag noise as class 7 (nothing is deleted): statistical and isolated outliers, low and high outliers."""

    type: ClassVar[str] = "noise"
    split_mode: ClassVar[str] = "points"
    description: ClassVar[str] = (
        "statistical outliers (k-NN mean distance above μ + kσ over a moving window), optionally isolated points, "
        "and low and high outliers (far below or above every nearby cell's lowest or highest point) become class 7")

    enabled: bool = Field(True, description="run the noise stage at all")
    # statistical outlier removal
    sor: bool = Field(True, description="statistical outlier removal (k-NN mean distance above μ + kσ)")
    sor_k: int = Field(8, ge=1, le=64, description="neighbours in the mean distance (PDAL mean_k)")
    sor_multiplier: float = Field(3.0, gt=0, le=20, description="k in μ + kσ")
    sor_min_ratio: float = Field(3.0, ge=1, le=50, description="the mean distance must also exceed this multiple of μ")
    sor_max_distance: float = Field(10.0, gt=0, le=100, description="neighbours further than this (m) count as this far")
    sor_cell: float = Field(10.0, gt=0, le=200, description="cell (m) of the window over which μ and σ are taken")
    sor_window_cells: int = Field(2, ge=0, le=20, description="the window spans this many cells on each side")
    # isolated points
    isolated: bool = Field(False, description="flag points with too few neighbours (off by default: on the "
                                               "synthetic and IGN clouds every isolated point is also a statistical "
                                               "outlier, and the test costs as much as the SOR; switch it on when "
                                               "sor is off)")
    isolated_radius: float = Field(10.0, gt=0, le=100, description="search radius (m, 3-D) for isolated points")
    isolated_min_neighbours: int = Field(1, ge=1, le=64, description="fewer other points than this within the radius: isolated")
    isolated_ratio: float = Field(3.0, ge=1, le=100, description="…and the radius must also exceed this multiple of the local mean k-NN distance")
    # low and high outliers
    low: bool = Field(True, description="flag points well below their neighbours' lowest points")
    low_threshold: float = Field(3.0, gt=0, le=100, description="depth (m) below every other nearby point that makes a low outlier")
    low_rank: int = Field(2, ge=2, le=32, description="a point is low noise when fewer than low_rank − 1 cells around it are not far above it")
    low_cell: float = Field(1.0, gt=0, le=50, description="cell (m) of the grid of lowest/highest points the low/high tests use")
    low_radius: float = Field(3.0, gt=0, le=100, description="the low/high tests look this far (m) around the point's cell")
    low_passes: int = Field(3, ge=1, le=10, description="repeat the low/high tests without the points already flagged (peels clusters)")
    high: bool = Field(True, description="flag points well above their neighbours' highest points")
    high_threshold: float = Field(15.0, gt=0, le=1000, description="height (m) above every other nearby point that makes a high outlier")
    high_rank: int = Field(2, ge=2, le=32, description="the same for high noise")

    def binning_cells(self) -> tuple[float, ...]:
        out = []
        if self.enabled and (self.sor or self.isolated):
            out.append(self.sor_cell)
        if self.enabled and (self.low or self.high):
            out.append(self.low_cell)
        return tuple(out)

    def neighbourhood(self, cell: float | None = None) -> float:
        """How far (m, in x and in y: the chunk buffer is a box) a point's verdict depends
        on other points.

        SOR and isolated: the window reaches ``sor_window_cells`` cells beyond the point's
        own cell, and every point in it needs its k-NN distances (within the bound).
        Low/high: each pass looks h = ceil(low_radius / low_cell) cells around the
        point's cell, at cells whose lowest point the previous pass may have removed.
        """
        r = 0.0
        if self.enabled:
            if self.sor or self.isolated:  # both use the windowed statistics of k-NN distances
                bound = max(self.sor_max_distance, self.isolated_radius)
                r = max(r, (self.sor_window_cells + 1) * self.sor_cell + bound)
            if self.low or self.high:
                h = max(1, math.ceil(self.low_radius / self.low_cell - 1e-9))
                r = max(r, (self.low_passes * h + 1) * self.low_cell)
        return r

    def __call__(self, chunk, layers, window):
        if not len(chunk) or not self.enabled:
            return chunk, layers
        from pointmill.workers.chunk import CLASS_NOISE
        from pointmill.workers.noise import classify_noise

        cls = chunk.classification.copy()
        cls[classify_noise(chunk.x, chunk.y, chunk.z, self, origin=chunk.origin)] = CLASS_NOISE
        return replace(chunk, classification=cls), layers
