"""The CRS of a LiDAR file from its header (WKT and GeoTIFF VLRs), and whether it fits the coordinates.

:func:`crs_from_header` returns one :class:`FileCRS`: the CRS as WKT2 when usable, otherwise
the reason why not, in words a user can act on. Header data only; see DESIGN.md.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import lru_cache

import pyproj

from pointmill.errors import CRSError

from .geotiff import geotiff_signature, parse_geotiff
from .geotiff import unit_of as _unit_of

__all__ = ["FileCRS", "crs_from_header", "check_plausible", "file_crs_from_user", "parse_user_crs",
           "horizontal_part", "vertical_part", "outside_area_of_use", "misplaced_files"]

_WKT = "WKT2_2019"


@dataclass(frozen=True)
class FileCRS:
    """What a file says about its CRS, and whether that can be used.

    ``wkt`` is WKT2_2019 of the CRS that will be used (compound when the file has a vertical part);
    ``problem`` is None when it can be used and otherwise says why not (the file is quarantined).
    """

    wkt: str | None
    epsg: int | None
    source: str  # "wkt-vlr" | "geotiff-vlr" | "assumed" | "assigned" | "none"
    problem: str | None
    warnings: tuple[str, ...] = ()
    horizontal_unit: str | None = None
    vertical_unit: str | None = None

    @property
    def usable(self) -> bool:
        return self.wkt is not None and self.problem is None

    @property
    def crs(self) -> pyproj.CRS | None:
        return None if self.wkt is None else _crs_from_wkt(self.wkt)

    @property
    def label(self) -> str:
        """Short human label: 'EPSG:2154', 'EPSG:2991+6360' or the CRS name."""
        if self.epsg is not None:
            return f"EPSG:{self.epsg}"
        if self.wkt is None:
            return "none"
        return crs_label(_crs_from_wkt(self.wkt))


@lru_cache(maxsize=512)
def _crs_from_wkt(wkt: str) -> pyproj.CRS:
    return pyproj.CRS.from_wkt(wkt)


def crs_label(crs: pyproj.CRS) -> str:
    code = crs.to_epsg()
    if code is not None:
        return f"EPSG:{code}"
    if crs.is_compound:
        codes = [s.to_epsg() for s in crs.sub_crs_list]
        if all(c is not None for c in codes):
            return "EPSG:" + "+".join(str(c) for c in codes)
    return crs.name


def horizontal_part(crs: pyproj.CRS) -> pyproj.CRS:
    """The horizontal (geodetic or projected) component of a CRS; unwraps bound and compound CRSs."""
    if crs.is_bound:
        crs = crs.source_crs
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if not sub.is_vertical:
                return horizontal_part(sub)
    return crs


def vertical_part(crs: pyproj.CRS) -> pyproj.CRS | None:
    """The vertical component of a compound CRS, or None."""
    if crs.is_bound:
        crs = crs.source_crs
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if sub.is_vertical:
                return sub.source_crs if sub.is_bound else sub
    if crs.is_vertical:
        return crs
    return None


def _epsg_of(crs: pyproj.CRS) -> int | None:
    try:
        return crs.to_epsg()
    except pyproj.exceptions.CRSError:  # pragma: no cover - defensive
        return None


# --------------------------------------------------------------------------------------------
# plausibility
# --------------------------------------------------------------------------------------------

def _xy_bounds(bounds) -> tuple[float, float, float, float, float | None, float | None]:
    b = [float(v) for v in bounds]
    if len(b) == 6:
        return b[0], b[1], b[3], b[4], b[2], b[5]
    if len(b) == 4:
        return b[0], b[1], b[2], b[3], None, None
    raise ValueError(f"bounds must have 4 (xmin, ymin, xmax, ymax) or 6 (xmin, ymin, zmin, xmax, ymax, zmax) "
                     f"values, got {len(b)}")


_EARTH_R_MIN = 6_335_000.0  # polar radius minus ocean trenches, with margin
_EARTH_R_MAX = 6_400_000.0  # equatorial radius plus the highest mountains, with margin


@dataclass(frozen=True)
class _Info:
    """What is needed per distinct CRS, computed once (parsing and identifying CRSs is slow)."""

    crs: pyproj.CRS
    wkt2: str
    epsg: int | None
    label: str
    kind: str  # geocentric | geographic | projected | other
    hunit: str | None
    vunit: str | None
    to_geo: pyproj.Transformer | None  # projected -> its geographic CRS
    aou: tuple | None  # (west, south, east, north, name)


def _info_of(crs: pyproj.CRS) -> _Info:
    h = horizontal_part(crs)
    v = vertical_part(crs)
    kind = ("geocentric" if h.is_geocentric else "geographic" if h.is_geographic else
            "projected" if h.is_projected else "other")
    to_geo = pyproj.Transformer.from_crs(h, h.geodetic_crs, always_xy=True) if kind == "projected" else None
    a = h.area_of_use
    return _Info(crs=crs, wkt2=crs.to_wkt(_WKT), epsg=_epsg_of(crs), label=crs_label(crs), kind=kind,
                 hunit=_unit_of(h), vunit=_unit_of(v) if v is not None else None, to_geo=to_geo,
                 aou=None if a is None else (a.west, a.south, a.east, a.north, a.name))


@lru_cache(maxsize=1024)
def _info_for_text(text: str) -> _Info:
    return _info_of(pyproj.CRS.from_user_input(text))


def check_plausible(crs: pyproj.CRS, bounds) -> str | None:
    """Why ``crs`` cannot describe coordinates within ``bounds``, or None when it can.

    ``bounds`` is (xmin, ymin, xmax, ymax) or the LAS header order (xmin, ymin, zmin, xmax, ymax, zmax),
    in the file's own units, x = easting / longitude, y = northing / latitude.
    """
    return _check(_info_for_text(crs.to_wkt(_WKT)), bounds)


def _check(info: _Info, bounds) -> str | None:
    xmin, ymin, xmax, ymax, zmin, zmax = _xy_bounds(bounds)
    if not all(math.isfinite(v) for v in (xmin, ymin, xmax, ymax)):
        return f"bounds are not finite: {bounds}"
    if info.kind == "geocentric":
        if zmin is None:
            return None
        radii = [math.sqrt(x * x + y * y + z * z) for x in (xmin, xmax) for y in (ymin, ymax) for z in (zmin, zmax)]
        rmin, rmax = min(radii), max(radii)
        if rmin < _EARTH_R_MIN or rmax > _EARTH_R_MAX:
            hint = ""
            if _looks_projected(xmin, ymin, xmax, ymax):
                hint = " The numbers look like projected easting/northing metres (a wrong tag)."
            return (f"CRS is geocentric ({info.label}, Earth-centred X/Y/Z) but the coordinates lie "
                    f"{rmin / 1000:.0f}-{rmax / 1000:.0f} km from the Earth's centre, not ~6357-6378 km.{hint}")
        return None
    if info.kind == "geographic":
        if xmin < -180.0001 or xmax > 360.0001 or ymin < -90.0001 or ymax > 90.0001:
            return (f"CRS is geographic ({info.label}, degrees) but the coordinates "
                    f"x {xmin:.6g}..{xmax:.6g}, y {ymin:.6g}..{ymax:.6g} are outside longitude ±180 / latitude ±90.")
        return None
    if info.kind == "projected":
        if (abs(xmin) <= 360 and abs(xmax) <= 360 and abs(ymin) <= 90 and abs(ymax) <= 90
                and xmax - xmin <= 5 and ymax - ymin <= 5):
            return (f"CRS is projected ({info.label}) but the coordinates x {xmin:.6g}..{xmax:.6g}, "
                    f"y {ymin:.6g}..{ymax:.6g} look like degrees of longitude/latitude.")
        return _check_area_of_use(info, xmin, ymin, xmax, ymax)
    return None


def _looks_projected(xmin, ymin, xmax, ymax) -> bool:
    return (max(abs(xmin), abs(xmax)) < 5e7 and max(abs(ymin), abs(ymax)) < 5e7
            and (xmax - xmin) < 1e6 and (ymax - ymin) < 1e6)


def _centre_lonlat(info: _Info, xmin, ymin, xmax, ymax):
    xs = [xmin, xmax, xmin, xmax, 0.5 * (xmin + xmax)]
    ys = [ymin, ymin, ymax, ymax, 0.5 * (ymin + ymax)]
    return info.to_geo.transform(xs, ys, errcheck=True)


def _check_area_of_use(info: _Info, xmin, ymin, xmax, ymax) -> str | None:
    try:
        lon, lat = _centre_lonlat(info, xmin, ymin, xmax, ymax)
    except pyproj.exceptions.ProjError as exc:
        return f"coordinates cannot be inverse-projected with {info.label}: {exc}"
    if not all(math.isfinite(v) for v in list(lon) + list(lat)) or max(abs(v) for v in lat) > 90:
        return f"coordinates do not map to a place on Earth in {info.label}"
    if info.aou is None:
        return None
    clon, clat = lon[-1], lat[-1]
    west, south, east, north, name = info.aou
    if east < west:  # area crosses the antimeridian
        east += 360.0
        if clon < west:
            clon += 360.0
    width, height = east - west, north - south
    mlon, mlat = max(3.0, 0.5 * width), max(3.0, 0.5 * height)
    dlon = max(west - clon, clon - east, 0.0)
    dlat = max(south - clat, clat - north, 0.0)
    if dlon > mlon or dlat > mlat:
        w0, s0, e0, n0, _ = info.aou
        return (f"coordinates map to lon {lon[-1]:.3f}, lat {clat:.3f} in {info.label}, far outside its area of "
                f"use ({name}: lon {w0:.2f}..{e0:.2f}, lat {s0:.2f}..{n0:.2f}); "
                f"the tag probably does not match the coordinates")
    return None


def outside_area_of_use(crs_text: str, lonlat_boxes) -> list[str | None]:
    """Per lon/lat box (lon0, lat0, lon1, lat1): why data there cannot go into a mosaic in ``crs_text``,
    or None when it can.

    A file whose own CRS tag is plausible may still be tagged wrongly: EPSG:32631 on Lambert-93
    coordinates maps to the North Sea at lat 56.6°, inside UTM 31N's area of use, and
    reprojected into a Lambert-93 mosaic lands 1,455 km north of France. Its lon/lat box gives
    it away: its centre must lie within the mosaic CRS's area of use, give or take max(1°, 10 %
    of the area's height) in latitude and max(3°, half its width) in longitude (generous:
    national mosaics use a UTM zone far beyond its 6°, as Norway does EPSG:25833).
    """
    info = _info_for_text(str(crs_text))
    aou = info.aou if info.kind == "projected" else None
    out: list[str | None] = []
    for box in lonlat_boxes:
        if aou is None or box is None:
            out.append(None)
            continue
        lo0, la0, lo1, la1 = (float(v) for v in box)
        if not all(math.isfinite(v) for v in (lo0, la0, lo1, la1)):
            out.append("its footprint cannot be placed in longitude/latitude")
            continue
        clon, clat = 0.5 * (lo0 + lo1), 0.5 * (la0 + la1)
        west, south, east, north, name = aou
        e = east + 360.0 if east < west else east
        c = clon + 360.0 if east < west and clon < west else clon
        mlon, mlat = max(3.0, 0.5 * (e - west)), max(1.0, 0.1 * (north - south))
        if max(west - c, c - e, 0.0) > mlon or max(south - clat, clat - north, 0.0) > mlat:
            out.append(f"its points lie around lon {clon:.3f}, lat {clat:.3f}, far outside the area of use of the "
                       f"mosaic CRS {info.label} ({name}: lon {west:.2f}..{east:.2f}, lat {south:.2f}..{north:.2f}); "
                       f"reprojected they would land far from every other file: its CRS tag is probably wrong")
        else:
            out.append(None)
    return out


def misplaced_files(catalog, crs_text: str, file_ids=None) -> dict[int, str]:
    """file id -> reason, for the usable files of ``catalog`` (all, or ``file_ids``) whose lon/lat
    box lies far outside the area of use of ``crs_text`` (:func:`outside_area_of_use`)."""
    boxes = catalog.lonlat_boxes(file_ids)
    ids = sorted(boxes)
    return {i: r for i, r in zip(ids, outside_area_of_use(crs_text, [boxes[i] for i in ids])) if r}


def _outside_area_warning(info: _Info, bounds) -> str | None:
    """A softer note: the data lies outside the CRS's area of use, but not far enough to reject it."""
    if info.kind != "projected" or info.aou is None:
        return None
    xmin, ymin, xmax, ymax, _, _ = _xy_bounds(bounds)
    try:
        lon, lat = info.to_geo.transform([0.5 * (xmin + xmax)], [0.5 * (ymin + ymax)])
    except pyproj.exceptions.ProjError:
        return None
    west, south, east, north, name = info.aou
    if east < west:
        return None
    if not (west - 0.1 <= lon[0] <= east + 0.1 and south - 0.1 <= lat[0] <= north + 0.1):
        return (f"data centre (lon {lon[0]:.3f}, lat {lat[0]:.3f}) is outside the area of use of "
                f"{info.label} ({name})")
    return None


