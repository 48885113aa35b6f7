"""``pointmill catalog ...``: scan files into a catalogue and inspect it."""
from __future__ import annotations

import json


def register(sub):
    p = sub.add_parser("catalog", help="build and inspect a catalogue of LAS/LAZ/COPC files")
    csub = p.add_subparsers(dest="catalog_command", metavar="SUBCOMMAND")
    csub.required = True

    s = csub.add_parser("scan", help="read the headers of files (recursively under folders) into the catalogue")
    s.add_argument("paths", nargs="+", metavar="PATH", help="files or folders of .las/.laz/.copc.laz")
    s.add_argument("--db", required=True, help="catalogue file (SQLite), created if missing")
    s.add_argument("--assume-crs", metavar="CRS", help="CRS for files that carry none, e.g. EPSG:2154")
    s.add_argument("--threads", type=int, default=4, help="header reads in parallel (default 4)")
    s.add_argument("--keep-removed", action="store_true",
                   help="do not mark as removed the known files under PATH that are gone")
    s.set_defaults(func=cmd_scan)

    ls = csub.add_parser("list", help="list the files of the catalogue")
    ls.add_argument("--db", required=True)
    ls.add_argument("--status", choices=["ok", "quarantined", "removed", "all"], default="all")
    ls.add_argument("--json", action="store_true", help="one JSON object per line")
    ls.set_defaults(func=cmd_list)

    info = csub.add_parser("info", help="summary of the catalogue and its scans")
    info.add_argument("--db", required=True)
    info.set_defaults(func=cmd_info)

    from . import cmd_catalog_ext  # assign-crs, stac, vpc

    cmd_catalog_ext.register(csub)


def cmd_scan(args) -> int:
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan

    from .progress import ProgressDisplay

    with Catalog(args.db) as cat:
        res = scan(cat, args.paths, assume_crs=args.assume_crs, threads=args.threads,
                   detect_removed=not args.keep_removed, progress=ProgressDisplay(interval=2.0).counter())
        c = res.counts()
        print(f"scan {res.scan_id}: {c['added']} added, {c['changed']} changed, {c['removed']} removed, "
              f"{c['unchanged']} unchanged, {c['quarantined']} quarantined -> {args.db}")
        for path, reason in res.quarantined:
            print(f"  quarantined {path}: {reason}")
    return 0


def cmd_list(args) -> int:
    from pointmill.catalog.db import Catalog

    with Catalog(args.db, readonly=True) as cat:
        status = None if args.status == "all" else args.status
        for r in cat.files(status):
            crs = f"EPSG:{r.crs_epsg}" if r.crs_epsg else ("WKT" if r.crs_wkt else "-")
            if r.assigned_crs:
                crs = f"{r.assigned_crs} (assigned; file says {crs})"
            if args.json:
                print(json.dumps({"path": r.path, "status": r.status, "reason": r.reason, "points": r.point_count,
                                  "format": r.point_format, "version": r.version, "crs": crs,
                                  "bounds": r.bounds, "copc": r.is_copc}))
            else:
                extra = f"  [{r.reason}]" if r.reason else ""
                print(f"{r.status:11s} {r.point_count:>10d} pts  pf{r.point_format} v{r.version}  {crs:14s} "
                      f"{r.path}{extra}")
    return 0


def cmd_info(args) -> int:
    from pointmill.catalog.db import Catalog

    with Catalog(args.db, readonly=True) as cat:
        s = cat.summary()
        print(f"{args.db}: {s['files']} usable files, {s['points']:,} points, {s['bytes'] / 1e6:.1f} MB; "
              f"by status {s['by_status']}; latest scan {s['latest_scan']}")
        for sc in cat.scans():
            print(f"  scan {sc['id']}: +{sc['added']} ~{sc['changed']} -{sc['removed']} ={sc['unchanged']} "
                  f"quarantined {sc['quarantined']}")
    return 0
