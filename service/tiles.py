"""XYZ map tiles of a mosaic: Web Mercator tile math, reprojection from the mosaic CRS,
colour maps, hillshade, the overview level for a zoom, a point query and an LRU cache.

A tile is 256 x 256 pixels of EPSG:3857. Its pixel centres are taken to the mosaic CRS
(exactly on a 17 x 17 lattice, bilinearly in between, as GDAL's approximate transformer
does; the error is far below a pixel), the overview level whose cell is the largest not
coarser than a pixel is chosen, and each pixel takes the value of the level's cell it falls
in (nearest). Cells without data are transparent.

All reads of mosaic cells go through :func:`read_window` (and the grid each level has,
:func:`level_grid`), over :class:`pointmill.workers.mosaic.Mosaic`, the mosaic's reader.
"""
from __future__ import annotations

import io
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pointmill.catalog.errors import OptionError, PointmillError

TILE = 256
MERC_HALF = 20037508.342789244  # half the Web Mercator world width (π · 6378137 m)
LATTICE = 17  # exact transforms per tile side; bilinear in between
MAX_ZOOM = 24


class TileError(PointmillError, LookupError):
    """A tile, a layer or a mosaic that does not exist (HTTP 404); bad styles are OptionErrors (422)."""


# -- Web Mercator tile math -------------------------------------------------------------------------
def check_tile(z: int, x: int, y: int) -> None:
    if not (0 <= z <= MAX_ZOOM):
        raise TileError(f"zoom {z} is outside 0..{MAX_ZOOM}")
    n = 1 << z
    if not (0 <= x < n and 0 <= y < n):
        raise TileError(f"tile {z}/{x}/{y} does not exist (x and y are in 0..{n - 1} at zoom {z})")


def tile_bounds(z: int, x: int, y: int) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of XYZ tile ``z/x/y`` in EPSG:3857 metres (y counts from the north)."""
    size = 2 * MERC_HALF / (1 << z)
    xmin = -MERC_HALF + x * size
    ymax = MERC_HALF - y * size
    return (xmin, ymax - size, xmin + size, ymax)


def pixel_size(z: int) -> float:
    """The side of a tile pixel at zoom ``z`` in EPSG:3857 metres (true size: × cos(latitude))."""
    return 2 * MERC_HALF / (1 << z) / TILE


def _lerp_index(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """For n pixels, the lattice node before each (of m nodes at pixel positions linspace(0, n-1, m)) and
    the fraction of the way to the next."""
    pos = np.arange(n) * (m - 1) / (n - 1)
    i = np.minimum(np.floor(pos).astype(np.intp), m - 2)
    return i, pos - i


_LI, _LF = _lerp_index(TILE, LATTICE)


def _bilinear(lattice: np.ndarray) -> np.ndarray:
    """(TILE, TILE) bilinear interpolation of a (LATTICE, LATTICE) lattice (gathers, not BLAS: a tiny
    matrix product through a threaded BLAS costs tens of ms on a busy machine)."""
    i, f = _LI, _LF
    rows = lattice[i] * (1 - f)[:, None] + lattice[i + 1] * f[:, None]
    return rows[:, i] * (1 - f)[None, :] + rows[:, i + 1] * f[None, :]


@dataclass(frozen=True)
class Grid:
    """A north-up raster grid: west edge ``x0``, north edge ``y1``, square cells of ``res``."""

    x0: float
    y1: float
    res: float
    ny: int
    nx: int

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (self.x0, self.y1 - self.ny * self.res, self.x0 + self.nx * self.res, self.y1)

    def index(self, x, y):
        """(row, col) of the cells holding points (x, y) (may fall outside the grid)."""
        col = np.floor((np.asarray(x) - self.x0) / self.res).astype(np.int64)
        row = np.floor((self.y1 - np.asarray(y)) / self.res).astype(np.int64)
        return row, col


_transformers: dict[tuple[str, str], object] = {}
_tlock = threading.Lock()


def transformer(src: str, dst: str):
    """A cached always_xy pyproj Transformer (thread-safe since pyproj 3.1)."""
    key = (src, dst)
    t = _transformers.get(key)
    if t is None:
        from pyproj import Transformer

        with _tlock:
            t = _transformers.setdefault(key, Transformer.from_crs(src, dst, always_xy=True))
    return t


def tile_coords(crs_wkt: str, z: int, x: int, y: int, *, exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates in ``crs_wkt`` of the 256 x 256 pixel centres of tile z/x/y (row 0 = north).

    Exact on a 17 x 17 lattice (first and last pixel centres included) and bilinear in between,
    unless ``exact``.
    """
    xmin, _, _, ymax = tile_bounds(z, x, y)
    px = pixel_size(z)
    tr = transformer("EPSG:3857", crs_wkt)
    if exact:
        c = xmin + (np.arange(TILE) + 0.5) * px
        r = ymax - (np.arange(TILE) + 0.5) * px
        X, Y = np.meshgrid(c, r)
        return tr.transform(X, Y)
    pos = np.linspace(0, TILE - 1, LATTICE)
    X, Y = np.meshgrid(xmin + (pos + 0.5) * px, ymax - (pos + 0.5) * px)
    lx, ly = tr.transform(X, Y)
    return _bilinear(np.asarray(lx)), _bilinear(np.asarray(ly))


