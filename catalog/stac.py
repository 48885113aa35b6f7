"""The catalogue as STAC: a collection with one item per file (pointcloud + projection extensions).

Each item carries the file's point count, point type and encoding, its dimensions
(``pc:schemas``), its CRS (``proj:code`` where an EPSG code exists, always ``proj:wkt2``), its
native bounding box and footprint (``proj:bbox``, ``proj:geometry``), and a lon/lat footprint
polygon with densified edges as the item geometry, so that STAC browsers can place it. The same
items can be written as a PDAL-style virtual point cloud (``.vpc``: a GeoJSON FeatureCollection
of STAC items), which PDAL and QGIS open directly.
"""
from __future__ import annotations

import datetime as dt
import hashlib
import os
from pathlib import Path

import laspy
import numpy as np
import pystac
from pystac.extensions.pointcloud import PhenomenologyType, PointcloudExtension, Schema, SchemaType
from pystac.extensions.projection import ProjectionExtension

from .crs import crs_label
from .db import Catalog, FileRecord
from .errors import CatalogError

__all__ = ["file_item", "export_stac", "export_vpc", "item_id", "pc_schemas", "media_type", "footprint_lonlat"]

_MEDIA = {"copc": "application/vnd.laszip+copc", "laz": "application/vnd.laszip", "las": "application/vnd.las"}


def media_type(rec: FileRecord) -> str:
    if rec.is_copc:
        return _MEDIA["copc"]
    return _MEDIA["laz"] if rec.path.lower().endswith(".laz") else _MEDIA["las"]


def item_id(rec: FileRecord) -> str:
    """Stable and unique: the file stem plus a short hash of its absolute path."""
    stem = Path(rec.path).name
    for suf in (".copc.laz", ".laz", ".las"):
        if stem.lower().endswith(suf):
            stem = stem[: -len(suf)]
            break
    return f"{stem}-{hashlib.sha1(rec.path.encode()).hexdigest()[:8]}"


def pc_schemas(point_format: int) -> list[Schema]:
    """``pc:schemas`` of a LAS point format: X/Y/Z as scaled doubles, others by storage type."""
    if point_format < 0:
        return []
    out = []
    for d in laspy.PointFormat(point_format).dimensions:
        if d.name in ("X", "Y", "Z"):
            out.append(Schema.create(d.name, 8, SchemaType.FLOATING))
            continue
        kind = d.kind.name
        typ = (SchemaType.FLOATING if kind == "FloatingPoint" else
               SchemaType.SIGNED if kind == "SignedInteger" else SchemaType.UNSIGNED)
        out.append(Schema.create(d.name, max(1, d.num_bits // 8), typ))
    return out


def _ring(b2, n=11):
    x0, y0, x1, y1 = b2
    t = np.linspace(0.0, 1.0, n)[:-1]
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(len(t), x1), x1 - (x1 - x0) * t, np.full(len(t), x0)])
    ys = np.concatenate([np.full(len(t), y0), y0 + (y1 - y0) * t, np.full(len(t), y1), y1 - (y1 - y0) * t])
    return xs, ys


def footprint_lonlat(crs_text: str, bounds2d, densify: int = 11) -> dict:
    """GeoJSON polygon (lon/lat, WGS 84) of a native box, each edge densified."""
    from .transform import _bounds_transformer  # cached per CRS pair

    xs, ys = _ring(bounds2d, densify)
    lon, lat = _bounds_transformer(crs_text, "EPSG:4326").transform(xs, ys)
    lon, lat = np.asarray(lon), np.asarray(lat)
    if not (np.isfinite(lon).all() and np.isfinite(lat).all()):
        raise CatalogError(f"footprint {bounds2d} cannot be placed in lon/lat")
    ring = [[float(a), float(b)] for a, b in zip(lon, lat)]
    ring.append(ring[0])
    return {"type": "Polygon", "coordinates": [ring]}


def _native_geometry(b2) -> dict:
    x0, y0, x1, y1 = b2
    return {"type": "Polygon", "coordinates": [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]]}


def _times(rec: FileRecord, acquired) -> tuple[dt.datetime | None, dict]:
    """Item datetime and properties: the acquisition the header states, else the file's mtime."""
    if acquired is not None and acquired[0] is not None:
        start, end, source = acquired
        s = dt.datetime.fromtimestamp(start, tz=dt.timezone.utc)
        e = dt.datetime.fromtimestamp(end, tz=dt.timezone.utc)
        props = {"pointmill:datetime_source": source}
        if source == "LAS header creation date":
            return s, props  # one day: the item's datetime
        return None, {**props, "start_datetime": s.isoformat(), "end_datetime": e.isoformat()}
    return dt.datetime.fromtimestamp(rec.mtime or 0.0, tz=dt.timezone.utc), {
        "pointmill:datetime_source": "file modification time (the header states no date)"}


