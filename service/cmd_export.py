"""``pointmill export ...``: parses the options and calls :func:`service.export.export`."""
from __future__ import annotations

import sys
from pathlib import Path


MOSAIC_HELP = "the mosaic (a .zarr folder written by pointmill run)"


def register(sub):
    p = sub.add_parser("export", help="export map products from a mosaic")
    esub = p.add_subparsers(dest="export_command", metavar="PRODUCT")
    esub.required = True

    q = esub.add_parser("quicklook", help="PNG of the DSM, DTM and CHM (hillshades, colour bars, scale bar)")
    q.add_argument("mosaic", help=MOSAIC_HELP)
    q.add_argument("--out", help="PNG path (default: beside the mosaic)")
    q.add_argument("--max-size", type=int, default=1600, help="longest side in pixels (default 1600)")
    q.add_argument("--title", help="title (default: the area and the acquisition date)")
    q.set_defaults(func=cmd_export, kind="quicklook")

    c = esub.add_parser("cog", help="Cloud-Optimized GeoTIFF of any layer, with a STAC item beside it")
    c.add_argument("mosaic", help=MOSAIC_HELP)
    c.add_argument("--layer", default="dtm", help="dsm, dtm, chm, dtm_filled, building_height, lambda_p, "
                                                  "lambda_f, z0_kanda ... (default dtm)")
    c.add_argument("--level", type=int, default=0, help="overview level (default 0: full resolution)")
    c.add_argument("--bbox", type=float, nargs=4, metavar=("XMIN", "YMIN", "XMAX", "YMAX"),
                   help="area in the mosaic CRS (default: the whole layer)")
    c.add_argument("--direction", type=int, help="one wind direction (index) of a per-direction layer "
                                                 "(default: one band per direction)")
    c.add_argument("--filled", choices=["mask", "nodata", "keep"], default="mask",
                   help="DTM cells filled without ground nearby: a mask band (default), nodata, or unmarked")
    c.add_argument("--out", help="GeoTIFF path (default: <mosaic>.<layer>.tif)")
    c.add_argument("--no-stac", action="store_true", help="do not write the STAC item")
    c.set_defaults(func=cmd_export, kind="cog")

    for kind, what in (("footprints", "building footprints from the mosaic's building_height"),
                       ("morphology", "the morphology grid: one polygon per cell, every layer, λf per direction")):
        f = esub.add_parser(kind, help=f"{what} (GeoPackage, FlatGeobuf or GeoParquet, from the suffix)")
        f.add_argument("mosaic", help=MOSAIC_HELP)
        f.add_argument("--out", required=True, help=".gpkg, .fgb or .parquet")
        if kind == "footprints":
            f.add_argument("--min-area", type=float, default=4.0, help="drop regions smaller than this (m², default 4)")
        else:
            f.add_argument("--level", type=int, default=0, help="overview level of the morphology grid")
        f.add_argument("--no-stac", action="store_true", help="do not write the STAC item")
        f.set_defaults(func=cmd_export, kind=kind)

    u = esub.add_parser("umep", help="UMEP morphometric tables (isotropic + one anisotropic per cell) and their grid")
    u.add_argument("mosaic", help=MOSAIC_HELP)
    u.add_argument("--out", required=True, help="folder")
    u.add_argument("--method", choices=["kanda", "macdonald"], default="kanda", help="roughness method")
    u.add_argument("--grid", choices=["gpkg", "fgb", "parquet"], default="gpkg", help="format of the grid layer")
    u.set_defaults(func=cmd_export, kind="umep")

    s = esub.add_parser("stac", help="STAC collection of the mosaic and its exports, linked to the catalogue's")
    s.add_argument("mosaic", help=MOSAIC_HELP)
    s.add_argument("--out", required=True, help="folder")
    s.add_argument("--exports", nargs="*", default=[], metavar="ITEM.json",
                   help="STAC item files written beside exports (pointmill export cog ... writes one)")
    s.add_argument("--catalog-stac", help="the catalogue's collection.json (pointmill catalog stac)")
    s.set_defaults(func=cmd_export, kind="stac")


def _options(args) -> dict:
    kind = args.kind
    if kind == "quicklook":
        return {"max_size": args.max_size, "title": args.title}
    if kind == "cog":
        o = {"layer": args.layer, "level": args.level, "filled": args.filled, "stac": not args.no_stac}
        if args.bbox:
            o["bbox"] = args.bbox
        if args.direction is not None:
            o["direction"] = args.direction
        return o
    if kind == "footprints":
        return {"min_area": args.min_area, "stac": not args.no_stac}
    if kind == "morphology":
        return {"level": args.level, "stac": not args.no_stac}
    if kind == "umep":
        return {"method": args.method, "grid": args.grid}
    return {"exports": args.exports, "catalog_stac": args.catalog_stac}


def _default_out(args) -> str:
    base = str(args.mosaic).rstrip("/").removesuffix(".zarr")
    if args.kind == "quicklook":
        return base + "_quicklook.png"
    return f"{base}.{args.layer}.tif"


def check_mosaic(path: str) -> None:
    """Refuse, naming it, a mosaic argument that is not a pointmill mosaic."""
    from pointmill.errors import OptionError

    from .modes import output_state

    state = output_state(str(path))
    if state == "absent":
        raise OptionError("mosaic", f"no mosaic at {path}; make one with 'pointmill run' (or check the path)")
    if state == "other":
        raise OptionError("mosaic", f"{path} is not a pointmill mosaic (a Zarr folder written by 'pointmill run')")


def cmd_export(args) -> int:
    from .export import export

    check_mosaic(args.mosaic)
    out = args.out or _default_out(args)
    paths = export(args.mosaic, args.kind, out, **_options(args))
    shown = paths[:2] if args.kind == "umep" else paths  # the isotropic table and the grid layer
    for p in shown:
        print(p)
    if args.kind == "umep":
        print(f"{len(paths) - 2} anisotropic tables beside them in {Path(out)}", file=sys.stderr)
    return 0
