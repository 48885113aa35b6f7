"""Choosing and applying coordinate operations, without silent approximations.

:func:`plan_transform` chooses each source CRS's operation once, when a job is prepared, and
refuses ballpark vertical shifts, naming the missing grid; workers apply the picklable
:class:`TransformPlan` it returns. Heights follow the CRSs' units. See DESIGN.md.
"""
from __future__ import annotations

import math
import os
import threading
import warnings as warnings_mod
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pyproj
import pyproj.enums
from pyproj.transformer import TransformerGroup

from .crs import crs_label, horizontal_part, vertical_part
from pointmill.errors import CRSError, OptionError

__all__ = ["TransformPlan", "plan_transform", "apply_transform", "transform_bounds", "helmert_pipeline",
           "add_grid_dir", "HELMERT_KEYS"]

HELMERT_KEYS = ("tx", "ty", "tz", "rx", "ry", "rz", "s", "convention")
_CONVENTIONS = ("position_vector", "coordinate_frame")
_WKT = "WKT2_2019"


@dataclass(frozen=True)
class TransformPlan:
    """A chosen transformation from a file's CRS to the mosaic CRS. Picklable; cheap to ship."""

    src_wkt: str
    dst_wkt: str
    noop: bool
    pipeline: str | None
    description: str
    accuracy: float | None  # metres; None when unknown
    vertical: bool  # whether heights are changed (datum shift, unit change or Helmert)
    warnings: tuple[str, ...] = ()
    grid_dir: str | None = None

    def transformer(self) -> pyproj.Transformer:
        """The operation as a Transformer, built once per process and thread."""
        if self.pipeline is None:
            raise CRSError("a no-op transform plan has no transformer")
        return _transformer(self.pipeline, self.grid_dir, threading.get_ident())

    def source_bounds(self, bounds, densify: int = 21, pad: float = 1e-3) -> tuple[float, float, float, float]:
        """The box (xmin, ymin, xmax, ymax; target CRS) carried back into the source CRS by the inverse
        of this very operation, edges densified, grown by ``pad`` of its size on each side.

        What a reader selects points with before transforming them; the exact box test follows in
        the target CRS, so the pad only makes sure no point near an edge is missed.
        """
        b = [float(v) for v in bounds]
        xmin, ymin, xmax, ymax = (b[0], b[1], b[3], b[4]) if len(b) == 6 else b
        if self.noop:
            return xmin, ymin, xmax, ymax
        out = self.transformer().transform_bounds(xmin, ymin, xmax, ymax, densify_pts=densify,
                                                  direction=pyproj.enums.TransformDirection.INVERSE)
        if not all(math.isfinite(v) for v in out):
            raise CRSError(f"bounds {(xmin, ymin, xmax, ymax)} cannot be carried back with {self.description!r}")
        x0, y0, x1, y1 = (float(v) for v in out)
        px, py = pad * (x1 - x0), pad * (y1 - y0)
        return x0 - px, y0 - py, x1 + px, y1 + py

    def summary(self) -> dict:
        """What the job report records for this source CRS."""
        return {"source_crs": crs_label(pyproj.CRS.from_wkt(self.src_wkt)),
                "target_crs": crs_label(pyproj.CRS.from_wkt(self.dst_wkt)),
                "noop": self.noop, "operation": self.description, "accuracy_m": self.accuracy,
                "vertical": self.vertical, "pipeline": self.pipeline, "warnings": list(self.warnings)}


def add_grid_dir(grid_dir) -> None:
    """Make PROJ look for grids in ``grid_dir`` too (idempotent)."""
    if grid_dir is None:
        return
    grid_dir = os.fspath(grid_dir)
    if not os.path.isdir(grid_dir):
        raise OptionError("grid_dir", f"{grid_dir!r} is not a directory")
    current = pyproj.datadir.get_data_dir().split(os.pathsep)
    if os.path.abspath(grid_dir) not in [os.path.abspath(p) for p in current]:
        pyproj.datadir.append_data_dir(grid_dir)


