"""The Zarr mosaic: its layout, its creation, and the tile writes of the chunk tasks.

Layout (one grid per group, each with its own single grid mapping; overview levels below it)::

    city.zarr/                   base grid: dsm dtm chm dtm_filled building_* ; x y spatial_ref
    city.zarr/overviews/1/       the same layers at 2 × the cell, then overviews/2 (4 ×) ...
    city.zarr/morphology/        coarse morphology grid: lambda_p lambda_f(direction, y, x) ... ; x y direction spatial_ref
    city.zarr/morphology/overviews/1/ ...

Every raster array is chunked one tile per Zarr chunk (on every grid and level), so each
chunk task writes exactly one Zarr chunk per base array: writers never overlap and no lock is
needed; writing a tile again overwrites it whole (idempotent), and a tile is written all or
nothing (:meth:`MosaicWriter.write_tile`). A mosaic is a mosaic once its ``pointmill:layout``
is written, last; until then it is a stub (:func:`is_stub`) that a rerun replaces.

The default encoding is **Zarr v2** (zstd), which GDAL ≥ 3.4 (Debian's 3.6, QGIS 3.22), the
GDAL in the rasterio wheels and xarray all read; zarr-python's Zarr v3 needs GDAL ≥ 3.11
(``zarr_format=3`` writes it). Each array carries what each reader needs: ``_ARRAY_DIMENSIONS``
(v2) or ``dimension_names`` (v3) and the Zarr ``fill_value`` (xarray's ``_FillValue``, GDAL's
nodata); GDAL's ``_CRS``; CF ``grid_mapping`` → a ``spatial_ref`` variable with ``crs_wkt`` and
a GDAL ``GeoTransform`` (rioxarray). Groups carry GeoZarr-style ``proj:`` / ``spatial:``
attributes and a ``multiscales`` layout of their levels. The root's ``pointmill:arrays`` and
``pointmill:grids`` say where every layer and level is (:mod:`workers.mosaic` reads them).
"""
from __future__ import annotations

import asyncio
import json
import logging
import uuid

import numpy as np
import zarr

try:  # zarr's own event loop, to batch the writes of a tile (zarr ≥ 3.1.4 has Array.async_array)
    from zarr.core.sync import sync as _zarr_sync
except ImportError:  # pragma: no cover
    _zarr_sync = None

from pointmill.catalog.errors import PointmillError
from pointmill.catalog.grid import MosaicLayout

from .overviews import level_shapes, parse_reduction
from .stages.base import Grid, Layer
from .stages.dtm import DTM_FILLED
from .store import MosaicStore, open_store

log = logging.getLogger(__name__)

ZARR_FORMATS = (2, 3)
DEFAULT_ZARR_FORMAT = 2
GRID_GROUPS = {"base": "", "morphology": "morphology"}
FORMAT_VERSION = 2  # of the pointmill layout (1: flat Zarr v3 group, before overviews)


# what a stage declares of each array it writes (name, dims, dtype, fill, chunk, attributes, grid,
# overview reduction) and of each extra grid: the declarations live with the stages
ArraySpec = Layer
GridSpec = Grid


def _crs_attrs(crs_wkt: str) -> dict:
    from pyproj import CRS

    crs = CRS.from_user_input(crs_wkt)
    wkt2 = crs.to_wkt("WKT2_2019")
    epsg = crs.to_epsg()
    gdal = {"wkt": wkt2}
    if epsg is not None:
        gdal["url"] = f"http://www.opengis.net/def/crs/EPSG/0/{epsg}"
    return {"wkt2": wkt2, "epsg": epsg, "cf": crs.to_cf(), "gdal": gdal}


def mosaic_arrays(layout: MosaicLayout, products, extra: list[ArraySpec] | None = None) -> list[ArraySpec]:
    """The layers of ``products`` as their stages declare them (default options), then ``extra``."""
    from .stages import stage_class

    out = [a for p in products for a in stage_class(p)().outputs(layout)]
    out.extend(extra or [])
    return out


