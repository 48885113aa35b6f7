"""Urban morphology on a coarse grid: λp, λf(θ), building heights, walls, vegetation, zd, z0.

Inputs are two *buffered* rasters at the base cell (see :mod:`workers.raster`): the
building height above ground (0 where there is no building, NaN where there is no data)
and the vegetation height. :func:`tile_morphology` returns, for every morphology cell of
the tile proper (``params.cell`` metres, 100 m by default; the tile holds whole cells):

- ``lambda_p``: building plan area / cell area;
- ``lambda_f``: frontal area index for each wind direction, shape (ndir, m, m), and
  ``lambda_f_mean``, its mean over the directions (UMEP's isotropic ``fai``);
- ``zh_mean``, ``zh_max``, ``zh_std``: building height over the building pixels, area-weighted;
- ``wall_area_index``: total wall area / cell area (outer walls and roof steps);
- ``veg_fraction``, ``veg_height_mean``: vegetation cover and mean vegetation height;
- ``zd_macdonald``, ``z0_macdonald`` (Macdonald et al. 1998) and ``zd_kanda``,
  ``z0_kanda`` (Kanda et al. 2013) from the isotropic λf; ``z0_macdonald_dir`` and
  ``z0_kanda_dir`` per direction (zd does not depend on the direction);
- ``nodata_fraction``: share of the cell's pixels with no data.

Wind directions are **meteorological**: θ is the direction the wind blows *from*, in
degrees clockwise from north (0° = a north wind, 90° = an east wind). See :data:`WIND_CONVENTION`.

Frontal area
------------
λf(θ) is the area of the building walls facing the wind, projected on a plane normal to
the wind, over the cell's plan area: ``(1/A) ∫∫ max(0, ∂h/∂s) dA`` with s the downwind
coordinate, over the whole cell (not along a sample line as UMEP does). For a box of
side b and height h this is h·b for a wind normal to a face and h·b·(|sin θ| + |cos θ|) at
angle θ to it. The integral is split into walls and roof slopes.

*Walls* are the pixel edges between a building pixel and a lower one (open ground, or a
roof at least ``wall_step`` lower). Rasterised from points, a wall is a staircase, and a
ragged one where it passes close to a row of pixel centres: one-pixel teeth whose faces
look along the wall. Counting edge faces turns the teeth into frontal area whenever the
wind runs along a wall (+35 % for a wall 0.05 m from a row of centres). So walls are
measured as fitted lines (:mod:`workers.walls`): the edges are linked into chains around
each roof level, the chains cut at their corners, and each edge gets the line fitted to
its wall within ``wall_fit_radius`` metres along the chain (on sub-pixel wall points when
``wall_offset``, the points' Voronoi signed distance, is given). An edge is then a piece
of its wall of length L = nₑ·n̂ (nₑ its own normal, n̂ the fitted one: the teeth's faces,
across the wall, have none), and at every corner the tip the raster cut off, between the
chain's turning vertex and the intersection of the two fitted lines, is added to both
walls. A piece facing the wind (ŵ: unit vector to where the wind comes from) contributes
Δh·c·L·(n̂·ŵ): the fitted wall's length projected normal to the wind. The fitted normal
is uncertain by about a degree on a 10 m wall (the raster places a ragged wall to a
quarter of a cell), which max(0, ·) would turn into frontal area for walls along the wind;
so a wall only counts once it drifts across the wind by more than half a cell over the
stretch it was fitted to (in full from one cell: ``_DRIFT``), which is what the raster
can resolve.

*Roof slopes* add the positive part of the downwind slope of the roof: a least-squares
plane through the 3 × 3 pixels of the same roof around each building pixel, where it is
at least ``roof_min_slope`` steep (the noise of the points' heights on a flat roof would
otherwise add a few per cent).

Each piece belongs to the cell of its edge's higher pixel and each roof pixel to its own
cell, so a wall on a cell (or tile) boundary is counted exactly once. Every step is local
(an edge's line depends on the chain within :func:`workers.walls.reach` cells of it, and
the roof planes on one pixel around): a tile computed with :func:`buffer_cells_needed`
cells of buffer equals the same area computed as part of a larger one.

The wall area index uses the same pieces: Σ Δh·c·L / A, the fitted walls' true length
times their height.

Roughness
---------
Macdonald et al. (1998)::

    zd = zH (1 + α^(−λp) (λp − 1))
    z0 = zH (1 − zd/zH) exp(−(0.5 β CD/κ² (1 − zd/zH) λf)^(−1/2))

Kanda et al. (2013), with X = (σH + zH)/zHmax and Y = λp σH / zH::

    zd = (c0 X² + (a0 λp^b0 − c0) X) zHmax       (a0 λp^b0 zH when X is not in (0, 1])
    z0 = (b1 Y² + c1 Y + a1) z0_Macdonald

A cell without buildings gets the open-country values ``zd_open`` and ``z0_open``
(0.1 m and 0.03 m by default: UMEP's values; z0 = 0.03 m is Davenport et al.'s "open"
class). zd and z0 do not include vegetation.
"""
from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from pointmill.catalog.errors import OptionError

