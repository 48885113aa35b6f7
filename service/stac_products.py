"""STAC for the products: an item per mosaic and per export, and a collection linking them to the catalogue.

Items carry the projection extension (``proj:code``/``proj:epsg``, or ``proj:wkt2`` when the CRS
has no code; ``proj:shape``, ``proj:transform``, ``proj:bbox``) and, for rasters, the raster
extension (``raster:bands``: nodata, data type, unit, resolution). Their time is the acquisition
period of the LiDAR files the mosaic was made from (``start_datetime``/``end_datetime``, from
the LAS headers' dates as the catalogue recorded them); ``datetime`` alone when it is one day,
and the mosaic's creation time only when no file states a date (said in ``pointmill:datetime_source``).
"""
from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pystac
from pystac.extensions.projection import ProjectionExtension
from pystac.extensions.raster import DataType, RasterBand, RasterExtension

__all__ = ["raster_item", "vector_item", "mosaic_item", "write_item", "products_collection", "acquisition_time"]

_DTYPES = {"float32": DataType.FLOAT32, "float64": DataType.FLOAT64, "uint8": DataType.UINT8,
           "int16": DataType.INT16, "uint16": DataType.UINT16, "int32": DataType.INT32}


def acquisition_time(attrs: dict) -> dict:
    """Item time fields from a mosaic's ``pointmill:acquisition`` (``{"start": ISO, "end": ISO}``)."""
    acq = attrs.get("pointmill:acquisition") or {}
    start, end = acq.get("start"), acq.get("end")
    if start and end:
        s = dt.datetime.fromisoformat(start)
        e = dt.datetime.fromisoformat(end)
        if s.date() == e.date():
            return {"datetime": s, "source": acq.get("source", "LAS header")}
        return {"datetime": None, "start_datetime": s, "end_datetime": e, "source": acq.get("source", "LAS header")}
    made = attrs.get("pointmill:created")
    when = dt.datetime.fromisoformat(made) if made else dt.datetime.now(dt.timezone.utc)
    return {"datetime": when, "source": "mosaic creation (no acquisition date in the files)"}


def _lonlat(crs_wkt: str, bounds) -> tuple[dict, list[float]]:
    from pointmill.catalog.stac import footprint_lonlat

    geom = footprint_lonlat(crs_wkt, bounds)
    ring = geom["coordinates"][0]
    lons, lats = [p[0] for p in ring], [p[1] for p in ring]
    return geom, [min(lons), min(lats), max(lons), max(lats)]


def _item(item_id: str, crs_wkt: str, bounds, attrs: dict, props: dict) -> pystac.Item:
    geom, bbox = _lonlat(crs_wkt, bounds)
    t = acquisition_time(attrs)
    props = {**props, "pointmill:datetime_source": t["source"]}
    if t.get("start_datetime"):
        props["start_datetime"] = t["start_datetime"].isoformat()
        props["end_datetime"] = t["end_datetime"].isoformat()
    return pystac.Item(id=item_id, geometry=geom, bbox=bbox, datetime=t["datetime"], properties=props)


def _projection(item_or_asset, crs_wkt: str, *, shape=None, transform=None, bbox=None) -> None:
    from pyproj import CRS

    crs = CRS.from_user_input(crs_wkt)
    epsg = crs.to_epsg()
    proj = ProjectionExtension.ext(item_or_asset, add_if_missing=True) if isinstance(item_or_asset, pystac.Item) \
        else ProjectionExtension.ext(item_or_asset)
    proj.apply(code=f"EPSG:{epsg}" if epsg is not None else None,
               wkt2=None if epsg is not None else crs.to_wkt("WKT2_2019"),
               shape=list(shape) if shape is not None else None,
               transform=list(transform) if transform is not None else None,
               bbox=list(bounds_or(bbox)) if bbox is not None else None)


def bounds_or(b):
    return [float(v) for v in b]


def raster_item(cog, *, mosaic_attrs: dict, layer: str, href: str | None = None, item_id: str | None = None,
                extra: dict | None = None) -> pystac.Item:
    """The STAC item of a GeoTIFF export (read back from the file itself)."""
    import rasterio

    cog = Path(cog)
    with rasterio.open(cog) as ds:
        b = ds.bounds
        bounds = (b.left, b.bottom, b.right, b.top)
        wkt = ds.crs.to_wkt()
        shape, transform = [ds.height, ds.width], list(ds.transform)[:6]
        bands = []
        for i in range(ds.count):
            nd = ds.nodata
            nodata = "nan" if nd is not None and nd != nd else nd
            bands.append(RasterBand.create(nodata=nodata, data_type=_DTYPES.get(ds.dtypes[i]),
                                           unit=ds.units[i] or None, spatial_resolution=float(ds.res[0])))
        descriptions = list(ds.descriptions)
        from rasterio.enums import MaskFlags

        has_mask = MaskFlags.per_dataset in ds.mask_flag_enums[0]
    item = _item(item_id or f"{Path(mosaic_attrs.get('pointmill:name', 'mosaic')).stem}-{cog.stem}", wkt, bounds,
                 mosaic_attrs, {"pointmill:layer": layer, **(extra or {})})
    _projection(item, wkt, shape=shape, transform=transform, bbox=bounds)
    asset = pystac.Asset(href=href or cog.name, media_type=pystac.MediaType.COG, roles=["data"], title=layer,
                         description=("band descriptions: " + ", ".join(d or "" for d in descriptions)) +
                         ("; a mask band marks the cells that are not measured (the DTM's filled cells)"
                          if has_mask else ""))
    item.add_asset("data", asset)
    RasterExtension.ext(asset, add_if_missing=True).bands = bands
    return item