def lattice_bounds(crs_wkt: str, z: int, x: int, y: int) -> tuple[float, float, float, float]:
    """The tile's box in ``crs_wkt`` from its lattice (densified edges), for a cheap overlap test."""
    xmin, ymin, xmax, ymax = tile_bounds(z, x, y)
    tr = transformer("EPSG:3857", crs_wkt)
    return tr.transform_bounds(xmin, ymin, xmax, ymax, densify_pts=LATTICE)


def local_pixel_size(mx: np.ndarray, my: np.ndarray) -> float:
    """The side (in mosaic CRS units) of a square of the area one pixel covers at the tile centre."""
    c = TILE // 2
    ax, ay = mx[c, c + 1] - mx[c, c], my[c, c + 1] - my[c, c]
    bx, by = mx[c + 1, c] - mx[c, c], my[c + 1, c] - my[c, c]
    return math.sqrt(abs(ax * by - ay * bx))


def choose_level(pixel: float, res0: float, nlevels: int) -> int:
    """The coarsest level whose cell (res0 · 2^level) is not larger than ``pixel``."""
    if not pixel > 0:
        return 0
    return int(np.clip(math.floor(math.log2(pixel / res0) + 1e-9), 0, nlevels - 1))


# -- the mosaic, as the viewer reads it --------------------------------------------------------------
@dataclass
class Layer:
    name: str
    grid: str                 # "base" or "morphology"
    dtype: str
    fill: float | int | None  # None: NaN
    per_direction: bool = False
    long_name: str = ""
    units: str = ""
    flags: dict[int, str] | None = None  # categorical layers: value -> meaning
    reduction: str = ""                  # how its overviews are made


@dataclass
class MosaicSource:
    """An opened mosaic: its CRS, the levels of its grids, its layers, and the reader behind them."""

    path: str
    crs_wkt: str
    epsg: int | None
    levels: dict[str, list[Grid]]   # grid -> its levels, level 0 first
    layers: dict[str, Layer]
    reader: object = field(repr=False, default=None)  # workers.mosaic.Mosaic
    directions: np.ndarray | None = None
    stamp: int = 0

    @property
    def grids(self) -> dict[str, Grid]:
        """Level 0 of each grid."""
        return {k: v[0] for k, v in self.levels.items()}

    def layer(self, name: str) -> Layer:
        if name not in self.layers:
            raise TileError(f"mosaic {self.path} has no layer {name!r} (it has: {', '.join(self.layers)})")
        return self.layers[name]

    def nlevels(self, grid: str) -> int:
        return len(self.levels[grid])

    def direction_index(self, direction: float | None) -> int:
        d = self.directions
        if d is None or len(d) == 0:
            raise OptionError("direction", f"mosaic {self.path} has no wind directions")
        if direction is None:
            return 0
        diff = np.abs((np.asarray(d, float) - direction + 180.0) % 360.0 - 180.0)
        i = int(np.argmin(diff))
        if diff[i] > 1e-6:
            raise OptionError("direction", f"no wind direction {direction:g}° in {self.path} (it has: "
                                           f"{', '.join(f'{v:g}' for v in d)})")
        return i