@lru_cache(maxsize=256)
def _transformer(pipeline: str, grid_dir: str | None, _thread: int) -> pyproj.Transformer:
    if grid_dir is not None:
        add_grid_dir(grid_dir)
    return pyproj.Transformer.from_pipeline(pipeline)


@lru_cache(maxsize=256)
def _crs(text: str) -> pyproj.CRS:
    try:
        return pyproj.CRS.from_user_input(text)
    except pyproj.exceptions.CRSError as exc:
        raise CRSError(f"not a CRS PROJ understands: {text[:120]!r} ({exc})") from None


# --------------------------------------------------------------------------------------------
# heights: datums and units
# --------------------------------------------------------------------------------------------

def _vertical_datum(crs: pyproj.CRS) -> tuple[str, str] | None:
    """('gravity', datum) for a compound/vertical CRS, ('ellipsoidal', datum) for 3D/geocentric, else None."""
    v = vertical_part(crs)
    if v is not None:
        return ("gravity", v.datum.name if v.datum is not None else v.name)
    h = horizontal_part(crs)
    if h.is_geocentric or len(h.axis_info) == 3:
        return ("ellipsoidal", h.datum.name if h.datum is not None else h.name)
    return None


def _z_factor(crs: pyproj.CRS) -> tuple[float, str, bool]:
    """(metres per z unit, unit name, assumed) for the heights of ``crs``."""
    v = vertical_part(crs)
    if v is not None and v.axis_info:
        a = v.axis_info[0]
        return float(a.unit_conversion_factor), a.unit_name, False
    h = horizontal_part(crs)
    if len(h.axis_info) == 3:
        a = h.axis_info[2]
        return float(a.unit_conversion_factor), a.unit_name, False
    if h.is_projected and h.axis_info and h.axis_info[0].unit_name not in ("metre", "meter"):
        a = h.axis_info[0]
        return float(a.unit_conversion_factor), a.unit_name, True
    return 1.0, "metre", h.is_projected is False and not h.is_geocentric


def _with_z_scale(pipeline: str, factor: float) -> str:
    step = f"+step +proj=affine +s33={factor!r}"
    p = pipeline.strip()
    if p.startswith("+proj=pipeline") or p.startswith("proj=pipeline"):
        return f"{p} {step}"
    return f"+proj=pipeline +step {p} {step}"


# --------------------------------------------------------------------------------------------
# Helmert
# --------------------------------------------------------------------------------------------

def _steps(pipeline: str) -> str:
    """The '+step ...' part of a PROJ pipeline string, or '+step <op>' for a single operation."""
    p = pipeline.strip()
    for head in ("+proj=pipeline", "proj=pipeline"):
        if p.startswith(head):
            return p[len(head):].strip()
    if p in ("+proj=noop", "proj=noop"):
        return ""
    return "+step " + p


def _check_helmert(helmert: dict) -> dict:
    if not isinstance(helmert, dict):
        raise OptionError("helmert", "must be a table with tx, ty, tz, rx, ry, rz, s and convention")
    unknown = sorted(set(helmert) - set(HELMERT_KEYS))
    if unknown:
        raise OptionError(f"helmert.{unknown[0]}", f"unknown Helmert parameter; expected {', '.join(HELMERT_KEYS)}")
    conv = helmert.get("convention")
    if conv not in _CONVENTIONS:
        raise OptionError("helmert.convention", f"must be stated explicitly as one of {_CONVENTIONS}, got {conv!r}")
    out = {"convention": conv}
    for k in HELMERT_KEYS[:-1]:
        v = helmert.get(k, 0.0)
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise OptionError(f"helmert.{k}", f"must be a number, got {v!r}") from None
        if not math.isfinite(v):
            raise OptionError(f"helmert.{k}", f"must be finite, got {v!r}")
        out[k] = v
    return out


