"""The morphology stage of the pipeline: classify objects, rasterise them, compute layers.

Glue between :mod:`workers.pipeline` and :mod:`workers.buildings` /
:mod:`workers.morphology`: given a chunk whose ground and noise are classified and its
buffered DSM/DTM, it

1. computes each point's height above the DTM (bilinear in the buffered DTM);
2. classifies points at least ``height_threshold`` above it as building (6) or
   vegetation (3/4/5), trusting the files' classes when ``use_classes``;
3. rasterises building and vegetation heights at the base cell;
4. computes the morphology layers of the tile on the coarse morphology grid.

Layers on the morphology grid are returned under ``"morph:<name>"`` (already the tile's
cells); ``building_height``, ``building_mask`` and ``vegetation_mask`` are buffered
base-grid rasters that the pipeline crops like the DSM.
"""
from __future__ import annotations

import numpy as np

from pointmill.catalog.grid import MosaicLayout

from . import raster
from .chunk import PointChunk
from .writer import ArraySpec, GridSpec

# layers on the morphology grid (2-D unless listed in PER_DIRECTION)
MORPH_LAYERS = {
    "lambda_p": "plan area index: building plan area / cell area",
    "lambda_f": "frontal area index per wind direction (meteorological: from, clockwise from north)",
    "lambda_f_mean": "frontal area index averaged over the directions (UMEP's isotropic fai)",
    "zh_mean": "area-weighted mean building height (m)",
    "zh_max": "maximum building height (m)",
    "zh_std": "area-weighted standard deviation of building height (m)",
    "wall_area_index": "wall area / cell area",
    "veg_fraction": "vegetation cover fraction",
    "veg_height_mean": "mean vegetation height (m)",
    "zd_macdonald": "displacement height, Macdonald et al. 1998 (m)",
    "z0_macdonald": "roughness length, Macdonald et al. 1998 (m)",
    "zd_kanda": "displacement height, Kanda et al. 2013 (m)",
    "z0_kanda": "roughness length, Kanda et al. 2013 (m)",
    "z0_macdonald_dir": "roughness length per wind direction, Macdonald et al. 1998 (m)",
    "z0_kanda_dir": "roughness length per wind direction, Kanda et al. 2013 (m)",
    "nodata_fraction": "share of the cell's base pixels without data",
}
PER_DIRECTION = {"lambda_f", "z0_macdonald_dir", "z0_kanda_dir"}
BASE_MASKS = {
    "building_height": ("float32", np.nan, "height above ground of building cells (m), 0 elsewhere"),
    "building_mask": ("uint8", 255, "1 building, 0 not, 255 no data"),
    "vegetation_mask": ("uint8", 255, "1 vegetation, 0 not, 255 no data"),
}


# overview reduction of each layer (workers.overviews): area fractions and indices average,
# heights are weighted by the area they describe, maxima stay maxima
REDUCTIONS = {
    "lambda_p": "mean", "lambda_f": "mean", "lambda_f_mean": "mean",
    "zh_mean": "weighted_mean:lambda_p", "zh_max": "max", "zh_std": "pooled_std:lambda_p:zh_mean",
    "wall_area_index": "mean", "veg_fraction": "mean", "veg_height_mean": "weighted_mean:veg_fraction",
    "nodata_fraction": "mean",
    "building_height": "max", "building_mask": "mode", "vegetation_mask": "mode",
}  # zd_*, z0_*: mean of the children (for display; not recomputed from the coarser λ)


def morphology_arrays(layout: MosaicLayout, params):
    """Array specs, the morphology grid and the attributes of the morphology layers of a mosaic.

    The coarse layers live on their own grid (the mosaic's ``morphology`` group, dims
    (direction,) y, x), the base-grid masks beside the DSM.
    """
    from .morphology.params import attributes, directions

    params.check_grid(layout.grid.tile, layout.grid.cell)
    n = layout.grid.cells_per_tile
    m = int(round(layout.grid.tile / params.cell))
    dirs = directions(params)
    arrays = []
    for name, desc in MORPH_LAYERS.items():
        red = REDUCTIONS.get(name, "mean")
        units = "m" if desc.endswith("(m)") else "1"
        if name in PER_DIRECTION:
            arrays.append(ArraySpec(name, ("direction", "y", "x"), "float32", np.nan, (len(dirs), m, m),
                                    {"long_name": desc, "units": units}, grid="morphology", reduction=red))
        else:
            arrays.append(ArraySpec(name, ("y", "x"), "float32", np.nan, (m, m), {"long_name": desc, "units": units},
                                    grid="morphology", reduction=red))
    for name, (dtype, fill, desc) in BASE_MASKS.items():
        extra = {"flag_values": [0, 1], "flag_meanings": "no yes"} if dtype == "uint8" else {"units": "m"}
        arrays.append(ArraySpec(name, ("y", "x"), dtype, fill, (n, n), {"long_name": desc, **extra},
                                reduction=REDUCTIONS[name]))
    c = params.cell
    xmin, ymin, xmax, ymax = layout.bounds
    morph_attrs = attributes(params)
    grid = GridSpec("morphology", c, m, extra_coords={
        "direction": (dirs, {"units": "degree", "long_name":
                             "wind direction: where the wind comes from, clockwise from north"})},
        attrs={"pointmill:morphology": morph_attrs})
    attrs = {"pointmill:morphology": morph_attrs,
             "pointmill:morphology_transform": [c, 0.0, xmin, 0.0, -c, ymax]}
    return arrays, grid, attrs


