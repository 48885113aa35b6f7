"""GeoTIFF keys in LAS VLRs (GeoKeyDirectory, GeoDoubleParams, GeoAsciiParams) → a pyproj CRS.

Real files put datum codes where CRS codes belong, swap vertical keys, or describe a
user-defined projection only by its citation; :func:`parse_geotiff` repairs what can be
repaired, with a warning for each repair, and says why when nothing can be.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

import pyproj
from pyproj.enums import PJType

__all__ = ["geotiff_signature", "parse_geotiff", "unit_of", "LINEAR_UNITS"]

_WKT = "WKT2_2019"

# GeoTIFF key ids (OGC GeoTIFF 1.1, 19-008r4)
_GT_MODEL_TYPE = 1024
_GT_CITATION = 1026
_GEOGRAPHIC_TYPE = 2048
_PROJECTED_CS_TYPE = 3072
_PCS_CITATION = 3073
_PROJ_LINEAR_UNITS = 3076
_VERTICAL_CS_TYPE = 4096
_VERTICAL_CITATION = 4097
_VERTICAL_DATUM = 4098
_VERTICAL_UNITS = 4099
_USER_DEFINED = 32767

# EPSG unit-of-measure codes seen in GeoTIFF keys
LINEAR_UNITS = {9001: ("metre", 1.0), 9002: ("foot", 0.3048), 9003: ("US survey foot", 1200.0 / 3937.0),
                9030: ("nautical mile", 1852.0)}


def unit_of(crs: pyproj.CRS | None, axis: int = 0) -> str | None:
    """The unit name of ``crs``'s axis ``axis`` ('metre', 'US survey foot'...), None if unknown."""
    if crs is None or not crs.axis_info or len(crs.axis_info) <= axis:
        return None
    return crs.axis_info[axis].unit_name


def _geotiff_records(header):
    keys = doubles = ascii_ = None
    for coll in (header.vlrs, getattr(header, "evlrs", None) or []):
        for v in coll:
            if v.user_id != "LASF_Projection":
                continue
            if v.record_id == 34735 and keys is None:
                keys = v
            elif v.record_id == 34736 and doubles is None:
                doubles = v
            elif v.record_id == 34737 and ascii_ is None:
                ascii_ = v
    return keys, doubles, ascii_


def _ascii_value(text: str | None, key) -> str | None:
    if not text:
        return None
    piece = text[key.value_offset:key.value_offset + key.count]
    return piece.replace("\x00", "").rstrip("|").strip() or None


@dataclass(frozen=True)
class _Key:
    id: int
    tiff_tag_location: int
    count: int
    value_offset: int


def geotiff_signature(header):
    keys_vlr, _doubles, ascii_vlr = _geotiff_records(header)
    if keys_vlr is None:
        return None
    keys = tuple(_Key(int(k.id), int(k.tiff_tag_location), int(k.count), int(k.value_offset))
                 for k in keys_vlr.geo_keys)
    text = None
    if ascii_vlr is not None:
        strings = getattr(ascii_vlr, "strings", None)
        if strings:
            text = "|".join(strings) if isinstance(strings, (list, tuple)) else str(strings)
    return keys, text


def _epsg_object(code: int, kinds: tuple[str, ...]) -> pyproj.CRS | None:
    try:
        crs = pyproj.CRS.from_epsg(code)
    except pyproj.exceptions.CRSError:
        return None
    if "vertical" in kinds and crs.is_vertical:
        return crs
    if "projected" in kinds and crs.is_projected:
        return crs
    if "geographic" in kinds and (crs.is_geographic or crs.is_geocentric):
        return crs
    return None


@lru_cache(maxsize=64)
def _vertical_crs_by_name(token: str, unit: str | None) -> int | None:
    """EPSG code of a vertical CRS whose name starts with ``token`` (e.g. 'NAVD88') in ``unit``."""
    token = token.strip()
    if len(token) < 3:
        return None
    best = None
    for info in pyproj.database.query_crs_info(auth_name="EPSG", pj_types=PJType.VERTICAL_CRS):
        if info.deprecated:
            continue
        name = info.name
        if not (name == token or name.startswith(token + " ")):
            continue
        if "depth" in name.lower():
            continue
        crs = pyproj.CRS.from_epsg(int(info.code))
        u = unit_of(crs)
        if unit is None and u == "metre" or unit is not None and u == unit:
            return int(info.code)
        if best is None:
            best = int(info.code)
    return best if unit is None else None


@lru_cache(maxsize=64)
def _vertical_crs_same_datum(vert_wkt: str, unit: str) -> int | None:
    """EPSG code of a gravity-height vertical CRS on the same datum as ``vert_wkt`` but in ``unit``."""
    datum = pyproj.CRS.from_wkt(vert_wkt).datum.name
    for info in pyproj.database.query_crs_info(auth_name="EPSG", pj_types=PJType.VERTICAL_CRS):
        if info.deprecated or "depth" in info.name.lower():
            continue
        crs = pyproj.CRS.from_epsg(int(info.code))
        if crs.datum is not None and crs.datum.name == datum and unit_of(crs) == unit:
            return int(info.code)
    return None