from .walls import reach, roof_gradient, wall_pieces

WIND_CONVENTION = ("meteorological: direction the wind blows from, degrees clockwise from north "
                   "(0 = north wind, 90 = east wind)")

__all__ = [
    "MorphologyParams",
    "WIND_CONVENTION",
    "directions",
    "buffer_cells_needed",
    "wind_vectors",
    "tile_morphology",
    "macdonald",
    "kanda",
    "attributes",
    "LAYERS_2D",
    "LAYERS_DIR",
]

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
    feature_radius_max: float = Field(2.5, gt=0, le=10, description="where the survey is too sparse to hold knn "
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
        the density of the 5 × 5 m around: 2.5 m), taken at one point per 1 m cell (up to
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


# ----------------------------------------------------------------------------- roughness
def macdonald(lambda_p, lambda_f, zh, params: MorphologyParams) -> tuple[np.ndarray, np.ndarray]:
    """Macdonald et al. (1998) (zd, z0); open-country values where zH = 0 (no building)."""
    lp = np.asarray(lambda_p, dtype=np.float64)
    lf = np.asarray(lambda_f, dtype=np.float64)
    zh = np.asarray(zh, dtype=np.float64)
    lp, lf, zh = np.broadcast_arrays(lp, lf, zh)
    built = (zh > 0) & (lp > 0)
    a, b, cd, k = params.macdonald_alpha, params.macdonald_beta, params.drag_coefficient, params.von_karman
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        zd_rel = 1.0 + a ** (-lp) * (lp - 1.0)
        arg = 0.5 * b * cd / k ** 2 * (1.0 - zd_rel) * lf
        z0_rel = np.where(arg > 0, (1.0 - zd_rel) * np.exp(-1.0 / np.sqrt(np.where(arg > 0, arg, 1.0))), 0.0)
    zd = np.where(built, zd_rel * zh, params.zd_open)
    z0 = np.where(built, z0_rel * zh, params.z0_open)
    return zd, z0


def kanda(lambda_p, lambda_f, zh, zh_max, zh_std, params: MorphologyParams) -> tuple[np.ndarray, np.ndarray]:
    """Kanda et al. (2013) (zd, z0); open-country values where zH = 0 (no building)."""
    lp, lf, zh, zmax, sd = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                                 for v in (lambda_p, lambda_f, zh, zh_max, zh_std)))
    built = (zh > 0) & (lp > 0) & (zmax > 0)
    _, z0_mac = macdonald(lp, lf, zh, params)
    a0, b0, c0 = params.kanda_a0, params.kanda_b0, params.kanda_c0
    a1, b1, c1 = params.kanda_a1, params.kanda_b1, params.kanda_c1
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (sd + zh) / zmax
        lpb = np.where(lp > 0, lp, 1.0) ** b0
        zd_in = (c0 * x ** 2 + (a0 * lpb - c0) * x) * zmax
        zd_out = a0 * lpb * zh
        zd = np.where((x > 0) & (x <= 1.0), zd_in, zd_out)
        y = lp * sd / np.where(zh > 0, zh, 1.0)
        z0 = (b1 * y ** 2 + c1 * y + a1) * z0_mac
    zd = np.where(built, zd, params.zd_open)
    z0 = np.where(built, z0, params.z0_open)
    return zd, z0


