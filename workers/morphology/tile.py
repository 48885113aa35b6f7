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
How λf is measured: :func:`tile_morphology`.
"""
from __future__ import annotations

import numpy as np
from pointmill.catalog.errors import OptionError

from ..walls import roof_gradient, wall_pieces
from .params import (
    MorphologyParams,
    buffer_cells_needed,
    directions,
    fit_cells,
    wind_vectors,
)
from .roughness import kanda, macdonald

__all__ = ["tile_morphology"]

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

    *Frontal area.* λf(θ) is the area of the building walls facing the wind, projected on a plane normal to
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