def parse_geotiff(sig) -> tuple[pyproj.CRS | None, str | None, list[str], str | None]:
    """(crs, problem, warnings, vertical_unit) from GeoTIFF VLRs; (None, None, ...) when absent."""
    warnings: list[str] = []
    if sig is None:
        return None, None, warnings, None
    key_list, ascii_vlr = sig
    keys = {k.id: k for k in key_list if k.id}
    def val(kid):
        k = keys.get(kid)
        return None if k is None or k.tiff_tag_location != 0 else int(k.value_offset)

    horiz = None
    pcs = val(_PROJECTED_CS_TYPE)
    gcs = val(_GEOGRAPHIC_TYPE)
    citation = None
    for kid in (_PCS_CITATION, _GT_CITATION):
        if kid in keys and keys[kid].tiff_tag_location == 34737:
            citation = _ascii_value(ascii_vlr, keys[kid])
            if citation:
                break
    if pcs is not None and 1024 <= pcs < _USER_DEFINED:
        horiz = _epsg_object(pcs, ("projected",))
        if horiz is None:
            return None, f"GeoTIFF ProjectedCSTypeGeoKey {pcs} is not an EPSG projected CRS", warnings, None
    elif pcs == _USER_DEFINED or (pcs is None and gcs == _USER_DEFINED):
        # user-defined projection: try the citation as a CRS name known to the PROJ database
        name = (citation or "").split("|")[0].replace("PCS Name = ", "").strip()
        if name:
            try:
                cand = pyproj.CRS.from_user_input(name)
                if cand.is_projected or cand.is_geographic:
                    horiz = cand
                    warnings.append(f"user-defined GeoTIFF CRS identified by its citation name {name!r}")
            except pyproj.exceptions.CRSError:
                pass
        if horiz is None:
            return None, ("GeoTIFF keys describe a user-defined projection that pointmill cannot rebuild "
                          f"(citation {citation!r}); assign a CRS"), warnings, None
    elif gcs is not None and 1024 <= gcs < _USER_DEFINED:
        horiz = _epsg_object(gcs, ("geographic",))
        if horiz is None:
            return None, f"GeoTIFF GeographicTypeGeoKey {gcs} is not an EPSG geographic CRS", warnings, None
    else:
        return None, (f"GeoTIFF keys carry no EPSG CRS code (citation {citation!r})" if citation
                      else "GeoTIFF keys carry no EPSG CRS code"), warnings, None

    lin = val(_PROJ_LINEAR_UNITS)
    if lin in LINEAR_UNITS and horiz.is_projected:
        uname, _ = LINEAR_UNITS[lin]
        if unit_of(horiz) != uname:
            warnings.append(f"GeoTIFF ProjLinearUnitsGeoKey says {uname} but EPSG:{horiz.to_epsg()} is in "
                            f"{unit_of(horiz)}; the EPSG code is used")
    # vertical
    vunit_code = val(_VERTICAL_UNITS)
    vunit = LINEAR_UNITS.get(vunit_code, (None,))[0] if vunit_code else None
    vert = None
    vcs = val(_VERTICAL_CS_TYPE)
    if vcs is not None and 1024 <= vcs < _USER_DEFINED:
        vert = _epsg_object(vcs, ("vertical",))
        if vert is None:
            vd = val(_VERTICAL_DATUM)
            alt = _epsg_object(vd, ("vertical",)) if vd and 1024 <= vd < _USER_DEFINED else None
            if alt is not None:
                warnings.append(f"GeoTIFF VerticalCSTypeGeoKey {vcs} is not a vertical CRS code and "
                                f"VerticalDatumGeoKey holds the vertical CRS code {vd} (keys swapped); using EPSG:{vd}")
                vert = alt
            else:
                warnings.append(f"GeoTIFF VerticalCSTypeGeoKey {vcs} is not an EPSG vertical CRS; vertical part ignored")
    if vert is None and _VERTICAL_CITATION in keys and keys[_VERTICAL_CITATION].tiff_tag_location == 34737:
        vcit = _ascii_value(ascii_vlr, keys[_VERTICAL_CITATION]) or ""
        token = re.split(r"[;|,(]| via | height", vcit)[0].strip()
        code = _vertical_crs_by_name(token, vunit) if token else None
        if code is not None:
            vert = pyproj.CRS.from_epsg(code)
            warnings.append(f"vertical CRS EPSG:{code} ({vert.name}) inferred from the GeoTIFF vertical citation "
                            f"{vcit!r}")
        elif vcit:
            warnings.append(f"GeoTIFF vertical citation {vcit!r} names no known vertical CRS; vertical part ignored")
    if vert is not None:
        u = unit_of(vert)
        if vunit is not None and u != vunit:
            alt = _vertical_crs_same_datum(vert.to_wkt(_WKT), vunit)
            if alt is not None:
                warnings.append(f"GeoTIFF VerticalUnitsGeoKey says {vunit} but {vert.name} is in {u}; "
                                f"using EPSG:{alt} ({pyproj.CRS.from_epsg(alt).name}), the same datum in {vunit}")
                vert = pyproj.CRS.from_epsg(alt)
                u = vunit
            else:
                warnings.append(f"GeoTIFF VerticalUnitsGeoKey says {vunit} but {vert.name} is in {u}; "
                                f"the vertical CRS's unit is used")
        vunit = u
        if horiz.is_projected or (horiz.is_geographic and len(horiz.axis_info) == 2):
            horiz = pyproj.CRS.from_user_input(pyproj.crs.CompoundCRS(
                name=f"{horiz.name} + {vert.name}", components=[horiz, vert]))
    return horiz, None, warnings, vunit