def _compressor(fmt: int):
    if fmt == 2:
        import numcodecs

        return numcodecs.Zstd(level=3)
    from zarr.codecs import ZstdCodec

    return ZstdCodec(level=3)


def _v3_fill_attr(fill, dtype):
    """xarray's own encoding of ``_FillValue`` in Zarr v3 attributes (v3 fill_value is not a mask to it)."""
    from xarray.backends.zarr import FillValueCoder

    return FillValueCoder.encode(fill, np.dtype(dtype))


def _new_array(g, name, *, data=None, shape=None, chunks, dtype, fill, dims, attrs, fmt):
    attrs = dict(attrs)
    kw = {"compressors": _compressor(fmt)}
    if fmt == 2:
        attrs["_ARRAY_DIMENSIONS"] = list(dims)
    else:
        kw["dimension_names"] = list(dims)
        if fill is not None:
            attrs["_FillValue"] = _v3_fill_attr(fill, dtype)
    if data is not None:
        data = np.asarray(data)
        a = g.create_array(name, shape=data.shape, chunks=chunks or data.shape, dtype=data.dtype,
                           fill_value=fill, attributes=attrs, **kw)
        a[...] = data
        return a
    if chunks:
        kw["chunks"] = chunks
    return g.create_array(name, shape=shape, dtype=dtype, fill_value=fill, attributes=attrs, **kw)


def _level_geometry(bounds, cell: float, chunk: int) -> list[dict]:
    xmin, ymin, xmax, ymax = bounds
    shape0 = (int(round((ymax - ymin) / cell)), int(round((xmax - xmin) / cell)))
    out = []
    for k, shape in enumerate(level_shapes(shape0, chunk)):
        c = cell * 2 ** k
        out.append({"level": k, "cell": c, "shape": list(shape),
                    "transform": [c, 0.0, xmin, 0.0, -c, ymax],
                    "bbox": [xmin, ymax - shape[0] * c, xmin + shape[1] * c, ymax]})
    return out


def _write_grid_group(g, grid: str, levels: list[dict], crs: dict, extra_coords: dict, fmt: int,
                      group_attrs: dict) -> None:
    """Create the level groups of one grid with their coordinates, spatial_ref and attributes."""
    base_path = GRID_GROUPS[grid]
    layout_entries = []
    for lev in levels:
        k = lev["level"]
        path = lev["path"]
        sub = g if path == "" else g.require_group(path)
        c = lev["cell"]
        h, w = lev["shape"]
        xmin, _, _, ymax = lev["bbox"]
        gt = " ".join(repr(v) for v in (xmin, c, 0.0, ymax, 0.0, -c))
        sub.attrs.update({
            "proj:wkt2": crs["wkt2"], "proj:epsg": crs["epsg"],
            "proj:code": f"EPSG:{crs['epsg']}" if crs["epsg"] else None,
            "spatial:dimensions": ["y", "x"], "spatial:transform": lev["transform"], "spatial:bbox": lev["bbox"],
            "spatial:shape": [h, w], "spatial:registration": "pixel",
            "crs_wkt": crs["wkt2"], "GeoTransform": gt,
            **({"pointmill:grid": grid, "pointmill:level": k} if k or grid != "base" else {}),
            **(group_attrs if k == 0 and grid != "base" else {}),
        })
        xs = xmin + (np.arange(w) + 0.5) * c
        ys = ymax - (np.arange(h) + 0.5) * c
        _new_array(sub, "x", data=xs, chunks=None, dtype="float64", fill=None, dims=["x"], fmt=fmt,
                   attrs={"standard_name": "projection_x_coordinate", "long_name": f"x of {c:g} m cell centres",
                          "units": "m", "axis": "X"})
        _new_array(sub, "y", data=ys, chunks=None, dtype="float64", fill=None, dims=["y"], fmt=fmt,
                   attrs={"standard_name": "projection_y_coordinate", "long_name": f"y of {c:g} m cell centres",
                          "units": "m", "axis": "Y"})
        for name, (values, a) in (extra_coords or {}).items():
            _new_array(sub, name, data=np.asarray(values), chunks=None, dtype=None, fill=None, dims=[name],
                       attrs=a, fmt=fmt)
        sr = _new_array(sub, "spatial_ref", shape=(), chunks=None, dtype="int64", fill=None, dims=[], fmt=fmt,
                        attrs={**crs["cf"], "crs_wkt": crs["wkt2"], "spatial_ref": crs["wkt2"], "GeoTransform": gt})
        sr[...] = 0
        rel = path[len(base_path):].strip("/") if base_path else path
        entry = {"asset": rel or ".", "spatial:transform": lev["transform"], "spatial:shape": [h, w],
                 "cell": c}
        if k:
            prev = levels[k - 1]["path"]
            entry["derived_from"] = (prev[len(base_path):].strip("/") if base_path else prev) or "."
            entry["transform"] = {"scale": [2.0, 2.0], "translation": [0.0, 0.0]}
        layout_entries.append(entry)
    top = g if base_path == "" else g[base_path]
    top.attrs["multiscales"] = {
        "layout": layout_entries,
        "pointmill:note": "level 0 is this group; the reduction of each layer is its 'resampling_method'",
    }