def file_item(rec: FileRecord, href: str | None = None, acquired=None) -> pystac.Item:
    """The STAC item of one catalogued file; ``href`` overrides the data asset's link (default: its path);
    ``acquired``: (start, end, source) from :meth:`Catalog.acquisition`, the item's time."""
    crs_text = rec.effective_crs
    if not crs_text:
        raise CatalogError(f"{rec.path}: no CRS, cannot be placed in STAC (assign one first)")
    from .transform import _crs

    crs = _crs(crs_text)
    geom = footprint_lonlat(crs_text, rec.bounds2d)
    ring = np.asarray(geom["coordinates"][0])
    bbox = [float(ring[:, 0].min()), float(ring[:, 1].min()), float(ring[:, 0].max()), float(ring[:, 1].max())]
    when, time_props = _times(rec, acquired)
    props = {**time_props, "pointmill:point_format": rec.point_format, "pointmill:las_version": rec.version,
             "pointmill:crs_source": "assigned" if rec.assigned_crs else rec.crs_source,
             "pointmill:status": rec.status, "pointmill:size": rec.size}
    if rec.fingerprint:
        props["pointmill:fingerprint"] = rec.fingerprint
    if rec.assigned_crs:
        props["pointmill:assigned_crs"] = crs_label(crs)
    if rec.warnings:
        props["pointmill:warnings"] = list(rec.warnings)
    item = pystac.Item(id=item_id(rec), geometry=geom, bbox=bbox, datetime=when, properties=props)
    pc = PointcloudExtension.ext(item, add_if_missing=True)
    pc.apply(count=int(rec.point_count), type=PhenomenologyType.LIDAR, encoding=media_type(rec),
             schemas=pc_schemas(rec.point_format))
    proj = ProjectionExtension.ext(item, add_if_missing=True)
    code = crs.to_epsg()
    label = crs_label(crs)
    proj.apply(code=f"EPSG:{code}" if code is not None else (label if label.startswith("EPSG:") else None),
               wkt2=crs.to_wkt("WKT2_2019"), bbox=[float(v) for v in rec.bounds],
               geometry=_native_geometry(rec.bounds2d))
    item.add_asset("data", pystac.Asset(href=href or rec.path, media_type=media_type(rec), roles=["data"],
                                        title=Path(rec.path).name))
    return item


def export_stac(catalog: Catalog, out_dir, *, collection_id: str = "pointmill-catalog",
                description: str | None = None, title: str | None = None,
                statuses=("ok",)) -> pystac.Collection:
    """Write the catalogue as a self-contained STAC collection under ``out_dir``; returns it.

    Files without a usable CRS cannot be placed and are skipped (they are quarantined anyway).
    """
    out_dir = Path(out_dir)
    items = []
    acq = catalog.acquisition()
    for st in statuses:
        for rec in catalog.files(st):
            if rec.effective_crs:
                items.append(file_item(rec, acquired=acq.get(rec.id)))
    if not items:
        raise CatalogError(f"catalogue {catalog.path} has no file to export with status {statuses}")
    bboxes = np.array([it.bbox for it in items])
    times = sorted(t for it in items for t in (it.datetime, it.common_metadata.start_datetime,
                                               it.common_metadata.end_datetime) if t is not None)
    extent = pystac.Extent(
        pystac.SpatialExtent([[float(bboxes[:, 0].min()), float(bboxes[:, 1].min()),
                               float(bboxes[:, 2].max()), float(bboxes[:, 3].max())]]),
        pystac.TemporalExtent([[times[0], times[-1]]]))
    coll = pystac.Collection(id=collection_id, title=title,
                             description=description or f"LiDAR files of pointmill catalogue {catalog.path}",
                             extent=extent, license="other")
    coll.add_items(items)
    coll.summaries.add("pc:type", ["lidar"])
    coll.summaries.add("pc:encoding", sorted({it.properties["pc:encoding"] for it in items}))
    codes = sorted({it.properties.get("proj:code") for it in items if it.properties.get("proj:code")})
    if codes:
        coll.summaries.add("proj:code", codes)
    coll.stac_extensions = sorted(set(coll.stac_extensions) | {PointcloudExtension.get_schema_uri(),
                                                              ProjectionExtension.get_schema_uri()})
    coll.normalize_hrefs(str(out_dir))
    coll.save(catalog_type=pystac.CatalogType.SELF_CONTAINED)
    return coll


def export_vpc(catalog: Catalog, path, statuses=("ok",)) -> int:
    """Write a PDAL-style virtual point cloud (``.vpc``) of the catalogue; returns the item count.

    Asset links are relative to the .vpc file when the data lies below its folder, else absolute.
    """
    from .vpc import vpc_feature, write_vpc

    path = Path(path)
    base = path.resolve().parent
    feats = []
    acq = catalog.acquisition()
    for st in statuses:
        for rec in catalog.files(st):
            if not rec.effective_crs:
                continue
            try:
                rel = os.path.relpath(rec.path, base)
                href = "./" + rel if not rel.startswith("..") else rec.path
            except ValueError:  # other drive
                href = rec.path
            d = file_item(rec, href=href, acquired=acq.get(rec.id)).to_dict(include_self_link=False,
                                                                           transform_hrefs=False)
            feats.append(vpc_feature(d, href=href, zmin=rec.bounds[2], zmax=rec.bounds[5]))
    return write_vpc(path, feats)