def _stamp(path: str) -> int:
    """Changes when the mosaic's metadata is rewritten (creation, consolidation at a job's end);
    0 for a mosaic behind a URL (its version then comes from the jobs alone)."""
    if "://" in str(path):
        return 0
    p = Path(path)
    best = 0
    for name in ("zarr.json", ".zmetadata", ".zattrs", ".zgroup"):
        try:
            best = max(best, (p / name).stat().st_mtime_ns)
        except (FileNotFoundError, NotADirectoryError):
            pass
    return best


def _grid(lv) -> Grid:
    a, _, c, _, e, f = lv.transform
    return Grid(float(c), float(f), float(a), int(lv.shape[0]), int(lv.shape[1]))


def open_source(path: str) -> MosaicSource:
    """Open the mosaic at ``path`` (a path or URL) with :class:`pointmill.workers.mosaic.Mosaic`."""
    from pointmill.workers.mosaic import Mosaic

    if "://" not in str(path) and not Path(path).exists():
        raise TileError(f"no mosaic at {path} (yet)")
    try:
        m = Mosaic.open(str(path))
        levels = {k: [_grid(lv) for lv in v] for k, v in m.grids.items()}
        infos = m.layers
    except PointmillError as exc:
        raise TileError(str(exc)) from None
    layers: dict[str, Layer] = {}
    for name, info in infos.items():
        at = dict(m.array(name, 0).attrs)
        flags = None
        if "flag_values" in at:
            meanings = str(at.get("flag_meanings", "")).split()
            flags = {int(v): (meanings[i] if i < len(meanings) else str(v)) for i, v in enumerate(at["flag_values"])}
        elif np.dtype(info.dtype).kind in "ui":
            flags = {0: "no", 1: "yes"}
        layers[name] = Layer(name, info.grid, info.dtype, info.nodata, per_direction=len(info.dims) == 3,
                             long_name=info.long_name or "", units=info.units or "", flags=flags,
                             reduction=info.reduction)
    directions = None if m.directions is None else np.asarray(m.directions, float)
    return MosaicSource(str(path), m.crs_wkt, m.epsg, levels, layers, m, directions, _stamp(path))


def level_grid(src: MosaicSource, grid: str, level: int) -> Grid:
    """The grid of ``level`` of ``grid`` (0 = full resolution): cells of res0 · 2^level."""
    return src.levels[grid][level]


def read_window(src: MosaicSource, layer: str, level: int, rows: tuple[int, int], cols: tuple[int, int],
                direction: int | None = None) -> np.ndarray:
    """Cells [r0, r1) x [c0, c1) of ``layer`` at overview ``level`` as float32, NaN where there is no data.

    For a per-direction layer, ``direction`` is the index of one wind direction; None reads
    them all (a leading axis).
    """
    src.layer(layer)
    (r0, r1), (c0, c1) = rows, cols
    r = src.reader.read(layer, level, window=(r0, r1, c0, c1), direction=direction)
    return np.asarray(r.data, dtype=np.float32)


class SourceCache:
    """Opened mosaics by path, reopened when their metadata stamp changes."""

    def __init__(self):
        self._d: dict[str, MosaicSource] = {}
        self._lock = threading.Lock()

    def get(self, path: str) -> MosaicSource:
        stamp = _stamp(path)
        src = self._d.get(path)
        if src is None or src.stamp != stamp:
            src = open_source(path)
            with self._lock:
                self._d[path] = src
        return src


# -- styles ---------------------------------------------------------------------------------------------
COLORMAPS = ("viridis", "magma", "plasma", "inferno", "cividis", "terrain", "gist_earth", "Greys_r", "YlOrRd",
             "YlGnBu", "Greens", "RdYlBu_r", "Spectral_r", "coolwarm")
