"""``pointmill export ...``: map products from a mosaic (quicklook, COG + STAC item, footprints, UMEP)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def register(sub):
    p = sub.add_parser("export", help="export map products from a mosaic")
    esub = p.add_subparsers(dest="export_command", metavar="PRODUCT")
    esub.required = True

    q = esub.add_parser("quicklook", help="PNG of the DSM, DTM and CHM (hillshaded, decimated)")
    q.add_argument("mosaic")
    q.add_argument("--out", help="PNG path (default: beside the mosaic)")
    q.add_argument("--max-size", type=int, default=1600, help="longest side in pixels")
    q.set_defaults(func=cmd_quicklook)

    c = esub.add_parser("cog", help="Cloud-Optimized GeoTIFF of one layer, with a STAC item beside it")
    c.add_argument("mosaic")
    c.add_argument("--layer", default="dtm", help="dsm, dtm, chm, building_height, ... (default dtm)")
    c.add_argument("--out", help="GeoTIFF path (default: <mosaic>.<layer>.tif)")
    c.add_argument("--no-stac", action="store_true", help="do not write the STAC item")
    c.set_defaults(func=cmd_cog)

    f = esub.add_parser("footprints", help="building footprints (GeoParquet) from the mosaic's building_height")
    f.add_argument("mosaic")
    f.add_argument("--out", required=True, help="GeoParquet path")
    f.add_argument("--min-area", type=float, default=4.0, help="drop regions smaller than this (m², default 4)")
    f.set_defaults(func=cmd_footprints)

    u = esub.add_parser("umep", help="UMEP morphometric tables (one per morphology cell + the isotropic table)")
    u.add_argument("mosaic")
    u.add_argument("--out", required=True, help="folder")
    u.add_argument("--method", choices=["kanda", "macdonald"], default="kanda", help="roughness method")
    u.set_defaults(func=cmd_umep)


def _group(path):
    import zarr

    from pointmill.catalog.errors import PointmillError

    if not Path(path).exists():
        raise PointmillError(f"no mosaic at {path}")
    return zarr.open_group(str(path), mode="r")


def cmd_quicklook(args) -> int:
    from .export import quicklook

    out = args.out or str(Path(args.mosaic).with_suffix("")) + "_quicklook.png"
    print(quicklook(args.mosaic, out, max_size=args.max_size))
    return 0


def write_cog(mosaic: str, layer: str, out: str) -> Path:
    """Write one base-grid layer of ``mosaic`` as a COG (DEFLATE, internal tiles, overviews)."""
    import tempfile

    import rasterio
    import rasterio.shutil
    from rasterio.transform import Affine

    from pointmill.catalog.errors import PointmillError

    from pointmill.workers.mosaic import Mosaic

    g = _group(mosaic)
    m = Mosaic.open(mosaic)
    if layer not in m.layers or m.layers[layer].grid != "base":
        raise PointmillError(f"{mosaic} has no base-grid layer {layer!r}")
    arr = m.read(layer, masked=False).data
    a, b, c, d, e, f = g.attrs["spatial:transform"]
    nodata = float("nan") if arr.dtype.kind == "f" else int(g[layer].fill_value)
    profile = dict(driver="GTiff", width=arr.shape[1], height=arr.shape[0], count=1, dtype=arr.dtype.name,
                   crs=g.attrs["proj:wkt2"], transform=Affine(a, b, c, d, e, f), nodata=nodata, tiled=True,
                   blockxsize=512, blockysize=512)
    out = Path(out)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src.tif"
        with rasterio.open(src, "w", **profile) as dst:
            dst.write(arr, 1)
            dst.update_tags(1, long_name=g[layer].attrs.get("long_name", layer), units=g[layer].attrs.get("units", ""))
        rasterio.shutil.copy(src, out, driver="COG", compress="DEFLATE", overviews="AUTO",
                             predictor=3 if arr.dtype.kind == "f" else 2)
    return out


def stac_item_for(cog: Path, mosaic: str, layer: str) -> Path:
    """A STAC item (projection extension) describing the COG, written beside it."""
    from datetime import datetime, timezone

    import pystac
    import rasterio
    from pyproj import Transformer
    from pystac.extensions.projection import ProjectionExtension

    with rasterio.open(cog) as ds:
        b = ds.bounds
        epsg = ds.crs.to_epsg()
        shape = [ds.height, ds.width]
        transform = list(ds.transform)[:6]
        wkt = ds.crs.to_wkt()
    tr = Transformer.from_crs(wkt, "EPSG:4326", always_xy=True)
    lon0, lat0, lon1, lat1 = tr.transform_bounds(b.left, b.bottom, b.right, b.top, densify_pts=21)
    geom = {"type": "Polygon", "coordinates": [[[lon0, lat0], [lon1, lat0], [lon1, lat1], [lon0, lat1], [lon0, lat0]]]}
    item = pystac.Item(id=f"{Path(mosaic).stem}-{layer}", geometry=geom, bbox=[lon0, lat0, lon1, lat1],
                       datetime=datetime.now(timezone.utc), properties={"pointmill:layer": layer,
                                                                        "pointmill:mosaic": str(mosaic)})
    item.add_asset("data", pystac.Asset(href=cog.name, media_type=pystac.MediaType.COG, roles=["data"],
                                        title=layer))
    proj = ProjectionExtension.ext(item, add_if_missing=True)
    proj.epsg = epsg
    if epsg is None:
        proj.wkt2 = wkt
    proj.shape = shape
    proj.transform = transform
    proj.bbox = [b.left, b.bottom, b.right, b.top]
    path = cog.with_suffix(".json")
    path.write_text(json.dumps(item.to_dict(), indent=2))
    return path


def cmd_cog(args) -> int:
    out = args.out or f"{str(args.mosaic).rstrip('/').removesuffix('.zarr')}.{args.layer}.tif"
    cog = write_cog(args.mosaic, args.layer, out)
    print(cog)
    if not args.no_stac:
        print(stac_item_for(cog, args.mosaic, args.layer))
    return 0


def cmd_footprints(args) -> int:
    from pointmill.workers.footprints import footprints, write_geoparquet

    from pointmill.catalog.errors import PointmillError

    g = _group(args.mosaic)
    if "building_height" not in g:
        raise PointmillError(f"{args.mosaic} has no building_height layer: run the job with products "
                             "including 'morphology'")
    bh = np.asarray(g["building_height"][:], np.float64)
    cell = float(g.attrs["pointmill:layout"]["cell"])
    xmin, _, _, ymax = g.attrs["spatial:bbox"]
    table = footprints(bh, cell, xmin, ymax, min_area=args.min_area)
    path = write_geoparquet(table, args.out, crs=g.attrs["proj:wkt2"])
    print(f"{table.num_rows} footprints -> {path}")
    return 0


def cmd_umep(args) -> int:
    from pointmill.workers.morphology import MorphologyParams, write_umep_tables
    from pointmill.workers.morphology_stage import MORPH_LAYERS

    from pointmill.catalog.errors import PointmillError

    g = _group(args.mosaic)
    if "morphology" not in g:
        raise PointmillError(f"{args.mosaic} has no morphology layers: run the job with 'morphology' in products")
    spec = g.attrs["pointmill:spec"]
    params = MorphologyParams(**spec.get("morphology", {}))
    result = {k: np.asarray(g["morphology"][k][:], np.float64) for k in MORPH_LAYERS if k in g["morphology"]}
    lp = result["lambda_p"]
    rows, cols = np.nonzero(np.isfinite(lp))
    cells = list(zip(rows.tolist(), cols.tolist()))
    ids = [int(r * lp.shape[1] + c + 1) for r, c in cells]  # row-major ids over the mosaic's morphology grid
    paths = write_umep_tables(result, params, args.out, cells, method=args.method, ids=ids)
    print(f"{len(paths)} files -> {args.out} (grid ids row-major from the north-west, "
          f"{lp.shape[0]} x {lp.shape[1]} cells of {params.cell:g} m)", file=sys.stderr)
    return 0
