"""Options of the morphology stage, its wind directions and buffer, and the mosaic's attributes."""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from pointmill.catalog.errors import OptionError
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..walls import reach

__all__ = ["MorphologyParams", "WIND_CONVENTION", "directions", "buffer_cells_needed", "fit_cells", "wind_vectors",
           "attributes", "LAYERS_2D", "LAYERS_DIR"]

WIND_CONVENTION = ("meteorological: direction the wind blows from, degrees clockwise from north "
                   "(0 = north wind, 90 = east wind)")

# Output layers of tile_morphology: 2-D (m, m) and per direction (ndir, m, m).
LAYERS_2D = ("lambda_p", "lambda_f_mean", "zh_mean", "zh_max", "zh_std", "wall_area_index", "veg_fraction",
             "veg_height_mean", "zd_macdonald", "z0_macdonald", "zd_kanda", "z0_kanda", "nodata_fraction")
LAYERS_DIR = ("lambda_f", "z0_macdonald_dir", "z0_kanda_dir")


class MorphologyParams(BaseModel):
    """Options of the morphology stage (``[morphology]`` in a job file)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # grid and directions
    cell: float = Field(100.0, gt=0, description="morphology cell (m); the tile must be a whole multiple of it "
                                                 "and the base cell must divide it")
    directions: int | list[float] = Field(
        16, description="wind directions for λf: a count n (n directions every 360/n degrees from 0) or an explicit "
                        "list of degrees; meteorological convention (where the wind comes from, clockwise from north)")
    # buildings and vegetation
    use_classes: bool = Field(True, description="trust the files' ASPRS classes 6 (building) and 3/4/5 "
                                                "(vegetation) where points carry them; otherwise classify by geometry")
    height_threshold: float = Field(2.0, ge=0, le=50, description="points at least this high (m) above the DTM are "
                                                                  "classified as building or vegetation")
    low_veg_max: float = Field(0.5, ge=0, description="vegetation below this height (m) is class 3 (low)")
    medium_veg_max: float = Field(2.0, ge=0, description="vegetation below this height (m) is class 4 (medium), "
                                                         "above it class 5 (high)")
    knn: int = Field(12, ge=4, le=64, description="neighbours (at most) in the covariance features of a point")
    feature_radius: float = Field(1.5, gt=0, le=10, description="neighbours further than this (m, 3-D) are "
                                                                "left out of a point's covariance features")
    feature_radius_max: float = Field(4.0, gt=0, le=10, description="where the survey is too sparse to hold knn "
                                                                    "points within feature_radius, the radius grows "
                                                                    "up to this (m)")
    vote_radius: float = Field(2.0, gt=0, le=10, description="a point is a building candidate when enough of the "
                                                             "elevated points within this horizontal distance (m, "
                                                             "square window) are planar and single-return")
    opening_radius: float = Field(1.25, ge=0, le=10, description="building candidates must lie within this radius "
                                                                 "(m) of a cell where they make 80 % of all points: "
                                                                 "objects narrower than about twice it are not "
                                                                 "buildings; 0: off")
    # walls
    wall_step: float = Field(1.0, gt=0, description="a height jump (m) between neighbouring building pixels at "
                                                    "least this large is a wall; smaller ones are roof slope")
    wall_fit_radius: float = Field(10.0, gt=0, le=50, description="metres of wall chain, on either side of a wall "
                                                                   "edge and never past a corner, that its wall line is "
                                                                   "fitted to (at least 4 cells)")
    corner_angle: float = Field(40.0, ge=10, le=80, description="a wall chain turning by at least this many degrees "
                                                               "(sharpest within half a corner_span) is a corner")
    corner_span: int = Field(8, ge=3, le=20, description="cells of chain on either side of a vertex whose line fits "
                                                          "measure its turn")
    roof_min_slope: float = Field(0.1, ge=0, le=1, description="roof slopes (rise over run) below this do not add "
                                                               "frontal area (the noise of the points' heights)")
    # roughness
    macdonald_alpha: float = Field(4.43, gt=1, description="Macdonald et al. (1998) α (4.43: staggered arrays)")
    macdonald_beta: float = Field(1.0, gt=0, description="Macdonald et al. (1998) β (1.0: staggered arrays)")
    drag_coefficient: float = Field(1.2, gt=0, description="obstacle drag coefficient CD")
    von_karman: float = Field(0.4, gt=0, description="von Kármán constant κ")
    kanda_a0: float = Field(1.29, description="Kanda et al. (2013) a0")
    kanda_b0: float = Field(0.36, description="Kanda et al. (2013) b0")
    kanda_c0: float = Field(-0.17, description="Kanda et al. (2013) c0")
    kanda_a1: float = Field(0.71, description="Kanda et al. (2013) a1")
    kanda_b1: float = Field(20.21, description="Kanda et al. (2013) b1")
    kanda_c1: float = Field(-0.77, description="Kanda et al. (2013) c1")
    zd_open: float = Field(0.1, ge=0, description="zd (m) of a cell without buildings (UMEP's open-country value)")
    z0_open: float = Field(0.03, gt=0, description="z0 (m) of a cell without buildings (open country, "
                                                   "Davenport et al. 2000; UMEP's value)")

    @model_validator(mode="after")
    def _veg_breaks(self):
        if self.medium_veg_max < self.low_veg_max:
            raise ValueError(f"medium_veg_max ({self.medium_veg_max}) is below low_veg_max ({self.low_veg_max})")
        return self

    @field_validator("directions")
    @classmethod
    def _directions(cls, v):
        if isinstance(v, bool):
            raise ValueError("directions is a count or a list of degrees")
        if isinstance(v, int):
            if not 1 <= v <= 360:
                raise ValueError(f"directions count must be in [1, 360], not {v}")
            return v
        vals = [float(a) for a in v]
        if not vals:
            raise ValueError("directions list is empty")
        bad = [a for a in vals if not (0.0 <= a < 360.0) or not math.isfinite(a)]
        if bad:
            raise ValueError(f"directions must be in [0, 360): {bad}")
        if len(set(vals)) != len(vals):
            raise ValueError("directions has duplicates")
        return vals

    def classify_radius(self) -> float:
        """How far (m) the class of a point depends on other points (:func:`workers.buildings.classify_objects`).

        Up to ``feature_radius_max`` m for covariance features (their radius depends on
        the density of the 5 × 5 m around: 4 m), taken at one point per 1 m cell (up to
        √2 m away), then ``vote_radius`` m for the vote and twice ``opening_radius`` for
        the opening, each on a 0.5 m grid (0.5 m of discretisation each).
        """
        feat = max(self.feature_radius, self.feature_radius_max, 2.5)
        return feat + math.sqrt(2.0) + self.vote_radius + 2 * self.opening_radius + 1.0

    def neighbourhood(self, cell: float = 1.0) -> float:
        """Buffer (m) the stage needs around a tile, for a base raster cell of ``cell`` m.

        The layers of a tile look :func:`buffer_cells_needed` base cells beyond it (a wall
        edge's line depends on the chain within :func:`workers.walls.reach` cells, the
        building raster's cells on the points within 3 cells), and the classes of the
        points there look :meth:`classify_radius` m further.
        Pass the job's base cell: the default (1 m) is the job default.
        """
        return buffer_cells_needed(self, cell) * cell + self.classify_radius()

    def check_grid(self, tile: float, cell: float) -> None:
        """Raise :class:`OptionError` (``morphology.cell``) unless tile = k·morph cell = k·j·cell."""
        n = tile / self.cell
        if abs(n - round(n)) > 1e-9 * max(1.0, n) or round(n) < 1:
            raise OptionError("morphology.cell", f"the tile ({tile} m) must be a whole multiple of the morphology "
                                                 f"cell ({self.cell} m)")
        k = self.cell / cell
        if abs(k - round(k)) > 1e-9 * max(1.0, k) or round(k) < 1:
            raise OptionError("morphology.cell", f"the morphology cell ({self.cell} m) must be a whole multiple of "
                                                 f"the base cell ({cell} m)")


def fit_cells(params: MorphologyParams, cell: float) -> int:
    """``wall_fit_radius`` in base cells (at least 4)."""
    return max(4, int(math.ceil(params.wall_fit_radius / cell - 1e-9)))


def buffer_cells_needed(params: MorphologyParams, cell: float = 0.5) -> int:
    """Base cells (of ``cell`` m) of buffer :func:`tile_morphology` needs around the tile:
    the walls' reach along their chains, one more cell for the edges' pixels and the roof
    planes, and 3 for the building raster itself (:func:`workers.buildings.object_rasters`)."""
    return reach(fit_cells(params, cell), params.corner_span) + 1 + 3


def directions(params: MorphologyParams) -> np.ndarray:
    """Wind directions (degrees, meteorological) of ``params``, as a float64 array."""
    d = params.directions
    if isinstance(d, int):
        return np.arange(d, dtype=np.float64) * (360.0 / d)
    return np.asarray(d, dtype=np.float64)


def wind_vectors(theta_deg: np.ndarray) -> np.ndarray:
    """Unit vectors (east, north) pointing to where the wind comes from, shape (ndir, 2)."""
    t = np.radians(np.asarray(theta_deg, dtype=np.float64))
    w = np.column_stack([np.sin(t), np.cos(t)])
    w[np.abs(w) < 1e-12] = 0.0  # exact zeros for winds along the grid axes
    return w


def attributes(params: MorphologyParams) -> dict[str, Any]:
    """Attributes to store with the morphology layers of a mosaic."""
    return {
        "wind_direction_convention": WIND_CONVENTION,
        "directions_deg": [float(a) for a in directions(params)],
        "morphology_cell_m": params.cell,
        "lambda_f_definition": "frontal area of windward walls (projected normal to the wind) over the cell's "
                               "plan area, integrated over the whole cell",
        "roughness": {
            "macdonald_1998": {"alpha": params.macdonald_alpha, "beta": params.macdonald_beta,
                               "CD": params.drag_coefficient, "kappa": params.von_karman},
            "kanda_2013": {"a0": params.kanda_a0, "b0": params.kanda_b0, "c0": params.kanda_c0,
                           "a1": params.kanda_a1, "b1": params.kanda_b1, "c1": params.kanda_c1},
            "open_country": {"zd": params.zd_open, "z0": params.z0_open},
        },
    }