HILLSHADE = "_hillshade"  # product suffix: dtm_hillshade, dsm_hillshade

# default colour map and range rule per layer: (cmap, fixed range or None, lower bound or None)
DEFAULT_STYLE: dict[str, tuple[str, tuple[float, float] | None, float | None]] = {
    "dsm": ("terrain", None, None),
    "dtm": ("terrain", None, None),
    "chm": ("viridis", None, 0.0),
    "building_height": ("magma", None, 0.0),
    "lambda_p": ("YlOrRd", (0.0, 1.0), None),
    "lambda_f": ("YlOrRd", None, 0.0),
    "lambda_f_mean": ("YlOrRd", None, 0.0),
    "wall_area_index": ("YlOrRd", None, 0.0),
    "veg_fraction": ("Greens", (0.0, 1.0), None),
    "nodata_fraction": ("Greys_r", (0.0, 1.0), None),
    "veg_height_mean": ("Greens", None, 0.0),
}
FLAG_COLOURS = {  # categorical layers: value -> RGBA
    "dtm_filled": {0: (26, 152, 80, 150), 1: (215, 48, 39, 255)},
    "building_mask": {0: (200, 200, 200, 70), 1: (228, 26, 28, 255)},
    "vegetation_mask": {0: (200, 200, 200, 70), 1: (77, 175, 74, 255)},
}
_DEFAULT_FLAG_COLOURS = {0: (200, 200, 200, 70), 1: (33, 102, 172, 255)}


def default_style(layer: Layer) -> tuple[str, tuple[float, float] | None, float | None]:
    if layer.name in DEFAULT_STYLE:
        return DEFAULT_STYLE[layer.name]
    if layer.name.startswith(("zd_", "z0_", "zh_")):
        return ("plasma", None, 0.0)
    return ("viridis", None, None)


_luts: dict[str, np.ndarray] = {}


def colormap_lut(name: str) -> np.ndarray:
    """(256, 4) uint8 RGBA table of a matplotlib colour map."""
    lut = _luts.get(name)
    if lut is None:
        import matplotlib

        try:
            cmap = matplotlib.colormaps[name]
        except KeyError:
            raise OptionError("cmap", f"unknown colour map {name!r} (for example: {', '.join(COLORMAPS)})") from None
        lut = cmap(np.linspace(0, 1, 256), bytes=True).astype(np.uint8)
        _luts[name] = lut
    return lut


def colormap_stops(name: str, n: int = 11) -> list[str]:
    lut = colormap_lut(name)
    idx = np.round(np.linspace(0, 255, n)).astype(int)
    return ["#%02x%02x%02x" % tuple(int(v) for v in lut[i, :3]) for i in idx]


def colourise(values: np.ndarray, cmap: str, vmin: float, vmax: float) -> np.ndarray:
    """RGBA uint8 of ``values``: matplotlib's ``cmap`` over [vmin, vmax]; NaN is fully transparent."""
    lut = colormap_lut(cmap)
    finite = np.isfinite(values)
    span = (vmax - vmin) or 1.0
    t = (np.where(finite, values, vmin) - vmin) / span
    idx = np.clip((t * 256).astype(np.int64), 0, 255)  # matplotlib's rule: int(t · N), clipped
    rgba = lut[idx]
    rgba[~finite] = 0
    return rgba


def colourise_flags(values: np.ndarray, colours: dict[int, tuple[int, int, int, int]]) -> np.ndarray:
    rgba = np.zeros(values.shape + (4,), np.uint8)
    for v, c in colours.items():
        rgba[values == v] = c
    return rgba


def hillshade(z: np.ndarray, res: float, azimuth: float = 315.0, altitude: float = 45.0,
              z_factor: float = 1.0) -> np.ndarray:
    """Lambertian hillshade in [0, 1] of a north-up grid of ``res`` cells; NaN where a neighbour is missing.

    Not matplotlib's ``LightSource`` (the quicklook's): it rescales each array to its own
    intensity range, so neighbouring XYZ tiles would not match."""
    if min(z.shape) < 2:
        return np.full(z.shape, np.nan, np.float32)
    gr, gx = np.gradient(z.astype(np.float64) * z_factor, res)  # gr: along rows, i.e. southwards
    slope = np.arctan(np.hypot(gx, gr))
    aspect = np.arctan2(gr, -gx)  # maths angle of the downslope direction (-dz/dx, -dz/dy_north)
    az = np.radians(360.0 - azimuth + 90.0)
    alt = np.radians(altitude)
    return np.clip(np.sin(alt) * np.cos(slope) + np.cos(alt) * np.sin(slope) * np.cos(az - aspect), 0, 1)


