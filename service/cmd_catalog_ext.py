"""``pointmill catalog assign-crs | stac | vpc``: CRS assignments and STAC / VPC export.

Registered by service/cmd_catalog.py under ``pointmill catalog``. Parsing only; the work is in
catalog/assign.py and catalog/stac.py.
"""
from __future__ import annotations


def register(csub):
    a = csub.add_parser("assign-crs", help="assign (override) the CRS of catalogued files matching a glob")
    a.add_argument("glob", metavar="GLOB", help="absolute or relative path pattern, e.g. '/data/2019/*.laz' "
                                                "(quote it so the shell does not expand it)")
    a.add_argument("crs", metavar="CRS", nargs="?", help="e.g. EPSG:2154 or EPSG:2991+6360 (omit with --clear)")
    a.add_argument("--db", required=True, help="catalogue file (SQLite)")
    a.add_argument("--clear", action="store_true", help="remove the assignment; files fall back to their own tags")
    a.add_argument("--force", action="store_true", help="assign even when the CRS contradicts the coordinates")
    a.set_defaults(func=cmd_assign)

    s = csub.add_parser("stac", help="export the catalogue as a STAC collection (one item per file)")
    s.add_argument("--db", required=True, help="catalogue file (SQLite)")
    s.add_argument("--out", required=True, help="folder for collection.json and the items")
    s.add_argument("--id", default="pointmill-catalog", help="collection id (default pointmill-catalog)")
    s.add_argument("--title", default=None, help="collection title (default: none)")
    s.set_defaults(func=cmd_stac)

    v = csub.add_parser("vpc", help="export the catalogue as a PDAL/QGIS virtual point cloud (.vpc)")
    v.add_argument("--db", required=True, help="catalogue file (SQLite)")
    v.add_argument("--out", required=True, help="output .vpc file")
    v.set_defaults(func=cmd_vpc)


def cmd_assign(args) -> int:
    from pointmill.catalog.assign import assign_crs
    from pointmill.catalog.db import Catalog
    from pointmill.errors import OptionError

    if args.clear == (args.crs is not None):
        raise OptionError("crs", "give a CRS, or --clear to remove the assignment (not both)")
    with Catalog(args.db) as cat:
        res = assign_crs(cat, args.glob, None if args.clear else args.crs, force=args.force)
    what = "cleared" if args.clear else f"assigned {args.crs}"
    print(f"{what}: {len(res.assigned)} files ({len(res.released)} released from quarantine), "
          f"{len(res.unchanged)} unchanged, {len(res.refused)} refused (scan {res.scan_id})")
    for path, why in res.refused:
        print(f"  refused {path}: {why}")
    return 1 if res.refused and not res.assigned else 0


def cmd_stac(args) -> int:
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.stac import export_stac

    with Catalog(args.db, readonly=True) as cat:
        coll = export_stac(cat, args.out, collection_id=args.id, title=args.title)
    n = sum(1 for _ in coll.get_items())
    print(f"STAC collection {coll.id}: {n} items -> {coll.get_self_href()}")
    return 0


def cmd_vpc(args) -> int:
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.stac import export_vpc

    with Catalog(args.db, readonly=True) as cat:
        n = export_vpc(cat, args.out)
    print(f"virtual point cloud: {n} files -> {args.out}")
    return 0