def _ellps(crs: pyproj.CRS) -> str:
    e = crs.ellipsoid
    if e is None:
        raise CRSError(f"{crs_label(crs)} has no ellipsoid; a Helmert transformation needs one")
    return f"+a={e.semi_major_metre!r} +b={e.semi_minor_metre!r}"


def helmert_pipeline(src: pyproj.CRS, dst: pyproj.CRS, helmert: dict) -> str:
    """PROJ pipeline: src -> geocentric (src datum) -> 7-parameter Helmert -> geocentric (dst datum) -> dst.

    tx, ty, tz in metres; rx, ry, rz in arc-seconds; s in ppm; convention 'position_vector' (EPSG 1033)
    or 'coordinate_frame' (EPSG 1032). Heights are handled as ellipsoidal heights.
    """
    h = _check_helmert(helmert)
    src_h, dst_h = horizontal_part(src), horizontal_part(dst)
    parts = []
    if not src_h.is_geocentric:
        parts.append(_steps(pyproj.Transformer.from_crs(src_h, src_h.geodetic_crs, always_xy=True).to_proj4()))
        parts.append(f"+step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart {_ellps(src_h)}")
    parts.append(f"+step +proj=helmert +x={h['tx']!r} +y={h['ty']!r} +z={h['tz']!r} +rx={h['rx']!r} "
                 f"+ry={h['ry']!r} +rz={h['rz']!r} +s={h['s']!r} +convention={h['convention']}")
    if not dst_h.is_geocentric:
        parts.append(f"+step +inv +proj=cart {_ellps(dst_h)} +step +proj=unitconvert +xy_in=rad +xy_out=deg")
        parts.append(_steps(pyproj.Transformer.from_crs(dst_h.geodetic_crs, dst_h, always_xy=True).to_proj4()))
    return "+proj=pipeline " + " ".join(p for p in parts if p)


# --------------------------------------------------------------------------------------------
# planning
# --------------------------------------------------------------------------------------------

def _aoi(src: pyproj.CRS, bounds) -> pyproj.aoi.AreaOfInterest | None:
    if bounds is None:
        return None
    b = [float(v) for v in bounds]
    xmin, ymin, xmax, ymax = (b[0], b[1], b[3], b[4]) if len(b) == 6 else b
    h = horizontal_part(src)
    try:
        if h.is_geographic:
            w, s, e, n = xmin, ymin, xmax, ymax
        else:
            t = pyproj.Transformer.from_crs(h, h.geodetic_crs, always_xy=True)
            w, s, e, n = t.transform_bounds(xmin, ymin, xmax, ymax, densify_pts=5)
    except pyproj.exceptions.ProjError:
        return None
    if not all(math.isfinite(v) for v in (w, s, e, n)):
        return None
    return pyproj.aoi.AreaOfInterest(west_lon_degree=w, south_lat_degree=s, east_lon_degree=e, north_lat_degree=n)


def _sample_point(src: pyproj.CRS, bounds) -> tuple[float, float] | None:
    if bounds is not None:
        b = [float(v) for v in bounds]
        xmin, ymin, xmax, ymax = (b[0], b[1], b[3], b[4]) if len(b) == 6 else b
        return 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    h = horizontal_part(src)
    a = h.area_of_use
    if a is None:
        return None
    lon, lat = 0.5 * (a.west + a.east), 0.5 * (a.south + a.north)
    if a.east < a.west:
        lon = ((a.west + a.east + 360.0) / 2.0 + 180.0) % 360.0 - 180.0
    if h.is_geographic:
        return lon, lat
    if h.is_geocentric:
        return None
    t = pyproj.Transformer.from_crs(h.geodetic_crs, h, always_xy=True)
    x, y = t.transform(lon, lat)
    return (x, y) if math.isfinite(x) and math.isfinite(y) else None


def _is_ballpark_vertical(t: pyproj.Transformer) -> bool:
    d = (t.description or "").lower()
    return "ballpark vertical" in d or "without ellipsoid height to vertical height correction" in d


