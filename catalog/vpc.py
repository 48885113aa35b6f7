"""PDAL virtual point clouds (``.vpc``) as catalogue input.

A .vpc file is a GeoJSON FeatureCollection of STAC items, one per LAS/LAZ/COPC file, whose
``data`` asset links to the file (relative links are relative to the .vpc file) and whose
properties may give the CRS (``proj:wkt2``, ``proj:code``/``proj:epsg``), point count and
native bounds (``proj:bbox``). Reading one yields the member files, so that a scan of a .vpc
scans its files; the CRS it states can stand in for files that carry none.

The JSON is read leniently (PDAL writes ``"datetime": "0-01-01T00:00:00Z"``, which strict STAC
readers reject). :func:`vpc_feature` writes what PDAL's wrench, QGIS' point-cloud provider and
lasR accept: STAC 1.0.0 items (``stac_version`` "1.0.0" on every feature; they skip or reject
others) with the pointcloud 1.0.0 and projection 1.1.0 extensions, ``proj:epsg`` where the CRS
has an EPSG code and ``proj:wkt2`` always, 3-D ``bbox`` and ``proj:bbox``.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote, urlparse

from .errors import CatalogError

__all__ = ["VpcEntry", "read_vpc", "vpc_files", "vpc_crs_hints", "is_vpc", "vpc_feature", "write_vpc",
           "VPC_STAC_VERSION", "VPC_EXTENSIONS"]

VPC_STAC_VERSION = "1.0.0"  # the version wrench, QGIS and lasR check for, on every feature
VPC_EXTENSIONS = ["https://stac-extensions.github.io/pointcloud/v1.0.0/schema.json",
                  "https://stac-extensions.github.io/projection/v1.1.0/schema.json"]


@dataclass(frozen=True)
class VpcEntry:
    path: str  # absolute local path of the member file
    item_id: str
    count: int | None
    crs: str | None  # WKT2 or 'EPSG:n' as stated by the .vpc
    bounds: tuple[float, ...] | None  # proj:bbox (native CRS), 4 or 6 values
    bbox_lonlat: tuple[float, ...] | None


def is_vpc(path) -> bool:
    return str(path).lower().endswith(".vpc")


def _href_to_path(href: str, base: Path) -> str:
    u = urlparse(href)
    if u.scheme in ("http", "https", "s3", "gs", "az"):
        raise CatalogError(f"remote asset {href!r} in a .vpc is not supported; download the files first")
    p = unquote(u.path) if u.scheme == "file" else href
    q = Path(p)
    if not q.is_absolute():
        q = base / q
    return str(q.resolve())


def read_vpc(path) -> list[VpcEntry]:
    """The member files of a .vpc, with what it says about each. CatalogError when malformed."""
    path = Path(path)
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise CatalogError(f"{path}: not a readable virtual point cloud: {exc}") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection" or not isinstance(doc.get("features"), list):
        raise CatalogError(f"{path}: a .vpc must be a GeoJSON FeatureCollection of STAC items")
    base = path.resolve().parent
    out = []
    for i, feat in enumerate(doc["features"]):
        assets = feat.get("assets") or {}
        asset = assets.get("data") or next(iter(assets.values()), None)
        if not asset or "href" not in asset:
            raise CatalogError(f"{path}: feature {i} ({feat.get('id')}) has no data asset")
        props = feat.get("properties") or {}
        crs = props.get("proj:wkt2") or None
        if crs is None:
            code = props.get("proj:code") or props.get("proj:epsg")
            if code:
                crs = code if isinstance(code, str) else f"EPSG:{int(code)}"
        bb = props.get("proj:bbox")
        out.append(VpcEntry(path=_href_to_path(asset["href"], base), item_id=str(feat.get("id", i)),
                            count=props.get("pc:count"), crs=crs,
                            bounds=tuple(float(v) for v in bb) if bb else None,
                            bbox_lonlat=tuple(float(v) for v in feat["bbox"]) if feat.get("bbox") else None))
    return out


def vpc_files(path) -> list[Path]:
    """Member files of a .vpc that exist; CatalogError naming the first missing one."""
    entries = read_vpc(path)
    for e in entries:
        if not os.path.exists(e.path):
            raise CatalogError(f"{path}: member file {e.path} does not exist")
    return [Path(e.path) for e in entries]


def vpc_crs_hints(paths) -> dict[str, str]:
    """member path -> CRS stated by the .vpc, for every .vpc among ``paths``."""
    hints: dict[str, str] = {}
    for p in paths:
        if is_vpc(p):
            for e in read_vpc(p):
                if e.crs:
                    hints[e.path] = e.crs
    return hints


def vpc_feature(item: dict, *, href: str, zmin: float, zmax: float) -> dict:
    """A catalogue STAC item (dict) as a .vpc feature: STAC 1.0.0, projection 1.1.0 (``proj:epsg``)."""
    props = dict(item["properties"])
    code = props.pop("proj:code", None)
    epsg = None
    if isinstance(code, str) and code.upper().startswith("EPSG:"):
        try:
            epsg = int(code.split(":", 1)[1])
        except ValueError:
            epsg = None
    props["proj:epsg"] = epsg
    bbox = list(item["bbox"])[:4]
    out = {
        "type": "Feature",
        "stac_version": VPC_STAC_VERSION,
        "stac_extensions": list(VPC_EXTENSIONS),
        "id": item["id"],
        "geometry": item["geometry"],
        "bbox": [bbox[0], bbox[1], float(zmin), bbox[2], bbox[3], float(zmax)],
        "properties": props,
        "links": [],
        "assets": {"data": {**item["assets"]["data"], "href": href}},
    }
    return out


def write_vpc(path, features: list[dict]) -> int:
    """Write a .vpc (a FeatureCollection of :func:`vpc_feature` features); returns the feature count."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        json.dump({"type": "FeatureCollection", "features": features}, f)
    return len(features)