def create_mosaic(path, layout: MosaicLayout, crs_wkt: str, arrays: list[ArraySpec], *,
                  grids: list[GridSpec] | None = None, attrs: dict | None = None, overwrite: bool = False,
                  zarr_format: int = DEFAULT_ZARR_FORMAT, storage_options: dict | None = None) -> str:
    """Create (or, unless ``overwrite``, open and check) the mosaic with every array empty; returns its id.

    Re-opening an existing mosaic with the same layout keeps its tiles: that is what lets
    resume and incremental runs write only some tiles. The mosaic id (``pointmill:mosaic_id``)
    is new whenever the mosaic is created, so that workers never write into a re-created
    mosaic through a writer opened on the old one.
    """
    store = open_store(path, storage_options)
    if zarr_format not in ZARR_FORMATS:
        raise PointmillError(f"zarr_format {zarr_format!r}: choose 2 (GDAL ≥ 3.4, the default) or 3 (GDAL ≥ 3.11)")
    layout_attrs = {
        "tile": layout.grid.tile, "cell": layout.grid.cell,
        "tiles": [layout.ti0, layout.tj0, layout.ti1, layout.tj1],
    }
    grids = list(grids or [])
    n = layout.grid.cells_per_tile
    all_grids = [GridSpec("base", layout.grid.cell, n)] + grids
    by_grid = {gs.name: gs for gs in all_grids}
    for a in arrays:
        if a.grid not in by_grid:
            raise PointmillError(f"array {a.name}: unknown grid {a.grid!r}")
        parse_reduction(a.reduction)
    if store.exists() and not overwrite and is_stub(store):
        overwrite = True  # a creation that never finished: nothing of it is worth keeping
    if store.exists() and not overwrite:
        g = zarr.open_group(store.zarr(), mode="r+", use_consolidated=False)
        old = g.attrs.get("pointmill:layout")
        if old != layout_attrs:
            raise PointmillError(f"mosaic {path} exists with another grid ({old} != {layout_attrs}); "
                                 "choose another output or remove it")
        if "pointmill:arrays" not in g.attrs:
            raise PointmillError(f"mosaic {path} was written by an older pointmill (a flat Zarr v3 group without "
                                 "overviews); run mode = 'full' into a new output")
        known = dict(g.attrs["pointmill:arrays"])
        missing = [a for a in arrays if a.name not in known]
        if missing:
            if {a.grid for a in missing} - set(g.attrs["pointmill:grids"]):
                raise PointmillError(f"mosaic {path} has no {sorted({a.grid for a in missing})} grid; "
                                     "run mode = 'full' into a new output")
            fmt = g.metadata.zarr_format
            crs = _crs_attrs(crs_wkt)
            _create_arrays(g, missing, g.attrs["pointmill:grids"], crs, fmt)
            known.update(_array_records(missing))
            g.attrs["pointmill:arrays"] = known
            consolidate(store)
        return str(g.attrs.get("pointmill:mosaic_id", ""))
    if store.exists():
        store.remove()
    try:
        return _create_new(store, layout, layout_attrs, crs_wkt, arrays, all_grids, attrs, zarr_format)
    except BaseException:
        # never leave a stub that a rerun would take for a mosaic (its layout is written last)
        try:
            store.remove()
        except Exception as exc:  # noqa: BLE001 - the original error is the one to report
            log.error("could not remove the unfinished mosaic %s: %s", store, exc)
        raise