# --------------------------------------------------------------------------------------------
# WKT VLR
# --------------------------------------------------------------------------------------------

def _clean_wkt(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("utf-8", errors="replace")
    s = (raw or "").replace("\x00", "").strip()
    # some writers store a quoted empty string, "''" or '""'
    while len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"":
        s = s[1:-1].strip()
    return s


def _extract_bracketed(s: str, start: int) -> int:
    """Index just past the ']' matching the '[' at or after ``start``."""
    depth = 0
    in_str = False
    for i in range(s.index("[", start), len(s)):
        c = s[i]
        if c == '"':
            in_str = not in_str
        elif not in_str:
            if c == "[":
                depth += 1
            elif c == "]":
                depth -= 1
                if depth == 0:
                    return i + 1
    raise ValueError("unbalanced brackets")


def _parse_wkt(raw) -> tuple[pyproj.CRS | None, str | None, list[str]]:
    """(crs, problem, warnings) from a WKT VLR payload."""
    warnings: list[str] = []
    s = _clean_wkt(raw)
    if not s:
        return None, "the OGC WKT VLR is empty", warnings
    # WKT1 with a VERTCS nested inside PROJCS/GEOGCS (not a COMPD_CS): pyproj silently ignores it.
    m = re.search(r",\s*VERT_?CS\s*\[", s)
    if m and not s.lstrip().upper().startswith(("COMPD_CS", "COMPOUNDCRS")):
        try:
            end = _extract_bracketed(s, m.start())
            vert_txt = s[m.start() + 1:end].strip()
            s = s[:m.start()] + s[end:]
            warnings.append(f"WKT VLR has a vertical CS nested inside the horizontal one (malformed WKT1); "
                            f"vertical part ignored: {vert_txt[:80]}...")
        except ValueError:
            pass
    try:
        crs = pyproj.CRS.from_wkt(s)
    except pyproj.exceptions.CRSError as exc:
        return None, f"the OGC WKT VLR cannot be parsed: {str(exc)[:200]}", warnings
    return crs, None, warnings


def _wkt_payloads(header) -> list:
    out = []
    for coll in (header.vlrs, getattr(header, "evlrs", None) or []):
        for v in coll:
            if v.user_id == "LASF_Projection" and v.record_id == 2112:
                out.append(getattr(v, "string", None) if hasattr(v, "string") else v.record_data)
    return out


# --------------------------------------------------------------------------------------------
# the file's CRS
# --------------------------------------------------------------------------------------------

def _unwrap_bound(crs: pyproj.CRS, warnings: list[str]) -> pyproj.CRS:
    if crs.is_bound and crs.source_crs is not None and crs.source_crs.to_epsg() is not None:
        warnings.append(f"CRS had a TOWGS84/bound transformation to {crs.target_crs.name}; it is dropped in favour "
                        f"of the EPSG definition EPSG:{crs.source_crs.to_epsg()} and PROJ's own transformations")
        return crs.source_crs
    return crs


def _same_crs(a: pyproj.CRS, b: pyproj.CRS) -> bool:
    if a.equals(b, ignore_axis_order=True):
        return True
    ea, eb = horizontal_part(a).to_epsg(), horizontal_part(b).to_epsg()
    return ea is not None and ea == eb


def _make(info: _Info, source: str, problem: str | None, warnings, vertical_unit: str | None = None) -> FileCRS:
    return FileCRS(wkt=info.wkt2, epsg=info.epsg, source=source, problem=problem, warnings=tuple(warnings),
                   horizontal_unit=info.hunit, vertical_unit=info.vunit or vertical_unit)


def _header_bounds(header) -> tuple:
    mins, maxs = header.mins, header.maxs
    return (float(mins[0]), float(mins[1]), float(mins[2]), float(maxs[0]), float(maxs[1]), float(maxs[2]))


def parse_user_crs(text: str) -> pyproj.CRS:
    """A CRS from user text ('EPSG:2154', 'EPSG:2991+6360', WKT, PROJJSON); CRSError naming the input if bad."""
    try:
        return _info_for_text(str(text)).crs
    except pyproj.exceptions.CRSError as exc:
        raise CRSError(f"not a CRS PROJ understands: {text!r} ({exc})") from None


def file_crs_from_user(text: str, bounds, source: str = "assigned", reason: str | None = None) -> FileCRS:
    """A FileCRS from a CRS the user gave (assigned or assumed), checked against ``bounds``."""
    parse_user_crs(text)
    info = _info_for_text(str(text))
    warnings = [reason] if reason else []
    problem = _check(info, bounds)
    if problem:
        problem = f"{source} CRS {text}: {problem}"
    else:
        w = _outside_area_warning(info, bounds)
        if w:
            warnings.append(w)
    return _make(info, source, problem, warnings)


@dataclass(frozen=True)
class _Resolved:
    """Everything about a header's CRS records that does not depend on its bounds."""

    wkt: _Info | None
    geotiff: _Info | None
    same: bool  # WKT and GeoTIFF describe the same CRS
    problems: tuple[str, ...]
    warnings: tuple[str, ...]
    gt_warnings: tuple[str, ...]
    gt_vunit: str | None
    n_wkt: int
    has_geotiff: bool


@lru_cache(maxsize=4096)
def _resolve(wkt_payloads: tuple, gt_sig) -> _Resolved:
    warnings: list[str] = []
    problems: list[str] = []
    wkt_crs = None
    for raw in wkt_payloads:
        crs, problem, w = _parse_wkt(raw)
        warnings.extend(w)
        if crs is not None:
            wkt_crs = _unwrap_bound(crs, warnings)
            break
        problems.append(problem)
    if len(wkt_payloads) > 1:
        warnings.append(f"file has {len(wkt_payloads)} WKT (E)VLRs; the first readable one is used")
    gt_crs, gt_problem, gt_warnings, gt_vunit = parse_geotiff(gt_sig)
    if gt_problem:
        problems.append(gt_problem)
    if gt_crs is None and gt_warnings:
        warnings.extend(gt_warnings)
        gt_warnings = []
    same = wkt_crs is not None and gt_crs is not None and _same_crs(wkt_crs, gt_crs)
    return _Resolved(wkt=_info_of(wkt_crs) if wkt_crs is not None else None,
                     geotiff=_info_of(gt_crs) if gt_crs is not None else None, same=same,
                     problems=tuple(problems), warnings=tuple(warnings), gt_warnings=tuple(gt_warnings),
                     gt_vunit=gt_vunit, n_wkt=len(wkt_payloads), has_geotiff=gt_sig is not None)


def crs_from_header(header, assume: str | None = None) -> FileCRS:
    """The CRS of a file from its laspy header (WKT and GeoTIFF VLRs, EVLRs included).

    ``assume`` (any CRS text PROJ understands) is used only when the file has no usable CRS: none at
    all, an empty or unreadable one, or one that contradicts the coordinates; the result then has
    source "assumed" and a warning saying what it replaced.
    """
    bounds = _header_bounds(header)
    payloads = tuple(_clean_wkt(p) if not isinstance(p, str) else p for p in _wkt_payloads(header))
    r = _resolve(payloads, geotiff_signature(header))
    warnings = list(r.warnings)

    chosen = None  # (source, info, extra warnings)
    if r.wkt is not None and r.geotiff is not None and not r.same:
        pw, pg = _check(r.wkt, bounds), _check(r.geotiff, bounds)
        if pw and not pg:
            chosen = ("geotiff-vlr", r.geotiff, r.gt_warnings)
            warnings.append(f"WKT VLR ({r.wkt.label}) contradicts the coordinates ({pw}); the GeoTIFF "
                            f"VLRs ({r.geotiff.label}) fit them and are used")
        else:
            chosen = ("wkt-vlr", r.wkt, ())
            warnings.append(f"WKT VLR ({r.wkt.label}) and GeoTIFF VLRs ({r.geotiff.label}) disagree; "
                            f"the WKT is used (LAS 1.4 makes WKT the authoritative record)")
    elif r.wkt is not None:
        chosen = ("wkt-vlr", r.wkt, ())
        if r.geotiff is not None and r.wkt.vunit is None and r.geotiff.vunit is not None:
            chosen = ("geotiff-vlr", r.geotiff, r.gt_warnings)  # same horizontal CRS; GeoTIFF adds the vertical
            warnings.append(f"WKT and GeoTIFF agree horizontally; the GeoTIFF vertical CRS is added "
                            f"({r.geotiff.label})")
    elif r.geotiff is not None:
        chosen = ("geotiff-vlr", r.geotiff, r.gt_warnings)

    if chosen is not None:
        source, info, extra = chosen
        warnings.extend(extra)
        problem = _check(info, bounds)
        if problem is None:
            w = _outside_area_warning(info, bounds)
            if w:
                warnings.append(w)
            return _make(info, source, None, warnings,
                         vertical_unit=r.gt_vunit if source == "geotiff-vlr" else None)
        reason = f"file's CRS tag {info.label} ({source}) contradicts the coordinates: {problem}"
        if assume:
            return file_crs_from_user(assume, bounds, source="assumed", reason=reason + "; replaced by --assume-crs")
        return _make(info, source, reason, warnings)

    problems = list(r.problems)
    if not r.n_wkt and not r.has_geotiff:
        problems.append("the file has no CRS (no WKT or GeoTIFF VLR)")
    reason = "; ".join(p for p in problems if p) or "the file has no usable CRS"
    if assume:
        return file_crs_from_user(assume, bounds, source="assumed", reason=f"{reason}; --assume-crs used")
    return FileCRS(wkt=None, epsg=None, source="none", problem=reason, warnings=tuple(warnings))