# ----------------------------------------------------------------------------- per tile
# a wall counts towards λf once it drifts across the wind by _DRIFT[0] cells over the stretch its
# line was fitted to, in full from _DRIFT[1]: the raster places a ragged wall to about a quarter
# of a cell, and max(0, ·) of a direction that uncertain makes frontal area out of walls that run
# along the wind
_DRIFT = (0.5, 1.0)
def _cell_sum(values: np.ndarray, rows: np.ndarray, cols: np.ndarray, m: int) -> np.ndarray:
    """Sum of ``values`` (..., N) into the (m, m) cells (rows, cols) → (..., m, m)."""
    flat = rows * m + cols
    if values.ndim == 1:
        return np.bincount(flat, weights=values, minlength=m * m).reshape(m, m)
    return np.stack([np.bincount(flat, weights=v, minlength=m * m) for v in values]).reshape(
        values.shape[0], m, m)


def tile_morphology(building_height: np.ndarray, veg_height: np.ndarray | None, cell: float,
                    params: MorphologyParams, buffer_cells: int, wall_offset: np.ndarray | None = None
                    ) -> dict[str, np.ndarray]:
    """Morphology layers of the tile proper of buffered base-cell rasters.

    ``building_height``: height above ground (m) of building pixels, 0 elsewhere, NaN for no
    data (NaN counts as open ground in every statistic, is reported in
    ``nodata_fraction``, and no wall is drawn against it). ``veg_height``: vegetation
    height above ground (m), 0 or NaN where there is none (or None). Both have shape
    (n + 2b, n + 2b) with b = ``buffer_cells``; the tile proper [b:b+n, b:b+n] must hold
    whole morphology cells and b must be at least :func:`buffer_cells_needed`.
    ``wall_offset`` (same shape, optional): signed distance (m, positive on the building
    side, NaN where unknown) from each pixel centre to the boundary between the building
    points and the others, which places walls to a fraction of a cell
    (:func:`workers.buildings.object_rasters` gives it).
    Returns the layers listed in the module docstring, north-up, on the tile's morphology grid.
    """
    h = np.asarray(building_height, dtype=np.float64)
    if h.ndim != 2 or h.shape[0] != h.shape[1]:
        raise ValueError(f"building_height must be a square 2-D raster, not shape {h.shape}")
    if wall_offset is not None and np.shape(wall_offset) != h.shape:
        raise ValueError(f"wall_offset has shape {np.shape(wall_offset)}, building_height {h.shape}")
    b = int(buffer_cells)
    n = h.shape[0] - 2 * b
    need = buffer_cells_needed(params, cell)
    if b < need:
        raise OptionError("buffer", f"the morphology stage needs a buffer of at least {need} cells "
                                    f"({need * cell} m), got {b}")
    k = params.cell / cell
    if abs(k - round(k)) > 1e-9 * max(1.0, k) or round(k) < 1:
        raise OptionError("morphology.cell", f"the morphology cell ({params.cell} m) must be a whole multiple "
                                             f"of the base cell ({cell} m)")
    k = int(round(k))
    if n <= 0 or n % k:
        raise OptionError("morphology.cell", f"the tile ({n} cells of {cell} m) must be a whole multiple of the "
                                             f"morphology cell ({params.cell} m)")
    m = n // k
    theta = directions(params)
    wv = wind_vectors(theta)  # (ndir, 2)
    area = params.cell ** 2
    px_area = cell * cell
    ts = (slice(b, b + n), slice(b, b + n))

    nodata = np.isnan(h)
    hz = np.where(nodata, 0.0, h)
    bld = hz > 0

    # ---- plan area and height statistics (tile proper, per morphology cell)
    t_h = hz[ts].reshape(m, k, m, k)
    t_b = bld[ts].reshape(m, k, m, k)
    cnt = t_b.sum(axis=(1, 3)).astype(np.float64)
    lambda_p = cnt / (k * k)
    with np.errstate(divide="ignore", invalid="ignore"):
        zh_mean = np.where(cnt > 0, (t_h * t_b).sum(axis=(1, 3)) / cnt, 0.0)
        dev = np.where(t_b, t_h - zh_mean[:, None, :, None], 0.0)
        zh_std = np.where(cnt > 0, np.sqrt((dev * dev).sum(axis=(1, 3)) / np.where(cnt > 0, cnt, 1.0)), 0.0)
    zh_max = np.where(cnt > 0, np.where(t_b, t_h, 0.0).max(axis=(1, 3)), 0.0)
    nodata_fraction = nodata[ts].reshape(m, k, m, k).sum(axis=(1, 3)) / (k * k)

    # ---- vegetation
    if veg_height is None:
        veg_fraction = np.zeros((m, m))
        veg_mean = np.zeros((m, m))
    else:
        v = np.asarray(veg_height, dtype=np.float64)
        if v.shape != h.shape:
            raise ValueError(f"veg_height has shape {v.shape}, building_height {h.shape}")
        tv = v[ts].reshape(m, k, m, k)
        isv = np.isfinite(tv) & (tv > 0)
        vc = isv.sum(axis=(1, 3)).astype(np.float64)
        veg_fraction = vc / (k * k)
        with np.errstate(divide="ignore", invalid="ignore"):
            veg_mean = np.where(vc > 0, np.where(isv, tv, 0.0).sum(axis=(1, 3)) / np.where(vc > 0, vc, 1.0), 0.0)

    # ---- walls: each piece's fitted length projected normal to the wind, once the wall drifts
    # across the wind by more than the raster resolves over the stretch it was fitted to
    wl, wdh, gx_, gy_, flen, wr, wc = wall_pieces(h, params.wall_step, b, n, fit_cells(params, cell),
                                                  params.corner_span, params.corner_angle, wall_offset)
    gw = wv[:, 0:1] * gx_[None, :] + wv[:, 1:2] * gy_[None, :]  # (ndir, P): fitted normal · ŵ
    resolved = np.clip((gw * flen[None, :] - _DRIFT[0]) / (_DRIFT[1] - _DRIFT[0]), 0.0, 1.0)
    fr = (wl * wdh * cell)[None, :] * gw * resolved
    crow, ccol = (wr - b) // k, (wc - b) // k
    frontal = _cell_sum(fr, crow, ccol, m) if len(wl) else np.zeros((len(theta), m, m))
    wall_total = _cell_sum(wdh * wl * cell, crow, ccol, m) if len(wl) else np.zeros((m, m))

    # ---- roof slopes: plane fits over the 3 x 3 pixels of the same roof, where steep enough
    gx, gy = roof_gradient(hz, bld, params.wall_step, b, n, cell)
    sr, sc = np.nonzero((gx * gx + gy * gy >= params.roof_min_slope ** 2) & ((gx != 0) | (gy != 0)))
    if len(sr):
        # ∂h/∂s along the downwind direction −ŵ: rises facing the wind are positive
        slope = np.maximum(0.0, -(wv[:, 0:1] * gx[sr, sc][None, :] + wv[:, 1:2] * gy[sr, sc][None, :])) * px_area
        frontal = frontal + _cell_sum(slope, sr // k, sc // k, m)

    lambda_f = frontal / area
    lambda_f_mean = lambda_f.mean(axis=0)
    zd_mac, z0_mac = macdonald(lambda_p, lambda_f_mean, zh_mean, params)
    zd_kan, z0_kan = kanda(lambda_p, lambda_f_mean, zh_mean, zh_max, zh_std, params)
    _, z0_mac_dir = macdonald(lambda_p[None], lambda_f, zh_mean[None], params)
    _, z0_kan_dir = kanda(lambda_p[None], lambda_f, zh_mean[None], zh_max[None], zh_std[None], params)
    return {
        "lambda_p": lambda_p,
        "lambda_f": lambda_f,
        "lambda_f_mean": lambda_f_mean,
        "zh_mean": zh_mean,
        "zh_max": zh_max,
        "zh_std": zh_std,
        "wall_area_index": wall_total / area,
        "veg_fraction": veg_fraction,
        "veg_height_mean": veg_mean,
        "zd_macdonald": zd_mac,
        "z0_macdonald": z0_mac,
        "zd_kanda": zd_kan,
        "z0_kanda": z0_kan,
        "z0_macdonald_dir": z0_mac_dir,
        "z0_kanda_dir": z0_kan_dir,
        "nodata_fraction": nodata_fraction,
    }