def is_stub(path) -> bool:
    """Whether ``path`` holds a mosaic whose creation never finished (a process killed while creating
    it): a group marked ``pointmill:creating`` without the ``pointmill:layout`` written last."""
    store = open_store(path) if not isinstance(path, MosaicStore) else path
    try:
        attrs = dict(zarr.open_group(store.zarr(read_only=True), mode="r", use_consolidated=False).attrs)
    except Exception:  # noqa: BLE001 - not a Zarr group
        return False
    return "pointmill:creating" in attrs and "pointmill:layout" not in attrs


def _create_new(store, layout, layout_attrs, crs_wkt, arrays, all_grids, attrs, zarr_format) -> str:
    fmt = zarr_format
    crs = _crs_attrs(crs_wkt)
    g = zarr.open_group(store.zarr(), mode="w", zarr_format=fmt, attributes={"pointmill:creating": True})
    grid_records = {}
    for gs in all_grids:
        levels = _level_geometry(layout.bounds, gs.cell, gs.chunk)
        base_path = GRID_GROUPS[gs.name]
        for lev in levels:
            k = lev["level"]
            lev["path"] = "/".join(p for p in (base_path, f"overviews/{k}" if k else "") if p)
        grid_records[gs.name] = {"group": base_path, "cell": gs.cell, "chunk": gs.chunk, "levels": levels,
                                 "extra_dims": sorted(gs.extra_coords)}
        _write_grid_group(g, gs.name, levels, crs, gs.extra_coords, fmt, gs.attrs)
    mosaic_id = uuid.uuid4().hex
    xmin, ymin, xmax, ymax = layout.bounds
    g.attrs.update({
        "spatial:bbox": [xmin, ymin, xmax, ymax],
        "pointmill:mosaic_id": mosaic_id,
        "pointmill:format": {"version": FORMAT_VERSION, "zarr_format": fmt},
        "pointmill:grids": grid_records,
        "pointmill:arrays": _array_records(arrays),
        **(attrs or {}),
    })
    _create_arrays(g, arrays, grid_records, crs, fmt)
    # last: what makes it a mosaic (service.modes.output_state); until then it is a stub (is_stub)
    g.attrs["pointmill:layout"] = layout_attrs
    del g.attrs["pointmill:creating"]
    consolidate(store)
    return mosaic_id


def _array_records(arrays: list[ArraySpec]) -> dict:
    out = {}
    for a in arrays:
        nodata = None if (isinstance(a.fill, float) and np.isnan(a.fill)) else a.fill
        out[a.name] = {"grid": a.grid, "dims": list(a.dims), "dtype": a.dtype, "nodata": nodata,
                       "reduction": a.reduction, "units": a.attrs.get("units", ""),
                       "long_name": a.attrs.get("long_name", a.name)}
    return out


def _create_arrays(g, arrays: list[ArraySpec], grid_records: dict, crs: dict, fmt: int) -> None:
    for a in arrays:
        rec = grid_records[a.grid]
        for lev in rec["levels"]:
            sub = g if lev["path"] == "" else g[lev["path"]]
            h, w = lev["shape"]
            lead = tuple(int(sub[d].shape[0]) for d in a.dims[:-2])
            attrs = {**a.attrs, "_CRS": crs["gdal"], "grid_mapping": "spatial_ref", "coordinates": "spatial_ref"}
            if lev["level"]:
                attrs["resampling_method"] = a.reduction
            _new_array(sub, a.name, shape=lead + (h, w), chunks=tuple(a.chunk_per_tile), dtype=a.dtype, fill=a.fill,
                       dims=a.dims, attrs=attrs, fmt=fmt)