def _has_ballpark(t: pyproj.Transformer) -> bool:
    if "ballpark" in (t.description or "").lower():
        return True
    try:
        return bool(pyproj.crs.CoordinateOperation.from_json(t.to_json()).has_ballpark_transformation)
    except pyproj.exceptions.CRSError:
        return False


def _grids_of(ops) -> list[tuple[str, str]]:
    seen = {}
    for op in ops:
        for g in op.grids:
            if not g.available:
                seen.setdefault(g.short_name, g.url or g.full_name or "")
    return list(seen.items())


def _where_grids_go(grid_dir) -> str:
    if grid_dir is not None:
        return f"put it in the grid directory {os.fspath(grid_dir)!r} (the grid_dir setting)"
    dirs = pyproj.datadir.get_data_dir()
    return (f"put it in a directory named by the grid_dir setting, or in the PROJ data directory "
            f"({dirs}; or a directory listed in the PROJ_DATA environment variable, or "
            f"{pyproj.datadir.get_user_data_dir()})")


def plan_transform(src_wkt: str, dst_wkt: str, *, grid_dir=None, cell: float | None = None,
                   helmert: dict | None = None, bounds=None) -> TransformPlan:
    """Choose the operation from ``src_wkt`` to ``dst_wkt``; see :func:`_plan_transform`.

    Called once per source CRS when a job is prepared (``service.job.prepare_job``); workers never
    call it, they apply the plan they are given. Results are memoised per process.
    """
    key_h = None if helmert is None else tuple(sorted((str(k), str(v)) for k, v in dict(helmert).items()))
    key_b = None if bounds is None else tuple(float(v) for v in bounds)
    gd = None if grid_dir is None else os.fspath(grid_dir)
    if helmert is not None:
        _check_helmert(helmert)  # errors name the field, before any caching
    return _plan_cached(str(src_wkt), str(dst_wkt), gd, None if cell is None else float(cell), key_h, key_b,
                        helmert)


class _Unhashed:
    """Carries the helmert dict through lru_cache without taking part in the key."""

    __slots__ = ("value",)

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _Unhashed)


def _plan_cached(src, dst, gd, cell, key_h, key_b, helmert):
    return _plan_memo(src, dst, gd, cell, key_h, key_b, _Unhashed(helmert))


@lru_cache(maxsize=1024)
def _plan_memo(src, dst, gd, cell, key_h, key_b, helmert_box):
    return _plan_transform(src, dst, grid_dir=gd, cell=cell, helmert=helmert_box.value, bounds=key_b)


