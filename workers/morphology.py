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

*Walls* are the pixel edges between a building pixel and a non-building pixel, or between
two building pixels whose heights differ by at least ``wall_step``. A rasterised oblique
wall is a staircase whose edge normals alternate between two grid axes, so that taking
max(0, ·) edge by edge counts the teeth of a wall parallel to the wind (2× too much for a
45°-rotated square with a 45° wind), and the staircase cuts the corners off. So:

1. each edge gets the normal n̂ of the true wall it lies on, from a local line fit through
   the midpoints of the wall edges within ``wall_fit_radius`` cells (weighted by how much
   their height ranges overlap), taken in the disc or one of eight half-discs through the
   edge, whichever is straight and holds the most wall, so that a fit never reaches round
   a corner; then averaged with the neighbouring fits of the same wall (:func:`wall_normals`);
2. where two fitted walls meet at a corner, the stretch between the staircase's turning
   vertex and the intersection of the two fitted lines is added to each wall (the tip the
   rasterisation cut off, :func:`wall_pieces`);
3. a wall facing the wind contributes Δh·c·(nₑ·ŵ) per edge (ŵ: unit vector to where the
   wind comes from, nₑ the edge's own normal, c the cell): summed over a staircase this is
   exactly Δh·(chord × normal)·ŵ whatever small error the fit has, and the fit only
   decides whether the wall faces the wind. Only for a wall within 6° of the wind whose
   teeth face both ways (the wind between the wall and the nearest grid axis) does the
   estimate move to the fitted Δh·c·(nₑ·n̂)·(n̂·ŵ), which lets the teeth cancel.

*Roof slopes* add the positive part of the downwind derivative of h inside buildings
(between pixels whose height differs by less than ``wall_step``), from centred differences.

Each edge belongs to the cell of its higher pixel and each roof pixel to its own cell, so
a wall on a cell (or tile) boundary is counted exactly once. Every step is local (the
fits look ``wall_fit_radius`` cells around an edge, corners 2 cells more): the buffer
provides the neighbours of the edges near the tile's border, and a tile computed on its
own equals the same area computed as part of a larger one.

The wall area index uses the same pieces: Σ Δh·c·(nₑ·n̂) / A plus the corner tips (the
true wall length, not the staircase's, and scaled by the pixel size).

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
    wall_fit_radius: float = Field(5.0, ge=2, le=10, description="radius (base cells) of the local line fit that "
                                                                  "recovers the true direction of rasterised walls")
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

        ``feature_radius`` m for covariance features, taken at one point per 1 m cell
        (up to √2 m away), then ``vote_radius`` m for the vote and twice
        ``opening_radius`` for the opening, each on a 0.5 m grid (0.5 m of
        discretisation each).
        """
        return self.feature_radius + math.sqrt(2.0) + self.vote_radius + 2 * self.opening_radius + 1.0

    def neighbourhood(self, cell: float = 1.0) -> float:
        """Buffer (m) the stage needs around a tile, for a base raster cell of ``cell`` m.

        The layers of a tile look :func:`buffer_cells_needed` base cells beyond it (a wall
        edge's normal depends on the fits of the edges within ``wall_fit_radius`` cells,
        each of which looks as far again, and corners and roof slopes look 3 cells more),
        and the classes of the points there look :meth:`classify_radius` m further.
        Pass the job's base cell: the default (1 m) is the job default.
        """
        return buffer_cells_needed(self) * cell + self.classify_radius()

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


def buffer_cells_needed(params: MorphologyParams) -> int:
    """Base cells of buffer :func:`tile_morphology` needs around the tile."""
    return 2 * int(math.ceil(params.wall_fit_radius)) + 3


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


# ----------------------------------------------------------------------------- walls
_NUM_WIN = 9  # candidate windows of the line fit: the disc, then 8 half-discs (inward normals every 45°)
_Q = 64.0  # neighbour weights are multiples of 1/_Q: equal windows tie exactly
_STRAIGHT = 0.08  # cells²: a window whose edges lie this close (mean square) to a line is one straight wall
_MIN_SPREAD = 0.2  # cells²: a window must spread along its line at least this much (variance)
_MIN_SHARE = 0.3  # a half-disc must hold this share of the disc's weight
_SAME_WALL_COS = math.cos(math.radians(15.0))  # pass 2 averages fitted normals within 15° of the edge's
# frontal area of a wall nearly parallel to the wind whose staircase teeth face both ways: blend from the
# fitted normal's estimate (below 2°) to the signed edge sum (above 6°), see tile_morphology
_GRAZING = (math.sin(math.radians(2.0)), math.sin(math.radians(6.0)))


def _stencil(radius: float):
    """Offsets (dq, dE) on the doubled grid between wall edges within ``radius`` cells, sorted
    by distance then position (a fixed summation order), with their (dx, dy) in cells."""
    r2 = int(math.floor(2 * radius))
    dq, de = np.meshgrid(np.arange(-r2, r2 + 1), np.arange(-r2, r2 + 1), indexing="ij")
    keep = ((dq + de) % 2 == 0) & (dq * dq + de * de <= (2 * radius) ** 2 + 1e-9)
    dq, de = dq[keep].astype(np.int64), de[keep].astype(np.int64)
    order = np.lexsort((de, dq, dq * dq + de * de))
    dq, de = dq[order], de[order]
    return dq, de, de / 2.0, -dq / 2.0


def _window_masks(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """(K, S) membership of each stencil offset in the K candidate windows."""
    m = np.ones((_NUM_WIN, len(dx)), np.bool_)
    for k in range(1, _NUM_WIN):
        a = (k - 1) * 2 * math.pi / (_NUM_WIN - 1)
        m[k] = dx * round(math.cos(a), 12) + dy * round(math.sin(a), 12) >= -1e-9
    return m


@numba.njit(cache=True, nogil=True)
def _weight(i, j, nx, ny, lo, hi):
    """Weight of edge j in edge i's fit: 0 if its normal is opposite, else the share of i's
    height range that j's covers (in steps of 1/_Q)."""
    if nx[i] * nx[j] + ny[i] * ny[j] < 0:
        return 0.0
    ov = min(hi[i], hi[j]) - max(lo[i], lo[j])
    span = hi[i] - lo[i]
    if ov <= 0 or span <= 0:
        return 0.0
    r = ov / span
    if r > 1.0:
        r = 1.0
    return math.floor(r * 64.0) / 64.0


@numba.njit(cache=True, nogil=True)
def _fit_lines(ids, pad, q, e, nx, ny, lo, hi, todo, dq, de, dx, dy, masks, straight, min_spread, min_share,
               out_nx, out_ny, out_cx, out_cy):
    """Pass 1: corner-preserving line fit for the edges ``todo`` (see :func:`wall_normals`)."""
    K = masks.shape[0]
    S = dq.shape[0]
    mom = np.zeros((K, 6))
    for t in range(todo.shape[0]):
        i = todo[t]
        mom[:, :] = 0.0
        qi = q[i] + pad
        ei = e[i] + pad
        for s in range(S):
            j = ids[qi + dq[s], ei + de[s]]
            if j < 0:
                continue
            w = _weight(i, j, nx, ny, lo, hi)
            if w == 0.0:
                continue
            x = dx[s]
            y = dy[s]
            for k in range(K):
                if masks[k, s]:
                    mom[k, 0] += w
                    mom[k, 1] += w * x
                    mom[k, 2] += w * y
                    mom[k, 3] += w * x * x
                    mom[k, 4] += w * x * y
                    mom[k, 5] += w * y * y
        best = -1
        best_straight = False
        best_s = 0.0
        best_l2 = 0.0
        s_disc = mom[0, 0]
        for k in range(K):
            sw = mom[k, 0]
            if sw <= 0 or sw < min_share * s_disc:
                continue
            mx = mom[k, 1] / sw
            my = mom[k, 2] / sw
            a = mom[k, 3] / sw - mx * mx
            c = mom[k, 5] / sw - my * my
            b = mom[k, 4] / sw - mx * my
            half = 0.5 * (a - c)
            root = math.sqrt(half * half + b * b)
            l1 = 0.5 * (a + c) + root
            l2 = 0.5 * (a + c) - root
            if not (l1 > min_spread):
                continue
            st = l2 <= straight
            # the straight window holding the most wall; failing that, the straightest
            if best < 0 or (st and not best_straight) or \
                    (st and best_straight and (sw > best_s or (sw == best_s and l2 < best_l2))) or \
                    (not st and not best_straight and l2 < best_l2):
                best, best_straight, best_s, best_l2 = k, st, sw, l2
        if best < 0:
            out_nx[i] = nx[i]
            out_ny[i] = ny[i]
            out_cx[i] = 0.0
            out_cy[i] = 0.0
            continue
        sw = mom[best, 0]
        mx = mom[best, 1] / sw
        my = mom[best, 2] / sw
        a = mom[best, 3] / sw - mx * mx
        c = mom[best, 5] / sw - my * my
        b = mom[best, 4] / sw - mx * my
        major = 0.5 * math.atan2(2.0 * b, a - c)
        fx = -math.sin(major)
        fy = math.cos(major)
        if fx * nx[i] + fy * ny[i] < 0:
            fx = -fx
            fy = -fy
        out_nx[i] = fx
        out_ny[i] = fy
        out_cx[i] = mx
        out_cy[i] = my


@numba.njit(cache=True, nogil=True)
def _smooth_normals(ids, pad, q, e, nx, ny, lo, hi, sel, dq, de, p1x, p1y, same_cos, out_x, out_y, out_c):
    """Pass 2: mean of the pass-1 normals of the same wall (within ``same_cos``) around each edge."""
    S = dq.shape[0]
    for t in range(sel.shape[0]):
        i = sel[t]
        qi = q[i] + pad
        ei = e[i] + pad
        sx = 0.0
        sy = 0.0
        for s in range(S):
            j = ids[qi + dq[s], ei + de[s]]
            if j < 0:
                continue
            if p1x[j] * p1x[i] + p1y[j] * p1y[i] < same_cos:
                continue
            w = _weight(i, j, nx, ny, lo, hi)
            sx += w * p1x[j]
            sy += w * p1y[j]
        nrm = math.sqrt(sx * sx + sy * sy)
        if nrm > 0:
            fx = sx / nrm
            fy = sy / nrm
        else:
            fx = p1x[i]
            fy = p1y[i]
        if fx * nx[i] + fy * ny[i] <= 0:
            # the wall the edge was fitted to cannot hold it (its normal faces away from the
            # edge's): a corner edge claimed by the wrong wall; it stands for itself
            fx = nx[i]
            fy = ny[i]
            out_c[t] = False
        else:
            out_c[t] = True
        out_x[t] = fx
        out_y[t] = fy


@numba.njit(cache=True, nogil=True)
def _mark_neighbours(ids, pad, q, e, sel, dq, de, need):
    for t in range(sel.shape[0]):
        i = sel[t]
        need[i] = True
        for s in range(dq.shape[0]):
            j = ids[q[i] + pad + dq[s], e[i] + pad + de[s]]
            if j >= 0:
                need[j] = True


def wall_edges(h: np.ndarray, wall_step: float):
    """Wall edges of a height raster (building height, 0 = no building, NaN = no data).

    An edge separates a building pixel from a non-building one, or two building pixels
    whose heights differ by at least ``wall_step``; edges touching a no-data pixel are left
    out. Returns a dict of 1-D arrays: ``q``, ``e`` (doubled-grid position: row 2r+1 /
    col 2c+2 for the edge east of pixel (r, c), row 2r+2 / col 2c+1 for the edge south of
    it), ``nx``, ``ny`` (outward normal of the higher side, east/north), ``lo``, ``hi``
    (heights on both sides), ``orow``, ``ocol`` (the higher pixel, which owns the edge).
    """
    nodata = np.isnan(h)
    hz = np.where(nodata, 0.0, h)
    bld = hz > 0
    out = {k: [] for k in ("q", "e", "nx", "ny", "lo", "hi", "orow", "ocol")}
    for axis in (1, 0):
        if axis == 1:  # pixel (r, c) and its east neighbour (r, c+1)
            a, b = hz[:, :-1], hz[:, 1:]
            ok = ~(nodata[:, :-1] | nodata[:, 1:])
            ba, bb = bld[:, :-1], bld[:, 1:]
        else:  # pixel (r, c) and its south neighbour (r+1, c)
            a, b = hz[:-1, :], hz[1:, :]
            ok = ~(nodata[:-1, :] | nodata[1:, :])
            ba, bb = bld[:-1, :], bld[1:, :]
        is_wall = ok & ((ba != bb) | (ba & bb & (np.abs(a - b) >= wall_step)))
        r, c = np.nonzero(is_wall)
        av, bv = a[r, c], b[r, c]
        first_hi = av > bv
        if axis == 1:
            out["q"].append(2 * r + 1)
            out["e"].append(2 * c + 2)
            out["nx"].append(np.where(first_hi, 1.0, -1.0))
            out["ny"].append(np.zeros(len(r)))
            out["orow"].append(r)
            out["ocol"].append(np.where(first_hi, c, c + 1))
        else:
            out["q"].append(2 * r + 2)
            out["e"].append(2 * c + 1)
            out["nx"].append(np.zeros(len(r)))
            out["ny"].append(np.where(first_hi, -1.0, 1.0))
            out["orow"].append(np.where(first_hi, r, r + 1))
            out["ocol"].append(c)
        out["lo"].append(np.minimum(av, bv))
        out["hi"].append(np.maximum(av, bv))
    return {k: np.concatenate(v) for k, v in out.items()}


def wall_normals(edges: dict, shape: tuple[int, int], radius: float, select: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """True wall normal (east, north) of the selected edges, by a corner-preserving local line fit.

    Pass 1, for every edge within ``radius`` of a selected one: the midpoints of the wall
    edges within ``radius`` cells whose outward normal is not opposite and whose height
    range overlaps its own (weighted by the overlap) are fitted with a line in 9 windows:
    the disc and the 8 half-discs through the edge. Among the windows holding at least
    30 % of the disc's weight whose points lie within ``_STRAIGHT`` of their line (minor
    eigenvalue of the weighted covariance), the one holding the most wall wins (so a window
    never reaches round a corner when a straight one exists); if none is straight, the
    straightest. Pass 2, for the selected edges: the mean of the pass-1 normals within
    ``radius`` that are within 15° of the edge's own (the same wall, seen from its
    neighbours), which averages out the staircase's quasi-periodic wobble.

    Returns (nx, ny, cx, cy) for ``select`` (default: all edges): the normal, oriented like
    the edge's own, and the offset (cells, east/north) from the edge's midpoint to the
    centroid of its pass-1 window (a point of its fitted line). Sums run in a fixed order
    over a fixed stencil: the result for an edge depends only on the edges around it.
    """
    q, e = edges["q"].astype(np.int64), edges["e"].astype(np.int64)
    n_all = len(q)
    sel = np.arange(n_all, dtype=np.int64) if select is None else np.asarray(select, dtype=np.int64)
    if len(sel) == 0:
        z = np.empty(0)
        return z, z.copy(), z.copy(), z.copy()
    dq, de, dx, dy = _stencil(radius)
    pad = int(math.floor(2 * radius)) + 1
    ids = np.full((2 * shape[0] + 1 + 2 * pad, 2 * shape[1] + 1 + 2 * pad), -1, dtype=np.int64)
    ids[q + pad, e + pad] = np.arange(n_all)
    nx, ny = edges["nx"].astype(np.float64), edges["ny"].astype(np.float64)
    lo, hi = edges["lo"].astype(np.float64), edges["hi"].astype(np.float64)
    need = np.zeros(n_all, np.bool_)
    _mark_neighbours(ids, pad, q, e, sel, dq, de, need)
    todo = np.nonzero(need)[0].astype(np.int64)
    p1x, p1y, p1cx, p1cy = np.zeros(n_all), np.zeros(n_all), np.zeros(n_all), np.zeros(n_all)
    _fit_lines(ids, pad, q, e, nx, ny, lo, hi, todo, dq, de, dx, dy, _window_masks(dx, dy), _STRAIGHT,
               _MIN_SPREAD, _MIN_SHARE, p1x, p1y, p1cx, p1cy)
    out_x, out_y, fitted = np.empty(len(sel)), np.empty(len(sel)), np.empty(len(sel), np.bool_)
    _smooth_normals(ids, pad, q, e, nx, ny, lo, hi, sel, dq, de, p1x, p1y, _SAME_WALL_COS, out_x, out_y, fitted)
    return out_x, out_y, np.where(fitted, p1cx[sel], 0.0), np.where(fitted, p1cy[sel], 0.0)


_CORNER_MIN_SIN = math.sin(math.radians(20.0))  # walls meeting at a smaller angle are not a corner
_CORNER_MAX_DIST = 2.0  # cells: a corner further than this from the pixel vertex is not trusted


def wall_pieces(h: np.ndarray, params: MorphologyParams, b: int, n: int):
    """Wall pieces owned by the tile proper [b:b+n, b:b+n] of a buffered height raster.

    Returns arrays (L, Δh, fx, fy, gx, gy, owner row, owner col): L is the piece's share of
    the true wall length (cells), Δh its height (m), g the fitted wall normal n̂ and f its
    *signed* frontal vector. There is one piece per wall edge (f = nₑ, L = nₑ·n̂) and, at
    every corner between two fitted walls, one piece per wall for the stretch between the
    staircase's turning vertex V and the corner X where the two fitted lines meet (the tip
    that rasterisation cuts off; negative when the staircase overshoots): L = (V − X)·t̂
    with t̂ the wall's direction into its edges, and f = L·n̂ + ((X − V)·n̂)·t̂, so that the
    signed pieces of a wall add up to the rotated chord X₀X₁ of the true wall. The frontal
    area of a piece for a wind from ŵ is Δh·c·(f·ŵ) where the wall clearly faces the wind
    (n̂·ŵ ≥ sin 10°: exact whatever the fit's small errors, since Σ nₑ over a staircase is
    its chord rotated), Δh·c·L·(n̂·ŵ) where it is nearly parallel to it (there the teeth of
    the staircase must cancel), and 0 where it faces away; its wall area is Δh·c·L. A piece
    belongs to the cell of its edge's higher pixel.
    """
    edges = wall_edges(h, params.wall_step)
    orow, ocol = edges["orow"], edges["ocol"]
    mine = (orow >= b) & (orow < b + n) & (ocol >= b) & (ocol < b + n)
    near = (orow >= b - 1) & (orow <= b + n) & (ocol >= b - 1) & (ocol <= b + n)
    sel = np.nonzero(near)[0]
    nx, ny, cx, cy = wall_normals(edges, h.shape, params.wall_fit_radius, sel)
    dh_all = edges["hi"] - edges["lo"]
    own = mine[sel]
    ex, ey = edges["nx"][sel], edges["ny"][sel]
    proj = nx * ex + ny * ey
    pieces = [(proj[own], dh_all[sel][own], ex[own], ey[own], nx[own], ny[own], orow[sel][own], ocol[sel][own])]

    # corners: pixel vertices shared by exactly two wall edges of the same height range
    q, e = edges["q"], edges["e"]
    vert = edges["ny"] == 0  # edge east of a pixel: runs north-south, vertices at (q ± 1, e)
    vq = np.concatenate([np.where(vert, q - 1, q), np.where(vert, q + 1, q)])
    ve = np.concatenate([np.where(vert, e, e - 1), np.where(vert, e, e + 1)])
    vid = np.concatenate([np.arange(len(q)), np.arange(len(q))])
    key = vq * (2 * h.shape[1] + 3) + ve
    order = np.argsort(key, kind="stable")
    key, vid, vq, ve = key[order], vid[order], vq[order], ve[order]
    start = np.ones(len(key), bool)
    start[1:] = key[1:] != key[:-1]
    first = np.nonzero(start)[0]
    count = np.diff(np.append(first, len(key)))
    two = first[count == 2]
    i1, i2 = vid[two], vid[two + 1]
    Vq, Ve = vq[two], ve[two]
    pos = -np.ones(len(q), dtype=np.int64)
    pos[sel] = np.arange(len(sel))
    p1, p2 = pos[i1], pos[i2]
    ok = (p1 >= 0) & (p2 >= 0) & (mine[i1] | mine[i2])
    lo1, hi1, lo2, hi2 = edges["lo"][i1], edges["hi"][i1], edges["lo"][i2], edges["hi"][i2]
    ovl = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
    ok &= ovl >= 0.5 * np.maximum(hi1 - lo1, hi2 - lo2)
    i1, i2, p1, p2, Vq, Ve = i1[ok], i2[ok], p1[ok], p2[ok], Vq[ok], Ve[ok]
    if len(i1):
        # positions in cells, east/north, relative to the vertex V
        n1 = np.column_stack([nx[p1], ny[p1]])
        n2 = np.column_stack([nx[p2], ny[p2]])
        m1 = np.column_stack([(e[i1] - Ve) / 2.0 + cx[p1], -(q[i1] - Vq) / 2.0 + cy[p1]])
        m2 = np.column_stack([(e[i2] - Ve) / 2.0 + cx[p2], -(q[i2] - Vq) / 2.0 + cy[p2]])
        det = n1[:, 0] * n2[:, 1] - n1[:, 1] * n2[:, 0]
        r1 = (n1 * m1).sum(1)
        r2 = (n2 * m2).sum(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            X = np.column_stack([(r1 * n2[:, 1] - r2 * n1[:, 1]) / det, (n1[:, 0] * r2 - n2[:, 0] * r1) / det])
        good = (np.abs(det) >= _CORNER_MIN_SIN) & np.all(np.isfinite(X), axis=1)
        X = np.where(good[:, None], X, 0.0)
        good &= (X * X).sum(1) <= _CORNER_MAX_DIST ** 2
        for ii, pp, nn, other in ((i1, p1, n1, good), (i2, p2, n2, good)):
            t = np.column_stack([-nn[:, 1], nn[:, 0]])  # wall tangent
            mid = np.column_stack([(e[ii] - Ve) / 2.0, -(q[ii] - Vq) / 2.0])  # edge midpoint − V
            body = np.sign((t * mid).sum(1))[:, None] * t  # along the wall, towards the edge
            a = -(X * body).sum(1)  # (V − X)·body: length of wall between V and the corner
            o = (X * nn).sum(1)  # (X − V)·n̂: offset of the vertex from the fitted line
            fsx = a * nn[:, 0] + o * body[:, 0]
            fsy = a * nn[:, 1] + o * body[:, 1]
            use = other & mine[ii] & (body != 0).any(axis=1)
            pieces.append((a[use], dh_all[ii][use], fsx[use], fsy[use], nn[use, 0], nn[use, 1],
                           orow[ii][use], ocol[ii][use]))
    return tuple(np.concatenate([p[i] for p in pieces]) for i in range(8))


# ----------------------------------------------------------------------------- per tile
def _cell_sum(values: np.ndarray, rows: np.ndarray, cols: np.ndarray, m: int) -> np.ndarray:
    """Sum of ``values`` (..., N) into the (m, m) cells (rows, cols) → (..., m, m)."""
    flat = rows * m + cols
    if values.ndim == 1:
        return np.bincount(flat, weights=values, minlength=m * m).reshape(m, m)
    return np.stack([np.bincount(flat, weights=v, minlength=m * m) for v in values]).reshape(
        values.shape[0], m, m)


def tile_morphology(building_height: np.ndarray, veg_height: np.ndarray | None, cell: float,
                    params: MorphologyParams, buffer_cells: int) -> dict[str, np.ndarray]:
    """Morphology layers of the tile proper of buffered base-cell rasters.

    ``building_height``: height above ground (m) of building pixels, 0 elsewhere, NaN for no
    data (NaN counts as open ground in every statistic, is reported in
    ``nodata_fraction``, and no wall is drawn against it). ``veg_height``: vegetation
    height above ground (m), 0 or NaN where there is none (or None). Both have shape
    (n + 2b, n + 2b) with b = ``buffer_cells``; the tile proper [b:b+n, b:b+n] must hold
    whole morphology cells and b must be at least :func:`buffer_cells_needed`.
    Returns the layers listed in the module docstring, north-up, on the tile's morphology grid.
    """
    h = np.asarray(building_height, dtype=np.float64)
    if h.ndim != 2 or h.shape[0] != h.shape[1]:
        raise ValueError(f"building_height must be a square 2-D raster, not shape {h.shape}")
    b = int(buffer_cells)
    n = h.shape[0] - 2 * b
    need = buffer_cells_needed(params)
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

    # ---- walls
    wl, wdh, fx, fy, gx_, gy_, wr, wc = wall_pieces(h, params, b, n)
    gw = wv[:, 0:1] * gx_[None, :] + wv[:, 1:2] * gy_[None, :]  # (ndir, P): fitted normal · ŵ
    fw = wv[:, 0:1] * fx[None, :] + wv[:, 1:2] * fy[None, :]
    # walls facing the wind: the signed edge sum (exact whatever the fit's error), except
    # for walls nearly parallel to it whose staircase teeth face both ways: the fitted
    # normal's (continuous, ≈ 0), so that the teeth cancel instead of being counted
    # (the teeth only conflict when the wind lies between the wall and the nearest grid axis)
    conflict = (wv[:, 0:1] * gx_[None, :]) * (wv[:, 1:2] * gy_[None, :]) < 0
    alpha = np.where(conflict, np.clip((gw - _GRAZING[0]) / (_GRAZING[1] - _GRAZING[0]), 0.0, 1.0), 1.0)
    fr = np.where(gw > 0, alpha * fw + (1.0 - alpha) * wl[None, :] * gw, 0.0) * (wdh * cell)[None, :]
    crow, ccol = (wr - b) // k, (wc - b) // k
    frontal = _cell_sum(fr, crow, ccol, m) if len(wl) else np.zeros((len(theta), m, m))
    wall_total = _cell_sum(wdh * wl * cell, crow, ccol, m) if len(wl) else np.zeros((m, m))

    # ---- roof slopes: centred differences between building pixels not separated by a wall
    dxs = hz[:, 1:] - hz[:, :-1]  # east minus west, between (r, c) and (r, c+1)
    smooth_x = bld[:, 1:] & bld[:, :-1] & (np.abs(dxs) < params.wall_step) & ~(nodata[:, 1:] | nodata[:, :-1])
    dxs = np.where(smooth_x, dxs, 0.0)
    dys = hz[:-1, :] - hz[1:, :]  # north minus south, between (r, c) and (r+1, c)
    smooth_y = bld[1:, :] & bld[:-1, :] & (np.abs(dys) < params.wall_step) & ~(nodata[1:, :] | nodata[:-1, :])
    dys = np.where(smooth_y, dys, 0.0)
    rr = slice(b, b + n)
    gx = 0.5 * (dxs[rr, b - 1:b + n - 1] + dxs[rr, b:b + n]) / cell  # ∂h/∂east at tile pixels
    gy = 0.5 * (dys[b - 1:b + n - 1, rr] + dys[b:b + n, rr]) / cell  # ∂h/∂north
    gx = np.where(t_b.reshape(n, n), gx, 0.0)
    gy = np.where(t_b.reshape(n, n), gy, 0.0)
    sr, sc = np.nonzero((gx != 0) | (gy != 0))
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