def encode_png(rgba: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, format="PNG", compress_level=2)
    return buf.getvalue()


EMPTY_PNG = encode_png(np.zeros((TILE, TILE, 4), np.uint8))


@dataclass(frozen=True)
class Style:
    cmap: str
    vmin: float
    vmax: float
    direction: int | None = None  # index into the mosaic's wind directions (per-direction layers)
    z_factor: float = 1.0

    def key(self):
        return (self.cmap, self.vmin, self.vmax, self.direction, self.z_factor)


def sample_tile(src: MosaicSource, layer: str, z: int, x: int, y: int, *, direction: int | None = None,
                hillshade_of: bool = False, z_factor: float = 1.0) -> tuple[np.ndarray | None, int]:
    """The (256, 256) float32 values of tile z/x/y (NaN = no data) and the overview level read; None if empty."""
    check_tile(z, x, y)
    lay = src.layer(layer)
    grid0 = src.grids[lay.grid]
    gx0, gy0, gx1, gy1 = grid0.bounds
    bx0, by0, bx1, by1 = lattice_bounds(src.crs_wkt, z, x, y)
    if bx0 > gx1 or bx1 < gx0 or by0 > gy1 or by1 < gy0:
        return None, 0
    mx, my = tile_coords(src.crs_wkt, z, x, y)
    level = choose_level(local_pixel_size(mx, my), grid0.res, src.nlevels(lay.grid))
    g = level_grid(src, lay.grid, level)
    row, col = g.index(mx, my)
    inside = (row >= 0) & (row < g.ny) & (col >= 0) & (col < g.nx)
    if not inside.any():
        return None, level
    pad = 1 if hillshade_of else 0
    ri, ci = row[inside], col[inside]
    r0, r1 = max(int(ri.min()) - pad, 0), min(int(ri.max()) + 1 + pad, g.ny)
    c0, c1 = max(int(ci.min()) - pad, 0), min(int(ci.max()) + 1 + pad, g.nx)
    win = read_window(src, layer, level, (r0, r1), (c0, c1), direction)
    if hillshade_of:
        win = hillshade(win, g.res, z_factor=z_factor).astype(np.float32)
    out = np.full((TILE, TILE), np.nan, np.float32)
    out[inside] = win[ri - r0, ci - c0]
    return out, level


def render_tile(src: MosaicSource, product: str, z: int, x: int, y: int, style: Style | None) -> bytes:
    """PNG bytes of tile z/x/y of ``product`` (a layer, or ``<dsm|dtm>_hillshade``)."""
    shade = product.endswith(HILLSHADE)
    layer = product[: -len(HILLSHADE)] if shade else product
    lay = src.layer(layer)
    if shade and (lay.grid != "base" or lay.flags is not None):
        raise TileError(f"no hillshade of {layer!r}: hillshades are made of the base-grid elevation layers")
    if lay.per_direction and (style is None or style.direction is None):
        raise OptionError("direction", f"layer {layer!r} has one band per wind direction: add ?direction=DEGREES")
    values, _ = sample_tile(src, layer, z, x, y, direction=style.direction if style else None,
                            hillshade_of=shade, z_factor=style.z_factor if style else 1.0)
    if values is None or not np.isfinite(values).any():
        return EMPTY_PNG
    if shade:
        grey = (np.nan_to_num(values) * 255).astype(np.uint8)
        rgba = np.dstack([grey, grey, grey, np.where(np.isfinite(values), 255, 0).astype(np.uint8)])
    elif lay.flags is not None:
        rgba = colourise_flags(values, FLAG_COLOURS.get(layer, _DEFAULT_FLAG_COLOURS))
    else:
        rgba = colourise(values, style.cmap, style.vmin, style.vmax)
    return encode_png(rgba)


