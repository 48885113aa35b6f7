"""The Zarr mosaic: the second of the two ends where pointmill does I/O.

One Zarr v3 group per job output. Every raster array is chunked one tile per Zarr chunk,
so each chunk task writes exactly one Zarr chunk per array: writers never overlap and no
lock is needed; writing a tile again overwrites it whole (idempotent).

The group opens with ``xarray.open_zarr`` (1-D ``x``/``y`` coordinates of cell centres,
``dimension_names`` on every array) and rioxarray (a ``spatial_ref`` variable with the
CRS as WKT and a GDAL GeoTransform, referenced by each array's ``grid_mapping``). It also
carries GeoZarr-style ``proj:`` and ``spatial:`` attributes.
"""
from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr

try:  # zarr's own event loop, to batch the writes of a tile (zarr ≥ 3.1.4 has Array.async_array)
    from zarr.core.sync import sync as _zarr_sync
except ImportError:  # pragma: no cover
    _zarr_sync = None

from pointmill.catalog.grid import MosaicLayout

BASE_LAYERS = {
    "dsm": ("Digital surface model: highest return per cell, small holes filled", "m"),
    "dtm": ("Digital terrain model: linear TIN of the ground points", "m"),
    "chm": ("Canopy height model: DSM - DTM, clamped at 0", "m"),
}
DTM_FILLED = "dtm_filled"


@dataclass(frozen=True)
class ArraySpec:
    name: str
    dims: tuple[str, ...]
    dtype: str
    fill: float | int
    chunk_per_tile: tuple[int, ...]
    attrs: dict = field(default_factory=dict)


def _crs_attrs(crs_wkt: str) -> dict:
    from pyproj import CRS

    crs = CRS.from_user_input(crs_wkt)
    wkt2 = crs.to_wkt("WKT2_2019")
    epsg = crs.to_epsg()
    return {"wkt2": wkt2, "epsg": epsg, "cf": crs.to_cf()}


def mosaic_arrays(layout: MosaicLayout, products, extra: list[ArraySpec] | None = None) -> list[ArraySpec]:
    n = layout.grid.cells_per_tile
    out = []
    for p in products:
        if p in BASE_LAYERS:
            desc, units = BASE_LAYERS[p]
            out.append(ArraySpec(p, ("y", "x"), "float32", np.nan, (n, n),
                                 {"long_name": desc, "units": units, "grid_mapping": "spatial_ref", "coordinates": "spatial_ref"}))
    if "dtm" in products:
        out.append(ArraySpec(DTM_FILLED, ("y", "x"), "uint8", 255, (n, n), {
            "long_name": "1 where the DTM value was filled (no ground nearby: outside the TIN or past max_edge), "
                         "0 where interpolated in the TIN, 255 where no data",
            "flag_values": [0, 1], "flag_meanings": "interpolated filled", "grid_mapping": "spatial_ref",
            "coordinates": "spatial_ref"}))
    out.extend(extra or [])
    return out


