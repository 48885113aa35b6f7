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
    ls.add_argument("--db", required=True, help="catalogue file (SQLite)")
    ls.add_argument("--status", choices=["ok", "quarantined", "removed", "all"], default="all",
                    help="only files in this state (default all)")
    ls.add_argument("--json", action="store_true", help="one JSON object per line")
    ls.set_defaults(func=cmd_list)

    info = csub.add_parser("info", help="summary of the catalogue: files, points, extent and CRSs, and its scans")
    info.add_argument("--db", required=True, help="catalogue file (SQLite)")
    info.set_defaults(func=cmd_info)

    from . import cmd_catalog_ext  # assign-crs, stac, vpc

    cmd_catalog_ext.register(csub)


def cmd_scan(args) -> int:
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan

    from .progress import ProgressDisplay

    from .cmd_run import _quiet_scan_log

    _check_scan_args(args)
    _quiet_scan_log()
    with Catalog(args.db) as cat:
        res = scan(cat, args.paths, assume_crs=args.assume_crs, threads=args.threads,
                   detect_removed=not args.keep_removed, progress=ProgressDisplay(interval=2.0).counter())
        c = res.counts()
        still = [(r.path, r.reason) for r in cat.files("quarantined") if r.path not in dict(res.quarantined)]
        print(f"scan {res.scan_id}: {c['added']} added, {c['changed']} changed, {c['removed']} removed, "
              f"{c['unchanged']} unchanged, {c['quarantined']} quarantined -> {args.db}"
              + (f" ({len(still)} quarantined before, still: pointmill catalog list --db {args.db} --status "
                 f"quarantined)" if still else ""))
        for path, reason in res.quarantined:
            print(f"  quarantined {path}: {reason}")
    return 0


def _check_scan_args(args) -> None:
    """Every problem with the scan's arguments, before the catalogue is created or touched."""
    from pathlib import Path

    from pointmill.catalog.crs import parse_user_crs

    from .spec import SpecError, unknown_crs

    errors = []
    for p in args.paths:
        if not Path(p).exists() and not (any(c in str(p) for c in "*?[") and list(Path().glob(str(p)))):
            errors.append(("PATH", f"no such file or folder: {p}"))
    if args.assume_crs is not None:
        try:
            parse_user_crs(args.assume_crs)
        except Exception as exc:  # noqa: BLE001 - pyproj's CRSError, our CRSError
            errors.append(("--assume-crs", unknown_crs(args.assume_crs, exc)))
    if errors:
        raise SpecError(errors, "command line")


def cmd_list(args) -> int:
    from pointmill.catalog.db import Catalog

    with Catalog(args.db, readonly=True) as cat:
        status = None if args.status == "all" else args.status
        for r in cat.files(status):
            crs = f"EPSG:{r.crs_epsg}" if r.crs_epsg else ("WKT" if r.crs_wkt else "-")
            if r.crs_source == "assumed":
                crs += " (assumed)"
            if r.assigned_crs:
                crs = f"{r.assigned_crs} (assigned; file says {crs})"
            if args.json:
                print(json.dumps({"path": r.path, "status": r.status, "reason": r.reason, "points": r.point_count,
                                  "format": r.point_format, "version": r.version, "crs": crs,
                                  "bounds": r.bounds, "copc": r.is_copc}))
            else:
                extra = f"  [{r.reason}]" if r.reason else ""
                print(f"{r.status:11s} {r.point_count:>10d} pts  pf{r.point_format} v{r.version}  {crs:24s} "
                      f"{r.path}{extra}")
    return 0


def cmd_info(args) -> int:
    import datetime as dt

    from pointmill.catalog.db import Catalog

    with Catalog(args.db, readonly=True) as cat:
        s = cat.summary()
        by = s["by_status"]
        print(f"catalogue {args.db}: {s['files']} usable file{'s' * (s['files'] != 1)}, {s['points']:,} points, {s['bytes'] / 1e6:.1f} MB"
              + "".join(f"; {by[k]} {k}" for k in ("quarantined", "removed") if by.get(k)))
        for line in crs_summary(list(cat.files("ok"))):
            print(line)
        scans = cat.scans()
        if scans:
            print("scans (id, finished, files added / changed / removed / unchanged / quarantined, what was scanned):")
        for sc in scans:
            when = dt.datetime.fromtimestamp(sc["finished"] or sc["started"]).strftime("%Y-%m-%d %H:%M:%S")
            roots = ", ".join(json.loads(sc["roots"] or "[]"))
            print(f"  {sc['id']:>3}  {when}  {sc['added']} / {sc['changed']} / {sc['removed']} / {sc['unchanged']} / "
                  f"{sc['quarantined']}  {roots}")
        if by.get("quarantined"):
            print(f"quarantined files: pointmill catalog list --db {args.db} --status quarantined")
    return 0


def crs_summary(records) -> list[str]:
    """One line per CRS of the usable files (files, points, extent in that CRS), and their lon/lat extent."""
    import numpy as np
    from pyproj import CRS

    from pointmill.catalog.crs import crs_label
    from pointmill.catalog.plan import file_boxes_in

    if not records:
        return ["no usable file"]
    groups: dict[str, list] = {}
    for r in records:
        groups.setdefault(r.effective_crs or "", []).append(r)
    lines = [f"CRS ({len(groups)}):"]
    for wkt, rs in sorted(groups.items(), key=lambda kv: -sum(r.point_count for r in kv[1])):
        try:
            crs = CRS.from_user_input(wkt)
            name = f"{crs_label(crs)} ({crs.name})" if crs_label(crs) != crs.name else crs.name
            unit = crs.axis_info[0].unit_name if crs.axis_info else ""
        except Exception:  # noqa: BLE001
            name, unit = "unknown CRS", ""
        b = np.array([r.bounds2d for r in rs], np.float64)
        unit = {"metre": "m", "meter": "m", "degree": "°", "US survey foot": "ftUS", "foot": "ft"}.get(unit, unit)
        lines.append(f"  {name}: {len(rs)} file{'s' * (len(rs) != 1)}, {sum(r.point_count for r in rs):,} points, "
                     f"x {b[:, 0].min():.2f}–{b[:, 2].max():.2f}, y {b[:, 1].min():.2f}–{b[:, 3].max():.2f} {unit}")
    ll = file_boxes_in(records, "EPSG:4326")
    ll = ll[np.isfinite(ll).all(axis=1)]
    if len(ll):
        lines.append(f"extent (lon/lat): {ll[:, 0].min():.5f}, {ll[:, 1].min():.5f} to {ll[:, 2].max():.5f}, "
                     f"{ll[:, 3].max():.5f}")
    return lines
