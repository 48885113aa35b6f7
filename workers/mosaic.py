"""Reading a mosaic: its layers, grids and overview levels, and windows of any layer at any level.

>>> m = Mosaic.open("city.zarr")                      # a path or an fsspec URL
>>> m.layers["dtm"].grid, m.levels("dtm")[-1].cell    # 'base', 8.0
>>> r = m.read("dtm", level=2, bbox=(x0, y0, x1, y1)) # r.data (NaN = no data), r.transform
>>> m.read("lambda_f", direction=3)                   # one wind direction of λf (m.directions: degrees)

Windows may reach beyond the mosaic: cells outside it are no data. :meth:`Mosaic.level_for`
picks the coarsest level at least as fine as a wanted resolution (what a tile server needs).
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .store import open_store

__all__ = ["Mosaic", "LayerInfo", "LevelInfo", "ReadResult"]


@dataclass(frozen=True)
class LevelInfo:
    level: int
    cell: float
    shape: tuple[int, int]  # (rows, cols)
    transform: tuple[float, ...]  # affine (a, b, c, d, e, f)
    path: str  # group path inside the mosaic

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        a, _, c, _, e, f = self.transform
        return (c, f + e * self.shape[0], c + a * self.shape[1], f)


@dataclass(frozen=True)
class LayerInfo:
    name: str
    grid: str  # "base" | "morphology"
    dims: tuple[str, ...]
    dtype: str
    nodata: float | int | None  # None: NaN (floats)
    units: str
    long_name: str
    reduction: str  # how its overviews are made (workers.overviews)


@dataclass
class ReadResult:
    data: np.ndarray  # (rows, cols) or (direction, rows, cols)
    transform: tuple[float, ...]  # affine of data's first cell
    nodata: float | int | None  # what marks no data in ``data`` (NaN when masked or float)
    level: int
    window: tuple[int, int, int, int]  # (row0, row1, col0, col1) in the level's cells

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        a, _, c, _, e, f = self.transform
        return (c, f + e * self.data.shape[-2], c + a * self.data.shape[-1], f)


class Mosaic:
    """A mosaic opened for reading (see the module docstring). Safe to share between threads."""

    def __init__(self, location, storage_options: dict | None = None):
        import zarr

        self.store = open_store(location, storage_options)
        if not self.store.exists():
            from pointmill.catalog.errors import PointmillError

            raise PointmillError(f"no mosaic at {self.store}")
        self.group = zarr.open_group(self.store.zarr(read_only=True), mode="r")
        self.attrs = dict(self.group.attrs)
        self._arrays: dict = {}
        self._lock = threading.Lock()

    @classmethod
    def open(cls, location, storage_options: dict | None = None) -> "Mosaic":
        return cls(location, storage_options)

    # -- description ---------------------------------------------------------------------
    @property
    def crs_wkt(self) -> str:
        return self.attrs["proj:wkt2"]

    @property
    def epsg(self) -> int | None:
        return self.attrs.get("proj:epsg")

    @property
    def zarr_format(self) -> int:
        return int(self.group.metadata.zarr_format)

    @cached_property
    def grids(self) -> dict[str, list[LevelInfo]]:
        """grid name -> its levels (level 0 first)."""
        recs = self.attrs.get("pointmill:grids")
        if recs is None:
            return self._legacy_grids()
        return {name: [LevelInfo(int(lv["level"]), float(lv["cell"]), tuple(lv["shape"]), tuple(lv["transform"]),
                                 lv["path"]) for lv in rec["levels"]] for name, rec in recs.items()}

    @cached_property
    def layers(self) -> dict[str, LayerInfo]:
        recs = self.attrs.get("pointmill:arrays")
        if recs is None:
            return self._legacy_layers()
        return {k: LayerInfo(k, v["grid"], tuple(v["dims"]), v["dtype"], v["nodata"], v.get("units", ""),
                             v.get("long_name", k), v.get("reduction", "mean")) for k, v in recs.items()}

    def levels(self, layer: str) -> list[LevelInfo]:
        return self.grids[self._layer(layer).grid]

    @cached_property
    def directions(self) -> np.ndarray | None:
        """Wind directions (degrees, meteorological) of the per-direction morphology layers."""
        if "morphology" not in self.grids:
            return None
        path = self.grids["morphology"][0].path
        g = self.group[path] if path else self.group
        return np.asarray(g["direction"][:]) if "direction" in g else None

    def level_for(self, layer: str, resolution: float) -> int:
        """The coarsest level whose cell is at most ``resolution`` (level 0 if none is)."""
        best = 0
        for lv in self.levels(layer):
            if lv.cell <= resolution * (1 + 1e-9):
                best = lv.level
        return best

    def gdal_name(self, layer: str, level: int = 0, direction: int | None = None) -> str:
        """GDAL's name of a layer at a level (``ZARR:"city.zarr":/overviews/1/dtm``; ``:3`` picks a direction)."""
        name = self.store.gdal(self.array_path(layer, level))
        return name if direction is None else f"{name}:{int(direction)}"

    def array_path(self, layer: str, level: int = 0) -> str:
        lv = self._level(layer, level)
        return f"{lv.path}/{layer}" if lv.path else layer

    # -- reading -------------------------------------------------------------------------
    def array(self, layer: str, level: int = 0):
        """The Zarr array of ``layer`` at ``level``."""
        key = (layer, level)
        a = self._arrays.get(key)
        if a is None:
            with self._lock:
                a = self._arrays.get(key)
                if a is None:
                    a = self._arrays[key] = self.group[self.array_path(layer, level)]
        return a

    def window(self, layer: str, level: int, bbox) -> tuple[int, int, int, int]:
        """(row0, row1, col0, col1) of the cells of ``level`` that meet ``bbox`` (may reach outside)."""
        lv = self._level(layer, level)
        a, _, c, _, e, f = lv.transform
        x0, y0, x1, y1 = bbox
        eps = 1e-9
        col0 = math.floor((x0 - c) / a + eps)
        col1 = math.ceil((x1 - c) / a - eps)
        row0 = math.floor((f - y1) / -e + eps)
        row1 = math.ceil((f - y0) / -e - eps)
        return row0, max(row0, row1), col0, max(col0, col1)

    def read(self, layer: str, level: int = 0, *, bbox=None, window=None, direction: int | None = None,
             masked: bool = True) -> ReadResult:
        """Cells of ``layer`` at ``level`` in ``bbox`` (mosaic CRS) or ``window`` (row0, row1, col0, col1).

        Default: the whole level. ``masked`` returns floats with NaN for no data (integer layers
        become float32); otherwise the stored dtype with the layer's nodata outside and where empty.
        ``direction`` (an index into :attr:`directions`) picks one direction of a per-direction layer.
        """
        info = self._layer(layer)
        lv = self._level(layer, level)
        arr = self.array(layer, level)
        if bbox is not None:
            window = self.window(layer, level, bbox)
        if window is None:
            window = (0, lv.shape[0], 0, lv.shape[1])
        r0, r1, c0, c1 = (int(v) for v in window)
        lead = arr.shape[:-2]
        if direction is not None:
            if not lead:
                raise ValueError(f"layer {layer} has no direction dimension")
            lead = ()
        nodata = info.nodata
        is_float = np.dtype(info.dtype).kind == "f"
        fill = np.nan if (is_float or nodata is None) else nodata
        out = np.full(lead + (r1 - r0, c1 - c0), fill, dtype=np.dtype(info.dtype))
        rr0, rr1 = max(r0, 0), min(r1, lv.shape[0])
        cc0, cc1 = max(c0, 0), min(c1, lv.shape[1])
        if rr1 > rr0 and cc1 > cc0:
            sel = (slice(rr0, rr1), slice(cc0, cc1))
            idx = ((int(direction),) if direction is not None else (slice(None),) * len(lead)) + sel
            out[(Ellipsis, slice(rr0 - r0, rr1 - r0), slice(cc0 - c0, cc1 - c0))] = np.asarray(arr[idx])
        if masked and not is_float:
            m = out == nodata if nodata is not None else np.zeros(out.shape, bool)
            out = out.astype(np.float32)
            out[m] = np.nan
            nodata_out = None
        else:
            nodata_out = None if is_float else nodata
        a, b, c, d, e, f = lv.transform
        transform = (a, b, c + a * c0, d, e, f + e * r0)
        return ReadResult(out, transform, nodata_out, level, (r0, r1, c0, c1))

    # -- helpers -------------------------------------------------------------------------
    def _layer(self, layer: str) -> LayerInfo:
        try:
            return self.layers[layer]
        except KeyError:
            from pointmill.catalog.errors import PointmillError

            raise PointmillError(f"{self.store} has no layer {layer!r}; it has {sorted(self.layers)}") from None

    def _level(self, layer: str, level: int) -> LevelInfo:
        levels = self.levels(layer)
        if not 0 <= level < len(levels):
            from pointmill.catalog.errors import PointmillError

            raise PointmillError(f"layer {layer} of {self.store} has levels 0..{len(levels) - 1}, not {level}")
        return levels[level]

    def _legacy_grids(self) -> dict[str, list[LevelInfo]]:
        """Mosaics written before overviews (one flat group): level 0 of each grid only."""
        t = tuple(self.attrs["spatial:transform"])
        grids = {"base": [LevelInfo(0, float(t[0]), tuple(self.attrs["spatial:shape"]), t, "")]}
        mt = self.attrs.get("pointmill:morphology_transform")
        if mt is not None and "lambda_p" in self.group:
            grids["morphology"] = [LevelInfo(0, float(mt[0]), tuple(self.group["lambda_p"].shape), tuple(mt), "")]
        return grids

    def _legacy_layers(self) -> dict[str, LayerInfo]:
        out = {}
        for name, a in self.group.arrays():
            dims = tuple(getattr(a.metadata, "dimension_names", None) or a.attrs.get("_ARRAY_DIMENSIONS") or ())
            if len(dims) < 2:
                continue
            grid = "morphology" if dims[-1] == "xm" else "base"
            fill = a.fill_value
            nodata = None if np.dtype(a.dtype).kind == "f" else int(fill)
            out[name] = LayerInfo(name, grid, dims, str(a.dtype), nodata, a.attrs.get("units", ""),
                                  a.attrs.get("long_name", name), "mean")
        return out

    def __repr__(self) -> str:
        return f"Mosaic({str(self.store)!r}, layers={sorted(self.layers)})"
