"""Cloud-Optimized GeoTIFF of any mosaic layer: base or morphology grid, any level, any box, streamed.

:func:`write_cog` never holds a whole raster: the window is copied from the mosaic a chunk row
at a time into a temporary tiled GeoTIFF, each overview is reduced from the one above it a strip
at a time, and GDAL's COG driver assembles them (through a VRT that declares the overviews and
the mask) with a bounded block cache. The overviews use the layer's own reduction (the mosaic's:
max for the DSM and CHM, mean for the DTM, mode for flags; none lets no data win), so sparse
data stays visible where GDAL's cubic default would erase it.

The DTM's filled cells (no ground nearby: outside the TIN or past ``max_edge``) are marked:
``filled="mask"`` (default) writes a mask band, 0 where a cell was filled or has no data, so
GIS show only measured terrain while the filled values stay in the data; ``filled="nodata"``
writes them as nodata; ``filled="keep"`` leaves them unmarked.
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np

from pointmill.catalog.errors import OptionError, PointmillError

__all__ = ["write_cog", "FILLED_MODES"]

FILLED_MODES = ("mask", "nodata", "keep")
STRIP = 256  # rows of an overview level reduced at a time
_IN_MEMORY_LIMIT = 4096 * 4096  # cells: layers whose reduction needs other layers are reduced in memory
_CACHE_MB = 256


def _level_sizes(h: int, w: int, block: int) -> list[tuple[int, int]]:
    sizes = [(h, w)]
    while max(sizes[-1]) > block:
        sizes.append((math.ceil(sizes[-1][0] / 2), math.ceil(sizes[-1][1] / 2)))
    return sizes


def _clip_window(m, layer, level, bbox):
    lv = m.levels(layer)[level]
    if bbox is None:
        return (0, lv.shape[0], 0, lv.shape[1])
    r0, r1, c0, c1 = m.window(layer, level, bbox)
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, lv.shape[0]), min(c1, lv.shape[1])
    if r1 <= r0 or c1 <= c0:
        raise OptionError("bbox", f"{list(bbox)} does not meet {layer} (level {level} covers {list(lv.bounds)})")
    return (r0, r1, c0, c1)


def _profile(h, w, count, dtype, crs, transform, nodata, block):
    from rasterio.transform import Affine

    return dict(driver="GTiff", width=w, height=h, count=count, dtype=dtype, crs=crs,
                transform=Affine(*transform), nodata=nodata, tiled=True, blockxsize=block, blockysize=block,
                compress="NONE", BIGTIFF="IF_SAFER")  # temporary: fastest to write and read back


class _Levels:
    """The temporary level files of one raster (a layer, or its mask)."""

    def __init__(self, tmp: Path, name: str, sizes, count, dtype, nodata, crs, transform, block):
        self.paths = [tmp / f"{name}_{k}.tif" for k in range(len(sizes))]
        self.sizes, self.count, self.dtype, self.nodata = sizes, count, dtype, nodata
        self.crs, self.transform, self.block = crs, transform, block

    def open(self, k, mode="r"):
        import rasterio

        if mode == "r":
            return rasterio.open(self.paths[k])
        a, b, c, d, e, f = self.transform
        s = 2 ** k
        h, w = self.sizes[k]
        return rasterio.open(self.paths[k], "w", **_profile(h, w, self.count, self.dtype, self.crs,
                                                             (a * s, b, c, d, e * s, f), self.nodata, self.block))

    def reduce_levels(self, reduction: str, nodata) -> None:
        """Level k from level k-1, ``STRIP`` rows of level k at a time (reductions without other layers)."""
        from rasterio.windows import Window

        from pointmill.workers.overviews import reduce2

        for k in range(1, len(self.sizes)):
            h, w = self.sizes[k]
            with self.open(k - 1) as src, self.open(k, "w") as dst:
                for r in range(0, h, STRIP):
                    n = min(STRIP, h - r)
                    win = Window(0, 2 * r, src.width, min(2 * n, src.height - 2 * r))
                    block = src.read(window=win)
                    red = reduce2(block, reduction, nodata=nodata)
                    dst.write(_cast(red, self.dtype, nodata), window=Window(0, r, w, n))


def _cast(a: np.ndarray, dtype: str, nodata):
    if np.dtype(dtype).kind == "f":
        return a.astype(dtype)
    if a.dtype.kind == "f":
        a = np.where(np.isnan(a), nodata, a)
    return a.astype(dtype)


def _vrt(tmp: Path, data: _Levels, mask: _Levels | None, descriptions, units, metadata) -> Path:
    from xml.sax.saxutils import escape

    h, w = data.sizes[0]
    a, b, c, d, e, f = data.transform

    def band(levels: _Levels, i: int, tag_band: bool, desc=None, unit=None):
        nd = ""
        if levels.nodata is not None:
            nd = f"<NoDataValue>{'nan' if isinstance(levels.nodata, float) and np.isnan(levels.nodata) else levels.nodata}</NoDataValue>"
        typ = {"float32": "Float32", "uint8": "Byte", "float64": "Float64"}[levels.dtype]
        src = (f'<SimpleSource><SourceFilename relativeToVRT="1">{levels.paths[0].name}</SourceFilename>'
               f"<SourceBand>{i}</SourceBand></SimpleSource>")
        ovs = "".join(f'<Overview><SourceFilename relativeToVRT="1">{p.name}</SourceFilename>'
                      f"<SourceBand>{i}</SourceBand></Overview>" for p in levels.paths[1:]) if tag_band else ""
        extra = (f"<Description>{escape(desc)}</Description>" if desc else "") + \
                (f"<UnitType>{escape(unit)}</UnitType>" if unit else "")
        attr = f' band="{i}"' if tag_band else ""
        return f'<VRTRasterBand dataType="{typ}"{attr}>{extra}{nd}{src}{ovs}</VRTRasterBand>'

    md = "".join(f'<MDI key="{escape(k)}">{escape(str(v))}</MDI>' for k, v in metadata.items())
    bands = "".join(band(data, i + 1, True, descriptions[i], units) for i in range(data.count))
    mask_xml = f"<MaskBand>{band(mask, 1, False)}</MaskBand>" if mask is not None else ""
    xml = (f'<VRTDataset rasterXSize="{w}" rasterYSize="{h}"><SRS>{escape(data.crs)}</SRS>'
           f"<GeoTransform>{c!r}, {a!r}, {b!r}, {f!r}, {d!r}, {e!r}</GeoTransform>"
           f"<Metadata>{md}</Metadata>{bands}{mask_xml}</VRTDataset>")
    path = tmp / "cog.vrt"
    path.write_text(xml)
    return path


def write_cog(mosaic, layer: str, out, *, level: int = 0, bbox=None, direction: int | None = None,
              filled: str = "mask", blocksize: int = 512, compress: str = "DEFLATE") -> Path:
    """Write ``layer`` of ``mosaic`` (at ``level``, within ``bbox`` in the mosaic CRS) as a COG at ``out``.

    Per-direction layers (λf, z0 per direction) become one band per direction unless
    ``direction`` (an index into the mosaic's directions) picks one. ``filled``: see the module
    docstring (DTM only). Memory stays bounded by a chunk row of the window plus GDAL's cache.
    """
    import rasterio
    import rasterio.shutil

    from pointmill.workers.mosaic import Mosaic
    from pointmill.workers.overviews import parse_reduction, reduce2

    if filled not in FILLED_MODES:
        raise OptionError("filled", f"{filled!r}: choose one of {', '.join(FILLED_MODES)}")
    m = mosaic if isinstance(mosaic, Mosaic) else Mosaic.open(mosaic)
    info = m._layer(layer)
    nlev = len(m.levels(layer))
    if not 0 <= level < nlev:
        raise OptionError("level", f"layer {layer} has levels 0..{nlev - 1}, not {level}")
    per_dir = len(info.dims) == 3
    if direction is not None:
        if not per_dir:
            raise OptionError("direction", f"layer {layer} has no direction dimension")
        if not 0 <= direction < len(m.directions):
            raise OptionError("direction", f"index {direction}: {layer} has {len(m.directions)} directions")
    r0, r1, c0, c1 = _clip_window(m, layer, level, bbox)
    lv = m.levels(layer)[level]
    a, b, c, d, e, f = lv.transform
    transform = (a, b, c + a * c0, d, e, f + e * r0)
    h, w = r1 - r0, c1 - c0
    sizes = _level_sizes(h, w, blocksize)
    is_float = np.dtype(info.dtype).kind == "f"
    nodata = float("nan") if is_float else info.nodata
    count = len(m.directions) if per_dir and direction is None else 1
    use_filled = layer == "dtm" and filled != "keep" and "dtm_filled" in m.layers
    red_name, deps = parse_reduction(info.reduction)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if deps and h * w > _IN_MEMORY_LIMIT:
        raise OptionError("level", f"{layer} at level {level} is {h} x {w} cells; its reduction "
                                   f"({info.reduction}) is computed in memory: export a coarser level or a smaller bbox")
    units = info.units if info.units not in ("", "1") else ""
    if per_dir and direction is None:
        descriptions = [f"{layer} {deg:g} deg" for deg in m.directions]
    elif per_dir:
        descriptions = [f"{layer} {m.directions[direction]:g} deg"]
    else:
        descriptions = [layer]
    # (GDAL splits metadata keys at ':', so the keys use '_')
    meta = {"pointmill_layer": layer, "pointmill_level": level, "long_name": info.long_name,
            "units": info.units, "pointmill_overviews": f"{info.reduction} of the valid children",
            "pointmill_mosaic": str(m.store)}
    if use_filled:
        meta["pointmill_filled"] = {"mask": "mask band: 0 where the DTM was filled (no ground nearby) or no data",
                                    "nodata": "cells the DTM filled are nodata"}[filled]
    with tempfile.TemporaryDirectory(prefix=".cog-", dir=out.parent) as tmpd, \
            rasterio.Env(GDAL_CACHEMAX=_CACHE_MB, GDAL_TIFF_INTERNAL_MASK=True):
        tmp = Path(tmpd)
        crs = m.crs_wkt
        data = _Levels(tmp, "data", sizes, count, info.dtype, nodata, crs, transform, blocksize)
        mask = _Levels(tmp, "filled", sizes, 1, "uint8", 255, crs, transform, blocksize) \
            if use_filled and filled == "mask" else None
        filled_lv = _Levels(tmp, "flag", sizes, 1, "uint8", 255, crs, transform, blocksize) if mask else None
        if deps:  # small (morphology grid): every level in memory
            _in_memory_levels(m, layer, level, (r0, r1, c0, c1), direction, data, reduce2)
        else:
            _copy_level0(m, layer, level, (r0, r1, c0, c1), direction, data, filled_lv,
                         blank_filled=use_filled and filled == "nodata")
            data.reduce_levels(info.reduction, nodata)
            if filled_lv is not None:
                filled_lv.reduce_levels("mode", 255)
                _mask_from_flags(filled_lv, mask, data)
        vrt = _vrt(tmp, data, mask, descriptions, units, meta)
        predictor = 3 if is_float else 2
        tmp_out = out.with_name(f".{out.name}.part")
        rasterio.shutil.copy(vrt, tmp_out, driver="COG", overviews="FORCE_USE_EXISTING", compress=compress,
                             predictor=predictor, blocksize=blocksize, BIGTIFF="IF_SAFER", NUM_THREADS="ALL_CPUS")
        os.replace(tmp_out, out)
    return out


def _copy_level0(m, layer, level, window, direction, data: _Levels, flags: _Levels | None, blank_filled: bool):
    """The window at full resolution, one chunk row at a time (and the DTM's filled flags beside it)."""
    from rasterio.windows import Window

    r0, r1, c0, c1 = window
    n = m.array(layer, level).chunks[-2]
    with data.open(0, "w") as dst, (flags.open(0, "w") if flags is not None else _Null()) as fdst:
        r = r0
        while r < r1:
            e = min((r // n + 1) * n, r1)  # to the next chunk boundary
            res = m.read(layer, level, window=(r, e, c0, c1), direction=direction, masked=False)
            block = res.data if res.data.ndim == 3 else res.data[None]
            if flags is not None or blank_filled:
                fl = m.read("dtm_filled", level, window=(r, e, c0, c1), masked=False).data
                if blank_filled:
                    block = np.where(fl[None] == 1, np.nan, block).astype(block.dtype)
                if flags is not None:
                    fdst.write(fl[None], window=Window(0, r - r0, c1 - c0, e - r))
            dst.write(block, window=Window(0, r - r0, c1 - c0, e - r))
            r = e


class _Null:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def _mask_from_flags(flags: _Levels, mask: _Levels, data: _Levels) -> None:
    """Mask level k: 255 where the (mode-reduced) flag says interpolated and the data is valid.

    Level 0 goes to its own file (the VRT's mask band); overview masks go inside the overview
    files, where GDAL's COG driver looks for them (an overview band with a per-dataset mask).
    """
    import rasterio
    from rasterio.windows import Window

    for k in range(len(flags.sizes)):
        h, w = flags.sizes[k]
        with flags.open(k) as fsrc, rasterio.open(data.paths[k], "r+") as dsrc, \
                (mask.open(k, "w") if k == 0 else _Null()) as mdst:
            for r in range(0, h, STRIP):
                win = Window(0, r, w, min(STRIP, h - r))
                fl = fsrc.read(1, window=win)
                valid = np.isfinite(dsrc.read(1, window=win))
                mk = np.where((fl == 0) & valid, 255, 0).astype(np.uint8)
                if k == 0:
                    mdst.write(mk[None], window=win)
                else:
                    dsrc.write_mask(mk, window=win)


def _in_memory_levels(m, layer, level, window, direction, data: _Levels, reduce2) -> None:
    """Every level of a layer whose reduction weighs by other layers (zh_mean by λp ...), in memory."""
    from pointmill.workers.overviews import parse_reduction

    names = _closure(m, layer)
    cur = {}
    for nm in names:
        r = m.read(nm, level, window=window, direction=direction if nm == layer else None, masked=False)
        cur[nm] = r.data
    for k in range(len(data.sizes)):
        arr = cur[layer]
        with data.open(k, "w") as dst:
            dst.write(_cast(arr if arr.ndim == 3 else arr[None], data.dtype, data.nodata))
        if k + 1 < len(data.sizes):
            nxt = {}
            for nm in names:
                red, deps = parse_reduction(m.layers[nm].reduction)
                dep_arrays = {dname: cur[dname] for dname in deps}
                nxt[nm] = reduce2(cur[nm], m.layers[nm].reduction, nodata=m.layers[nm].nodata, deps=dep_arrays)
            cur = nxt


def _closure(m, layer) -> list[str]:
    from pointmill.workers.overviews import parse_reduction

    out, todo = [], [layer]
    while todo:
        nm = todo.pop()
        if nm in out:
            continue
        if nm not in m.layers:
            raise PointmillError(f"the overviews of {layer} need layer {nm}, which {m.store} lacks")
        out.append(nm)
        todo.extend(parse_reduction(m.layers[nm].reduction)[1])
    return out