def vector_item(path, *, mosaic_attrs: dict, crs_wkt: str, bounds, count: int, media_type: str, what: str,
                href: str | None = None, item_id: str | None = None) -> pystac.Item:
    """The STAC item of a vector export (footprints, morphology grid) or a table folder."""
    path = Path(path)
    item = _item(item_id or f"{Path(mosaic_attrs.get('pointmill:name', 'mosaic')).stem}-{path.stem}", crs_wkt,
                 bounds, mosaic_attrs, {"pointmill:product": what, "pointmill:features": int(count)})
    _projection(item, crs_wkt, bbox=bounds)
    item.add_asset("data", pystac.Asset(href=href or path.name, media_type=media_type, roles=["data"], title=what))
    return item


def mosaic_item(mosaic, href: str | None = None) -> pystac.Item:
    """The STAC item of a mosaic: one Zarr asset, one GDAL-readable asset per layer (raster extension)."""
    from pointmill.workers.mosaic import Mosaic

    m = mosaic if isinstance(mosaic, Mosaic) else Mosaic.open(mosaic)
    base = m.grids["base"][0]
    item = _item(m.attrs.get("pointmill:name") or Path(str(m.store)).stem, m.crs_wkt, base.bounds, m.attrs,
                 {"pointmill:layers": sorted(m.layers), "pointmill:products": m.attrs.get("pointmill:spec", {})
                  .get("products", [])})
    _projection(item, m.crs_wkt, shape=base.shape, transform=base.transform, bbox=base.bounds)
    root = href or str(m.store)
    item.add_asset("zarr", pystac.Asset(href=root, media_type="application/vnd+zarr", roles=["data"],
                                        title="Zarr mosaic (open with xarray.open_zarr or GDAL's ZARR driver)"))
    for name, info in sorted(m.layers.items()):
        lv = m.levels(name)[0]
        a = pystac.Asset(href=f"{root}#{m.array_path(name)}", media_type="application/vnd+zarr",
                         roles=["data"], title=info.long_name,
                         extra_fields={"gdal:name": m.gdal_name(name), "pointmill:grid": info.grid,
                                       "pointmill:levels": len(m.levels(name)),
                                       "pointmill:overview_reduction": info.reduction})
        item.add_asset(name, a)
        _projection(a, m.crs_wkt, shape=lv.shape, transform=lv.transform)
        nodata = "nan" if info.nodata is None else info.nodata
        RasterExtension.ext(a, add_if_missing=True).bands = [
            RasterBand.create(nodata=nodata, data_type=_DTYPES.get(info.dtype), unit=info.units or None,
                              spatial_resolution=float(lv.cell))]
    return item


def write_item(item: pystac.Item, path) -> Path:
    path = Path(path)
    d = item.to_dict(include_self_link=False, transform_hrefs=False)
    path.write_text(json.dumps(d, indent=2))
    return path


def products_collection(mosaic, out_dir, *, exports=(), catalog_stac=None, collection_id: str | None = None
                        ) -> pystac.Collection:
    """A STAC collection under ``out_dir``: the mosaic's item and one item per export item file.

    ``exports``: STAC item JSON files written beside exports (``export(..., stac=True)``); their
    assets are re-linked to where the files are. ``catalog_stac``: the catalogue's STAC
    collection.json (``pointmill catalog stac``), linked as ``derived_from``.
    """
    import os

    from pointmill.workers.mosaic import Mosaic

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    m = mosaic if isinstance(mosaic, Mosaic) else Mosaic.open(mosaic)
    items = [mosaic_item(m)]
    for p in exports:
        p = Path(p)
        d = json.loads(p.read_text())
        it = pystac.Item.from_dict(d)
        for a in it.assets.values():  # the asset sits beside its item file
            if not ("://" in a.href or os.path.isabs(a.href)):
                a.href = str((p.parent / a.href).resolve())
        items.append(it)
    boxes = [it.bbox for it in items]
    starts = [it.common_metadata.start_datetime or it.datetime for it in items]
    ends = [it.common_metadata.end_datetime or it.datetime for it in items]
    extent = pystac.Extent(
        pystac.SpatialExtent([[min(b[0] for b in boxes), min(b[1] for b in boxes),
                               max(b[2] for b in boxes), max(b[3] for b in boxes)]]),
        pystac.TemporalExtent([[min(starts), max(ends)]]))
    name = Path(str(m.store)).stem
    coll = pystac.Collection(id=collection_id or f"{name}-products", extent=extent, license="other",
                             description=f"pointmill products of the mosaic {m.store}: the Zarr mosaic and its exports")
    for it in items:
        coll.add_item(it)
    coll.stac_extensions = sorted(set(coll.stac_extensions) | {ProjectionExtension.get_schema_uri(),
                                                              RasterExtension.get_schema_uri()})
    if catalog_stac is not None:
        coll.add_link(pystac.Link("derived_from", str(Path(catalog_stac).resolve()), media_type="application/json",
                                  title="the LiDAR files (pointmill catalogue)"))
    coll.normalize_hrefs(str(out_dir))
    coll.save(catalog_type=pystac.CatalogType.SELF_CONTAINED)
    return coll