def create_mosaic(path: str | Path, layout: MosaicLayout, crs_wkt: str, arrays: list[ArraySpec], *,
                  extra_coords: dict[str, tuple[tuple[str, ...], np.ndarray, dict]] | None = None,
                  attrs: dict | None = None, overwrite: bool = False) -> None:
    """Create (or, unless ``overwrite``, open and check) the mosaic group with every array empty.

    Re-opening an existing mosaic with the same layout keeps its tiles: that is what lets
    resume and incremental runs write only some tiles.
    """
    path = str(path)
    crs = _crs_attrs(crs_wkt)
    gt = layout.geotransform
    xmin, ymin, xmax, ymax = layout.bounds
    layout_attrs = {
        "tile": layout.grid.tile, "cell": layout.grid.cell,
        "tiles": [layout.ti0, layout.tj0, layout.ti1, layout.tj1],
    }
    if Path(path).exists() and not overwrite:
        g = zarr.open_group(path, mode="r+")
        old = g.attrs.get("pointmill:layout")
        if old != layout_attrs:
            from pointmill.catalog.errors import PointmillError

            raise PointmillError(f"mosaic {path} exists with another grid ({old} != {layout_attrs}); "
                                 "choose another output or remove it")
        missing = [a for a in arrays if a.name not in g]
        if not missing:
            return
        arrays = missing
        mode_new = False
    else:
        g = zarr.open_group(path, mode="w", zarr_format=3)
        mode_new = True
    if mode_new:
        g.attrs.update({
            "proj:wkt2": crs["wkt2"],
            "proj:epsg": crs["epsg"],
            "proj:code": f"EPSG:{crs['epsg']}" if crs["epsg"] else None,
            "spatial:dimensions": ["y", "x"],
            "spatial:transform": list(layout.transform),
            "spatial:bbox": [xmin, ymin, xmax, ymax],
            "spatial:shape": list(layout.shape),
            "spatial:registration": "pixel",
            "crs_wkt": crs["wkt2"],
            "GeoTransform": " ".join(repr(v) for v in gt),
            "pointmill:layout": layout_attrs,
            **(attrs or {}),
        })
        xs = layout.x_centres()
        ys = layout.y_centres()
        g.create_array("x", data=xs, chunks=(len(xs),), dimension_names=["x"],
                       attributes={"standard_name": "projection_x_coordinate", "units": "m", "axis": "X"})
        g.create_array("y", data=ys, chunks=(len(ys),), dimension_names=["y"],
                       attributes={"standard_name": "projection_y_coordinate", "units": "m", "axis": "Y"})
        sr = g.create_array("spatial_ref", shape=(), dtype="int64", fill_value=0, dimension_names=[])
        sr[...] = 0
        sr.attrs.update({**crs["cf"], "crs_wkt": crs["wkt2"], "spatial_ref": crs["wkt2"],
                         "GeoTransform": " ".join(repr(v) for v in gt)})
        mt = (attrs or {}).get("pointmill:morphology_transform")
        if mt is not None:  # the coarse morphology grid's own grid mapping
            c, _, x0, _, _, y1 = mt
            srm = g.create_array("spatial_ref_m", shape=(), dtype="int64", fill_value=0, dimension_names=[])
            srm[...] = 0
            mgt = " ".join(repr(v) for v in (x0, c, 0.0, y1, 0.0, -c))
            srm.attrs.update({**crs["cf"], "crs_wkt": crs["wkt2"], "spatial_ref": crs["wkt2"], "GeoTransform": mgt})
        for name, (dims, values, a) in (extra_coords or {}).items():
            g.create_array(name, data=values, chunks=values.shape, dimension_names=list(dims), attributes=a)
    for a in arrays:
        shape = tuple(_dim_len(g, d, layout) for d in a.dims)
        g.create_array(a.name, shape=shape, chunks=a.chunk_per_tile, dtype=a.dtype, fill_value=a.fill,
                       dimension_names=list(a.dims), attributes=a.attrs)
    consolidate(path)


def consolidate(path: str) -> None:
    """Consolidate the group's metadata (xarray opens it faster; zarr v3 warns that it is an extension)."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
        zarr.consolidate_metadata(path)


def _dim_len(g, dim: str, layout: MosaicLayout) -> int:
    if dim == "y":
        return layout.shape[0]
    if dim == "x":
        return layout.shape[1]
    return int(g[dim].shape[0])


class MosaicWriter:
    """Writes the tiles of a chunk into an existing mosaic (opened lazily, once per process)."""

    def __init__(self, path: str, layout: MosaicLayout):
        self.path = str(path)
        self.layout = layout
        self._group = None
        self._arrays: dict = {}  # opened once: each open reads the array's metadata

    @property
    def group(self):
        if self._group is None:
            self._group = zarr.open_group(self.path, mode="r+", use_consolidated=False)
        return self._group

    def write_tile(self, ti: int, tj: int, layers: dict[str, np.ndarray]) -> None:
        """Write one tile's cells of each layer. Arrays with extra leading dims (e.g. direction)
        are written whole along those dims; spatial dims are the last two."""
        writes = []
        for name, data in layers.items():
            arr = self._arrays.get(name)
            if arr is None:
                arr = self._arrays[name] = self.group[name]
            ny_tile, nx_tile = arr.chunks[-2], arr.chunks[-1]
            if data.shape[-2:] != (ny_tile, nx_tile):
                raise ValueError(f"layer {name}: tile of shape {data.shape[-2:]}, expected {(ny_tile, nx_tile)}")
            col0 = (ti - self.layout.ti0) * nx_tile
            row0 = (self.layout.tj1 - tj) * ny_tile
            index = (slice(None),) * (data.ndim - 2) + (slice(row0, row0 + ny_tile), slice(col0, col0 + nx_tile))
            writes.append((arr, index, np.ascontiguousarray(data.astype(arr.dtype, copy=False))))
        # one batch on zarr's event loop: the chunks are encoded and stored concurrently
        # (each layer is its own Zarr chunk, so the writes are independent)
        if _zarr_sync is not None and all(hasattr(a, "async_array") for a, _, _ in writes):
            _zarr_sync(_write_all(writes))
        else:  # pragma: no cover - older zarr: one after the other
            for arr, index, data in writes:
                arr[index] = data


async def _write_all(writes) -> None:
    await asyncio.gather(*(arr.async_array.setitem(index, data) for arr, index, data in writes))


def read_attrs(path: str) -> dict:
    g = zarr.open_group(str(path), mode="r")
    return dict(g.attrs)


def dumps_spec(spec_dict: dict) -> str:
    return json.dumps(spec_dict, sort_keys=True, default=str)