def _plan_transform(src_wkt: str, dst_wkt: str, *, grid_dir=None, cell: float | None = None,
                    helmert: dict | None = None, bounds=None) -> TransformPlan:
    """Choose the operation from ``src_wkt`` to ``dst_wkt`` (any CRS text PROJ accepts).

    ``grid_dir`` adds a local grid directory; ``cell`` (mosaic cell size, metres) makes operations
    less accurate than one cell produce a warning; ``helmert`` replaces PROJ's choice by a user
    7-parameter Helmert (see :func:`helmert_pipeline`); ``bounds`` (source CRS) narrows the choice to
    operations valid there. Raises CRSError when heights would need a vertical transformation that
    is only available as a ballpark (grid missing): the message names the grid and where to put it.
    """
    add_grid_dir(grid_dir)
    gd = None if grid_dir is None else os.fspath(grid_dir)
    src, dst = _crs(src_wkt), _crs(dst_wkt)
    s_wkt, d_wkt = src.to_wkt(_WKT), dst.to_wkt(_WKT)
    warnings: list[str] = []
    if helmert is not None:
        pipe = helmert_pipeline(src, dst, helmert)
        h = _check_helmert(helmert)
        desc = (f"user 7-parameter Helmert ({h['convention']}): tx={h['tx']} ty={h['ty']} tz={h['tz']} m, "
                f"rx={h['rx']} ry={h['ry']} rz={h['rz']} arc-seconds, s={h['s']} ppm")
        warnings.append("user Helmert transformation: heights are treated as ellipsoidal heights")
        return TransformPlan(s_wkt, d_wkt, False, pipe, desc, None, True, tuple(warnings), gd)

    if src.equals(dst, ignore_axis_order=True):
        return TransformPlan(s_wkt, d_wkt, True, None, "same CRS: no transformation", 0.0, False, (), gd)

    vs, vd = _vertical_datum(src), _vertical_datum(dst)
    need_vertical = vs is not None and vd is not None and vs != vd
    if vs is not None and vd is None:
        warnings.append(f"target CRS {crs_label(dst)} has no vertical component: heights keep the source vertical "
                        f"datum ({vs[1]})")
    elif vs is None and vd is not None:
        warnings.append(f"source CRS {crs_label(src)} has no vertical component: heights are taken to be already "
                        f"in the target vertical datum ({vd[1]})")

    with warnings_mod.catch_warnings():  # "best transformation is not available": handled below, with the grid named
        warnings_mod.filterwarnings("ignore", message="Best transformation is not available", category=UserWarning)
        group = TransformerGroup(src, dst, always_xy=True, area_of_interest=_aoi(src, bounds))
    sample = _sample_point(src, bounds)
    chosen = None
    rejected = []
    for t in group.transformers:
        if need_vertical:
            if _is_ballpark_vertical(t):
                rejected.append(t.description)
                continue
            if sample is not None:
                _, _, z1 = t.transform(sample[0], sample[1], 100.0)
                if math.isfinite(z1) and abs(z1 - 100.0 * _z_factor(src)[0] / _z_factor(dst)[0]) < 1e-9:
                    rejected.append(t.description + " (leaves heights unchanged)")
                    continue
        chosen = t
        break

    if chosen is None:
        if need_vertical:
            grids = _grids_of(group.unavailable_operations)
            what = (f"heights in {crs_label(src)} ({vs[1]}) must be transformed to {crs_label(dst)} ({vd[1]}), "
                    f"but PROJ only offers a ballpark vertical transformation that leaves heights unchanged")
            if grids:
                names = ", ".join(f"{n} ({u})" if u else n for n, u in grids)
                raise CRSError(f"{what}. The geoid/vertical grid needed is not available locally: {names}. "
                               f"Download it and {_where_grids_go(grid_dir)}.")
            raise CRSError(f"{what}. PROJ knows no grid-based transformation between these vertical datums; "
                           f"give a mosaic CRS with the same vertical datum or assign the files a CRS.")
        grids = _grids_of(group.unavailable_operations)
        extra = f" (grids not available: {', '.join(n for n, _ in grids)}; {_where_grids_go(grid_dir)})" if grids else ""
        raise CRSError(f"PROJ finds no usable transformation from {crs_label(src)} to {crs_label(dst)}{extra}")

    pipe = chosen.to_proj4()
    if not pipe:
        pipe = chosen.to_json()
    acc = chosen.accuracy
    accuracy = None if acc is None or acc < 0 else float(acc)
    desc = chosen.description or chosen.name or "unnamed operation"
    if _has_ballpark(chosen) and not need_vertical:
        warnings.append(f"operation {desc!r} is a ballpark transformation (accuracy unknown, can be metres off)")
    if accuracy is None and pipe.strip() not in ("+proj=noop", "proj=noop"):
        warnings.append(f"operation {desc!r} has unknown accuracy")
    if cell is not None and accuracy is not None and accuracy > cell:
        warnings.append(f"operation {desc!r} from {crs_label(src)} to {crs_label(dst)} is accurate to only "
                        f"{accuracy:g} m, worse than the {cell:g} m cell size")
    better = [op for op in group.unavailable_operations
              if op.accuracy is not None and op.accuracy >= 0 and (accuracy is None or op.accuracy < accuracy)]
    if better:
        grids = _grids_of(better)
        if grids:
            warnings.append(f"a more accurate operation ({better[0].name}, {better[0].accuracy:g} m) needs grid(s) "
                            f"{', '.join(n for n, _ in grids[:5])}; {_where_grids_go(grid_dir)}")
    if rejected:
        warnings.append("refused ballpark vertical operation(s): " + "; ".join(rejected[:3]))

    vertical = need_vertical
    # heights PROJ passes through unchanged but whose units differ
    zs, zs_unit, zs_assumed = _z_factor(src)
    zd, zd_unit, _ = _z_factor(dst)
    if not need_vertical and not math.isclose(zs, zd, rel_tol=1e-12) and not pipe.lstrip().startswith("{"):
        test_pt = sample if sample is not None else (0.0, 0.0)
        _, _, z1 = chosen.transform(test_pt[0], test_pt[1], 100.0)
        if math.isfinite(z1) and abs(z1 - 100.0) < 1e-9:
            pipe = _with_z_scale(pipe, zs / zd)
            vertical = True
            note = " (assumed: the source CRS has no vertical unit, so heights are taken to be in its horizontal unit)" \
                if zs_assumed else ""
            warnings.append(f"heights converted from {zs_unit} to {zd_unit}{note}")
    noop = pipe.strip() in ("+proj=noop", "proj=noop")
    return TransformPlan(s_wkt, d_wkt, noop, None if noop else pipe, desc, accuracy, vertical, tuple(warnings), gd)