def morphology_layers(chunk: PointChunk, layers: dict[str, np.ndarray], ctx) -> dict[str, np.ndarray]:
    """The morphology stage for one processed chunk (see the module docstring).

    The stage needs less buffer than the ground filter gives the chunk: it works on the
    points within :meth:`~workers.morphology.MorphologyParams.neighbourhood` of the tile
    only, on a raster window of :func:`~workers.morphology.buffer_cells_needed` cells
    around it. The classes of points further out are left as they are (they belong to
    other tiles), and the buffered base-grid rasters are NaN / 255 there.
    """
    from .buildings.classify import classify_objects
    from .buildings.rasters import object_rasters
    from .morphology.params import buffer_cells_needed
    from .morphology.tile import tile_morphology

    p = ctx.morphology_params
    win = ctx.window
    bm = min(win.b, buffer_cells_needed(p, win.cell))
    sub_win = raster.RasterWindow(win.tile, win.cell, bm * win.cell)
    reach = bm * win.cell + p.classify_radius()
    x0, y0, x1, y1 = chunk.local_tile_bounds
    near = (chunk.x >= x0 - reach) & (chunk.x < x1 + reach) & (chunk.y >= y0 - reach) & (chunk.y < y1 + reach)
    idx = np.nonzero(near)[0]
    tb = chunk.tile_bounds
    sub = PointChunk(chunk.x[idx], chunk.y[idx], chunk.z[idx], chunk.classification[idx], chunk.return_number[idx],
                     chunk.number_of_returns[idx], chunk.origin,
                     (max(chunk.bounds[0], tb[0] - reach), max(chunk.bounds[1], tb[1] - reach),
                      min(chunk.bounds[2], tb[2] + reach), min(chunk.bounds[3], tb[3] + reach)),
                     chunk.tile_bounds, chunk.crs_wkt)  # the stage needs no extra dimension
    hag = z_above(win, layers["dtm"], sub)
    cls = classify_objects(sub, hag, p)
    chunk.classification[idx] = cls  # written back: the chunk now carries object classes
    bh_s, vh_s, off_s = object_rasters(sub_win, sub.x, sub.y, hag, cls, p, sub.return_number, with_offset=True)
    morph = tile_morphology(bh_s, vh_s, win.cell, p, bm, wall_offset=off_s)
    out = {f"morph:{k}": v.astype(np.float32) for k, v in morph.items() if k in MORPH_LAYERS}
    # a morphology cell with no surface data at all is unknown, not open ground
    empty = _cells_without_data(layers["dsm"][win.tile_slice], int(round(p.cell / win.cell)))
    if empty.any():
        for v in out.values():
            v[..., empty] = np.nan
    # back on the chunk's buffered window, like the other base-grid layers (NaN beyond the stage's reach)
    o = win.b - bm
    m = sub_win.shape[0]
    bh = np.full(win.shape, np.nan)
    vh = np.full(win.shape, np.nan)
    bh[o:o + m, o:o + m] = bh_s
    vh[o:o + m, o:o + m] = vh_s
    out["building_height"] = bh
    out["building_mask"] = np.where(np.isnan(bh), 255, bh > 0).astype(np.uint8)
    out["vegetation_mask"] = np.where(np.isnan(vh), 255, vh > 0).astype(np.uint8)
    return out


def _cells_without_data(dsm_tile: np.ndarray, k: int) -> np.ndarray:
    """(m, m) mask of the morphology cells (k × k base cells each, north-up like the tile)
    in which no base cell has a DSM value."""
    n = dsm_tile.shape[0]
    m = n // k
    return ~np.isfinite(dsm_tile).reshape(m, k, m, k).any(axis=(1, 3))


def z_above(win, dtm: np.ndarray, chunk: PointChunk) -> np.ndarray:
    """Height of each point above the DTM (NaN where the DTM is NaN)."""
    return chunk.z - raster.sample_bilinear(win, dtm, chunk.x, chunk.y)


def empty_morphology_layers(ctx) -> dict[str, np.ndarray]:
    from .morphology.params import directions

    p = ctx.morphology_params
    m = int(round(ctx.layout.grid.tile / p.cell))
    nd = len(directions(p))
    out = {}
    for name in MORPH_LAYERS:
        shape = (nd, m, m) if name in PER_DIRECTION else (m, m)
        out[f"morph:{name}"] = np.full(shape, np.nan, np.float32)
    shape = ctx.window.shape
    out["building_height"] = np.full(shape, np.nan)
    out["building_mask"] = np.full(shape, 255, np.uint8)
    out["vegetation_mask"] = np.full(shape, 255, np.uint8)
    return out