def consolidate(path) -> None:
    """Consolidate the metadata (xarray and GDAL open the mosaic from it, and faster)."""
    import warnings

    store = open_store(path) if not isinstance(path, MosaicStore) else path
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
        zarr.consolidate_metadata(store.zarr())


def open_mosaic_group(path, mode: str = "r"):
    """The root group of a mosaic (``path``: a path, URL or :class:`~workers.store.MosaicStore`)."""
    store = open_store(path)
    if mode == "r":
        return zarr.open_group(store.zarr(read_only=True), mode="r")
    return zarr.open_group(store.zarr(), mode=mode, use_consolidated=False)


def grid_info(g) -> dict:
    """``pointmill:grids`` of a mosaic group: per grid, its group, cell, chunk and levels."""
    return dict(g.attrs["pointmill:grids"])


def grid_arrays(g, grid: str) -> dict:
    """The layers of one grid: name -> record (dims, dtype, nodata, reduction, units)."""
    return {k: v for k, v in g.attrs["pointmill:arrays"].items() if v["grid"] == grid}


def level_path(g, grid: str, level: int) -> str:
    """Group path of ``level`` of ``grid`` ("" for the base grid's level 0)."""
    return grid_info(g)[grid]["levels"][level]["path"]


def array_path(g, name: str, level: int = 0) -> str:
    rec = g.attrs["pointmill:arrays"][name]
    p = level_path(g, rec["grid"], level)
    return f"{p}/{name}" if p else name


class MosaicWriter:
    """Writes the tiles of a chunk into an existing mosaic (opened lazily, once per process).

    ``mosaic_id`` (from :func:`create_mosaic`) is checked on open: a writer never writes into
    another mosaic that has replaced the one it was made for.
    """

    def __init__(self, path, layout: MosaicLayout, mosaic_id: str | None = None):
        self.store = open_store(path)
        self.path = str(self.store)
        self.layout = layout
        self.mosaic_id = mosaic_id
        self._group = None
        self._arrays: dict = {}  # opened once: each open reads the array's metadata

    @property
    def group(self):
        if self._group is None:
            g = zarr.open_group(self.store.zarr(), mode="r+", use_consolidated=False)
            found = g.attrs.get("pointmill:mosaic_id")
            if self.mosaic_id and found != self.mosaic_id:
                raise PointmillError(f"mosaic {self.path} was re-created (id {found}, expected {self.mosaic_id}); "
                                     "the job must be prepared again")
            self._group = g
        return self._group

    def _array(self, name: str):
        arr = self._arrays.get(name)
        if arr is None:
            g = self.group
            if name not in g.attrs["pointmill:arrays"]:
                raise PointmillError(f"mosaic {self.path} has no layer {name!r}")
            arr = self._arrays[name] = g[array_path(g, name)]
        return arr

    def _tile_index(self, arr, ti: int, tj: int, ndim: int):
        ny_tile, nx_tile = arr.chunks[-2], arr.chunks[-1]
        col0 = (ti - self.layout.ti0) * nx_tile
        row0 = (self.layout.tj1 - tj) * ny_tile
        return (slice(None),) * (ndim - 2) + (slice(row0, row0 + ny_tile), slice(col0, col0 + nx_tile))

    def write_tile(self, ti: int, tj: int, layers: dict[str, np.ndarray]) -> None:
        """Write one tile's cells of each layer, all of them or none.

        Arrays with extra leading dims (e.g. direction) are written whole along those dims;
        spatial dims are the last two. The data layers go first and the flag layers (uint8:
        ``dtm_filled``, the masks) last, so a tile is never flagged over data that is not there;
        a flag never claims data where the DTM is NaN (:func:`consistent_layers`). On any failure
        (a full disk, a lost object store) every layer of the tile, flags included, is reset to
        nodata before the error goes on: a tile is whole or empty, never half written. (A process
        killed mid-write leaves whatever it wrote, but its chunk is never recorded done, and the
        next attempt rewrites every layer; the driver resets a tile that fails for good.)
        """
        layers = consistent_layers(layers)
        writes = []
        for name, data in layers.items():
            arr = self._array(name)
            ny_tile, nx_tile = arr.chunks[-2], arr.chunks[-1]
            if data.shape[-2:] != (ny_tile, nx_tile):
                raise ValueError(f"layer {name}: tile of shape {data.shape[-2:]}, expected {(ny_tile, nx_tile)}")
            writes.append((arr, self._tile_index(arr, ti, tj, data.ndim),
                           np.ascontiguousarray(data.astype(arr.dtype, copy=False))))
        flags = [w for w in writes if w[0].dtype == np.uint8]
        data = [w for w in writes if w[0].dtype != np.uint8]
        try:
            _store_writes(data)
            _store_writes(flags)
        except BaseException:
            try:
                self.clear_tile(ti, tj)
            except Exception as exc:  # noqa: BLE001 - the original error is the one to report
                log.error("tile %d,%d of %s could not be reset to nodata after a failed write: %s", ti, tj,
                          self.path, exc)
            raise

    def clear_tile(self, ti: int, tj: int) -> None:
        """Reset every array of the mosaic to nodata over tile (ti, tj): its Zarr chunks are deleted
        (each tile is exactly one chunk of every array, and a missing chunk reads as the fill value)."""
        g = self.group
        paths = []
        for name in g.attrs["pointmill:arrays"]:
            arr = self._array(name)
            lead = (0,) * (arr.ndim - 2)
            row = self.layout.tj1 - tj
            col = ti - self.layout.ti0
            paths.append(arr.async_array.store_path / arr.metadata.encode_chunk_key(lead + (row, col)))
        if _zarr_sync is not None:
            _zarr_sync(_delete_all(paths))
        else:  # pragma: no cover - older zarr
            for p in paths:
                p.delete_sync()