# --------------------------------------------------------------------------------------------
# applying
# --------------------------------------------------------------------------------------------

def _as_f64(a):
    a = np.asarray(a)
    if a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.ascontiguousarray(a, dtype=np.float64)


def apply_transform(plan: TransformPlan, x, y, z):
    """Transform absolute float64 coordinates with ``plan``; in place when the inputs are float64 arrays.

    Raises CRSError if any point falls outside what the operation covers (e.g. outside a geoid grid),
    rather than returning infinite coordinates.
    """
    x, y = _as_f64(x), _as_f64(y)
    z = None if z is None else _as_f64(z)
    if plan.noop or x.size == 0:
        return x, y, z
    t = plan.transformer()
    if z is None:
        t.transform(x, y, inplace=True)
        bad = ~(np.isfinite(x) & np.isfinite(y))
    else:
        t.transform(x, y, z, inplace=True)
        bad = ~(np.isfinite(x) & np.isfinite(y) & np.isfinite(z))
    if bad.any():
        raise CRSError(f"{int(bad.sum())} of {x.size} points could not be transformed with {plan.description!r} "
                       f"(outside the operation's area or grid coverage)")
    return x, y, z


@lru_cache(maxsize=256)
def _bounds_transformer(src_wkt: str, dst_wkt: str) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs(horizontal_part(_crs(src_wkt)), horizontal_part(_crs(dst_wkt)), always_xy=True)


def transform_bounds(src_wkt: str, dst_wkt: str, bounds, densify: int = 21) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) in ``dst`` of a box in ``src``, densifying each edge with ``densify`` points.

    ``bounds`` is (xmin, ymin, xmax, ymax) or (xmin, ymin, zmin, xmax, ymax, zmax). Horizontal only.
    """
    b = [float(v) for v in bounds]
    xmin, ymin, xmax, ymax = (b[0], b[1], b[3], b[4]) if len(b) == 6 else b
    src, dst = _crs(src_wkt), _crs(dst_wkt)
    if horizontal_part(src).equals(horizontal_part(dst), ignore_axis_order=True):
        return xmin, ymin, xmax, ymax
    out = _bounds_transformer(src_wkt, dst_wkt).transform_bounds(xmin, ymin, xmax, ymax, densify_pts=densify)
    if not all(math.isfinite(v) for v in out):
        raise CRSError(f"bounds {tuple(bounds)} cannot be transformed from {crs_label(src)} to {crs_label(dst)}")
    return tuple(float(v) for v in out)