def layer_range(src: MosaicSource, layer: str, direction: int | None = None) -> tuple[float, float]:
    """A default colour range: the layer's fixed range, or the 2nd-98th percentiles of its coarsest level."""
    lay = src.layer(layer)
    _, fixed, lower = default_style(lay)
    if fixed is not None:
        return fixed
    lev = src.nlevels(lay.grid) - 1
    g = level_grid(src, lay.grid, lev)
    v = read_window(src, layer, lev, (0, g.ny), (0, g.nx), direction if lay.per_direction else None)
    if lay.flags is not None:
        return (0.0, float(max(lay.flags)))
    v = v[np.isfinite(v)]
    if v.size == 0:
        return (0.0, 1.0)
    lo, hi = (float(q) for q in np.percentile(v, [2, 98]))
    if lower is not None:
        lo = lower
    if not hi > lo:
        hi = lo + 1.0
    return (lo, hi)


# -- point query --------------------------------------------------------------------------------------
def point_values(src: MosaicSource, x: float, y: float) -> dict:
    """Every layer's value at (x, y) in the mosaic CRS (None where there is no data)."""
    out: dict = {}
    where: dict = {}
    for name, lay in src.layers.items():
        g = src.grids[lay.grid]
        row, col = (int(v) for v in g.index(x, y))
        if not (0 <= row < g.ny and 0 <= col < g.nx):
            continue
        where[lay.grid] = {"row": row, "col": col}
        if lay.per_direction:
            vals = read_window(src, name, 0, (row, row + 1), (col, col + 1))[:, 0, 0]
            out[name] = {f"{d:g}": (None if not np.isfinite(val) else float(val))
                         for d, val in zip(src.directions, vals)}
        else:
            val = float(read_window(src, name, 0, (row, row + 1), (col, col + 1))[0, 0])
            out[name] = None if not np.isfinite(val) else val
    return {"values": out, "cells": where}


# -- cache ---------------------------------------------------------------------------------------------------
class TileCache:
    """An in-memory LRU of rendered tiles, bounded in bytes; keys carry the mosaic's version, and a
    new version of a mosaic drops its older tiles."""

    def __init__(self, max_bytes: int = 128 << 20):
        self.max_bytes = max_bytes
        self._d: OrderedDict = OrderedDict()
        self._bytes = 0
        self._versions: dict[str, str] = {}
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key):
        with self._lock:
            v = self._d.get(key)
            if v is None:
                self.misses += 1
                return None
            self._d.move_to_end(key)
            self.hits += 1
            return v

    def put(self, key, value: bytes) -> None:
        with self._lock:
            old = self._d.pop(key, None)
            if old is not None:
                self._bytes -= len(old)
            self._d[key] = value
            self._bytes += len(value)
            while self._bytes > self.max_bytes and self._d:
                _, v = self._d.popitem(last=False)
                self._bytes -= len(v)

    def set_version(self, mosaic: str, version: str) -> None:
        """Record ``mosaic``'s current version; tiles of its other versions are dropped."""
        with self._lock:
            if self._versions.get(mosaic) == version:
                return
            self._versions[mosaic] = version
            stale = [k for k in self._d if k[0] == mosaic and k[1] != version]
            for k in stale:
                self._bytes -= len(self._d.pop(k))

    def __len__(self):
        return len(self._d)

    @property
    def nbytes(self) -> int:
        return self._bytes


class TTLMemo:
    """Memoise a function of one key for ``ttl`` seconds (mosaic versions, layer ranges)."""

    def __init__(self, fn, ttl: float, clock=time.monotonic):
        self.fn, self.ttl, self.clock = fn, ttl, clock
        self._d: dict = {}

    def __call__(self, key):
        now = self.clock()
        hit = self._d.get(key)
        if hit is not None and now - hit[0] < self.ttl:
            return hit[1]
        val = self.fn(key)
        self._d[key] = (now, val)
        return val