def consistent_layers(layers: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The layers of one tile with flags that never claim data that is not there: ``dtm_filled``
    is 255 (no data) wherever the DTM is NaN (a chunk without ground points, e.g. ``method =
    'existing'`` on unclassified files, interpolates nothing and fills nothing)."""
    if "dtm" in layers and DTM_FILLED in layers:
        nan = np.isnan(layers["dtm"])
        if nan.any():
            layers = dict(layers)
            layers[DTM_FILLED] = np.where(nan, np.uint8(255), layers[DTM_FILLED]).astype(layers[DTM_FILLED].dtype)
    return layers


def _store_writes(writes) -> None:
    if not writes:
        return
    # one batch on zarr's event loop: the chunks are encoded and stored concurrently
    # (each layer is its own Zarr chunk, so the writes are independent)
    if _zarr_sync is not None and all(hasattr(a, "async_array") for a, _, _ in writes):
        _zarr_sync(_write_all(writes))
    else:  # pragma: no cover - older zarr: one after the other
        for arr, index, data in writes:
            arr[index] = data


async def _delete_all(paths) -> None:
    results = await asyncio.gather(*(p.delete() for p in paths), return_exceptions=True)
    errors = [r for r in results if isinstance(r, BaseException) and not isinstance(r, FileNotFoundError)]
    if errors:
        raise errors[0]


async def _write_all(writes) -> None:
    # every write of the batch ends (stored or failed) before an error goes on: a plain gather would
    # raise at the first failure while the others are still in flight on zarr's loop, and one landing
    # after the caller's rollback would leave that layer of a failed tile with data
    results = await asyncio.gather(*(arr.async_array.setitem(index, data) for arr, index, data in writes),
                                   return_exceptions=True)
    errors = [r for r in results if isinstance(r, BaseException)]
    if errors:
        raise errors[0]


def read_attrs(path) -> dict:
    return dict(open_mosaic_group(path, "r").attrs)


def dumps_spec(spec_dict: dict) -> str:
    return json.dumps(spec_dict, sort_keys=True, default=str)
