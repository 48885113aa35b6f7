"""National-scale catalogue benchmark: 10^5 files, scan rate, planning 10^6 chunks, COPC read fraction.

    python bench/bench_catalog.py                 # everything, 100,000 files (about 120 MB of headers)
    python bench/bench_catalog.py --files 20000   # smaller
    python bench/bench_catalog.py --skip-scan --workdir DIR   # reuse a catalogue built before

What it does:
1. writes N header-only LAS 1.4 files (a real header and WKT VLR each, claiming 10^6 points, no
   point records) laid out as a grid of 1 km squares over ~317 x 316 km of southern Germany, in three CRSs: ETRS89 /
   UTM 32N, DHDN / Gauss-Kruger zone 4 and ETRS89 / UTM 33N + DHHN2016 height (compound);
2. scans them with ``catalog.scan.scan`` (header and VLRs only) and reports files/s;
3. in a fresh process (so its peak memory is its own), plans a job over the whole area in
   EPSG:25832 with 316 m tiles (>= 10^6 chunks) and streams every chunk task, pickled as it would
   be sent to the runner, reporting time and peak RSS;
4. reads boxes of 1/4, 1/16 and 1/64 of the area of every COPC sample file in ../shared/data and
   reports bytes read / file size.
"""
from __future__ import annotations

import argparse
import io
import json
import pickle
import resource
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DATA = REPO.parent / "shared" / "data"

MOSAIC_CRS = "EPSG:25832"
FILE_CRSS = ["EPSG:25832", "EPSG:31468", "EPSG:25833+7837"]
X_CENTRE, Y0, SIDE = 650_000.0, 5_300_000.0, 1000.0  # grid centred near 11 E, from 47.8 N
LON_SPLITS = (10.3, 11.7)  # UTM 32 west of 10.3 E, Gauss-Kruger 4 to 11.7 E, UTM 33 east of it
TILE, CELL, BUFFER = 316.0, 1.0, 20.0


def _template(crs: str) -> bytes:
    """A LAS 1.4 header + WKT VLR with no points, as bytes."""
    import laspy
    import pyproj

    h = laspy.LasHeader(point_format=6, version="1.4")
    h.add_crs(pyproj.CRS.from_user_input(crs))
    h.scales = np.array([0.01, 0.01, 0.01])
    buf = io.BytesIO()
    with laspy.open(buf, mode="w", header=h, closefd=False):
        pass
    return buf.getvalue()


def _patch(tpl: bytes, mins, maxs, n_points: int) -> bytes:
    b = bytearray(tpl)
    struct.pack_into("<3d", b, 155, mins[0], mins[1], 0.0)  # offsets
    struct.pack_into("<6d", b, 179, maxs[0], mins[0], maxs[1], mins[1], maxs[2], mins[2])
    struct.pack_into("<I", b, 107, 0)  # legacy count (0 for point format 6)
    struct.pack_into("<Q", b, 247, n_points)
    struct.pack_into("<Q", b, 255, n_points)  # all first returns
    return bytes(b)


def generate(root: Path, n_files: int) -> dict:
    import pyproj

    cols = int(np.ceil(np.sqrt(n_files)))
    rows = int(np.ceil(n_files / cols))
    ii, jj = np.meshgrid(np.arange(cols), np.arange(rows))
    ii, jj = ii.ravel()[:n_files], jj.ravel()[:n_files]
    x0 = X_CENTRE - cols * SIDE / 2 + ii * SIDE
    y0 = Y0 + jj * SIDE
    lon, _ = pyproj.Transformer.from_crs(MOSAIC_CRS, "EPSG:4326", always_xy=True).transform(x0 + SIDE / 2,
                                                                                        y0 + SIDE / 2)
    group = np.searchsorted(np.asarray(LON_SPLITS), np.asarray(lon))  # each file in the CRS of its zone
    t0 = time.time()
    for g, crs in enumerate(FILE_CRSS):
        idx = np.nonzero(group == g)[0]
        if not len(idx):
            continue
        tpl = _template(crs)
        tr = pyproj.Transformer.from_crs(MOSAIC_CRS, crs, always_xy=True)
        # native bounds: the 1 km square's outline (densified) carried into the file's CRS
        t = np.linspace(0, 1, 9)
        ex = np.concatenate([t, np.ones_like(t), 1 - t, np.zeros_like(t)]) * SIDE
        ey = np.concatenate([np.zeros_like(t), t, np.ones_like(t), 1 - t]) * SIDE
        xs = (x0[idx, None] + ex[None, :]).ravel()
        ys = (y0[idx, None] + ey[None, :]).ravel()
        nx, ny = tr.transform(xs, ys)
        nx = np.asarray(nx).reshape(len(idx), -1)
        ny = np.asarray(ny).reshape(len(idx), -1)
        for k, i in enumerate(idx):
            sub = root / f"g{g}" / f"r{int(jj[i]):04d}"
            if k == 0 or not sub.exists():
                sub.mkdir(parents=True, exist_ok=True)
            data = _patch(tpl, (nx[k].min(), ny[k].min(), 100.0), (nx[k].max(), ny[k].max(), 250.0), 1_000_000)
            (sub / f"f_{int(ii[i]):04d}_{int(jj[i]):04d}.las").write_bytes(data)
    return {"files": int(n_files), "cols": cols, "rows": rows, "seconds": time.time() - t0,
            "per_crs": {c: int((group == g).sum()) for g, c in enumerate(FILE_CRSS)},
            "bytes": int(sum(f.stat().st_size for f in root.rglob("*.las")))}


def run_scan(root: Path, db: Path, threads: int) -> dict:
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan

    with Catalog(db) as cat:
        t0 = time.time()
        res = scan(cat, [root], threads=threads)
        dt = time.time() - t0
        c = res.counts()
        t1 = time.time()
        res2 = scan(cat, [root], threads=threads)  # rescan: nothing changed
        dt2 = time.time() - t1
        summ = cat.summary()
    n = c["added"] + c["changed"]
    return {"scanned": n, "quarantined": c["quarantined"], "seconds": dt, "files_per_s": n / dt,
            "rescan_unchanged": res2.unchanged, "rescan_seconds": dt2, "catalogue_files": summ["files"],
            "catalogue_points": summ["points"], "db_bytes": db.stat().st_size}


def run_plan(db: Path) -> dict:
    """Plan the whole area and stream every chunk (pickled, as if submitted). Run in a fresh process."""
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.grid import MosaicLayout, TileGrid
    from pointmill.catalog.plan import catalog_extent, plan_chunks

    t0 = time.time()
    with Catalog(db, readonly=True) as cat:
        extent = catalog_extent(cat, MOSAIC_CRS)
        layout = MosaicLayout.covering(TileGrid(TILE, CELL), extent)
        t1 = time.time()
        plan = plan_chunks(cat, layout, MOSAIC_CRS, BUFFER)
        t2 = time.time()
        n = refs = max_files = 0
        for task in plan.tasks():  # what the runner's bounded submission stream consumes
            n += 1
            refs += len(task.files)
            max_files = max(max_files, len(task.files))
        t3 = time.time()
        nbytes = 0
        for task in plan.tasks():  # the same stream, pickled as dask would ship it
            nbytes += len(pickle.dumps(task, protocol=pickle.HIGHEST_PROTOCOL))
        t4 = time.time()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB
    return {"layout_tiles": layout.ntiles_x * layout.ntiles_y, "chunks": n, "file_refs": refs,
            "max_files_per_chunk": max_files, "extent_seconds": t1 - t0, "plan_seconds": t2 - t1,
            "stream_seconds": t3 - t2, "total_seconds": t3 - t0, "pickled_bytes": nbytes,
            "pickle_stream_seconds": t4 - t3,
            "peak_rss_bytes": rss}


def _synthetic_copc(path: Path, n: int) -> Path:
    from pointmill.testing.copc import write_copc

    rng = np.random.default_rng(7)
    x = rng.uniform(600_000, 601_000, n)  # one 1 km LiDAR tile, n / 10^6 points per m2
    y = rng.uniform(5_500_000, 5_501_000, n)
    z = 300 + 20 * np.sin(x / 90.0) + 15 * np.cos(y / 70.0) + rng.gamma(1.0, 3.0, n)
    write_copc(path, x, y, z, rng.integers(1, 7, n).astype(np.uint8), crs="EPSG:25832")
    return path


def run_copc(work: Path, n_synthetic: int) -> list[dict]:
    import laspy

    from pointmill.workers.copc import copc_node_count, read_copc_box

    out = []
    files = sorted(DATA.glob("*/*.copc.laz")) if DATA.exists() else []
    if n_synthetic:
        t0 = time.time()
        files.append(_synthetic_copc(work / "synthetic_1km.copc.laz", n_synthetic))
        print(f"  wrote synthetic COPC ({n_synthetic:,} points) in {time.time() - t0:.1f} s", flush=True)
    for p in files:
        h = laspy.open(str(p)).header
        x0, y0, x1, y1 = h.mins[0], h.mins[1], h.maxs[0], h.maxs[1]
        nodes, total = copc_node_count(p)
        # 1 = whole file; 0.0841 = a 250 m tile + 20 m buffers (290 m) of a 1 km file
        for frac in (1.0, 0.25, 0.29 ** 2, 0.0625, 1 / 64):
            s = np.sqrt(frac)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            w, hgt = (x1 - x0) * s / 2, (y1 - y0) * s / 2
            t0 = time.time()
            r = read_copc_box(p, (cx - w, cy - hgt, cx + w, cy + hgt))
            out.append({"file": str(p.relative_to(DATA)) if DATA in p.parents else p.name, "area_fraction": frac, "nodes": f"{r['nodes_read']}/{nodes}",
                        "points_in_box": int(len(r["points"]["x"])), "points_decoded": r["points_read"],
                        "points_total": total, "bytes_read": r["bytes_read"], "file_size": r["file_size"],
                        "read_fraction": r["bytes_read"] / r["file_size"], "seconds": time.time() - t0})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--files", type=int, default=100_000)
    ap.add_argument("--workdir", type=Path, default=None, help="where files and catalogue go (default: temp)")
    ap.add_argument("--threads", type=int, default=2, help="scan threads")
    ap.add_argument("--skip-scan", action="store_true", help="reuse WORKDIR/catalog.sqlite")
    ap.add_argument("--copc-only", action="store_true", help="only the COPC read-fraction part")
    ap.add_argument("--copc-points", type=int, default=8_000_000, help="points of the synthetic 1 km COPC tile")
    ap.add_argument("--plan-only", type=Path, default=None, help=argparse.SUPPRESS)  # child process mode
    args = ap.parse_args(argv)

    if args.plan_only is not None:
        print(json.dumps(run_plan(args.plan_only)))
        return 0

    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="pointmill-bench-catalog-")
        work = Path(tmp.name)
    else:
        work = args.workdir
        work.mkdir(parents=True, exist_ok=True)
    files_dir, db = work / "files", work / "catalog.sqlite"
    report: dict = {}
    try:
        if args.copc_only:
            report["copc"] = run_copc(work, args.copc_points)
        if not args.skip_scan and not args.copc_only:
            if db.exists():
                db.unlink()
            print(f"generating {args.files} header-only files in {files_dir} ...", flush=True)
            report["generate"] = generate(files_dir, args.files)
            print(f"  {report['generate']}", flush=True)
            print("scanning ...", flush=True)
            report["scan"] = run_scan(files_dir, db, args.threads)
            print(f"  {report['scan']}", flush=True)
        if not args.copc_only:
            print("planning in a fresh process ...", flush=True)
            child = subprocess.run([sys.executable, __file__, "--plan-only", str(db)], capture_output=True,
                                   text=True, check=True)
            report["plan"] = json.loads(child.stdout.strip().splitlines()[-1])
            print(f"  {report['plan']}", flush=True)
            print("COPC range reads ...", flush=True)
            report["copc"] = run_copc(work, args.copc_points)
    finally:
        if tmp is not None:
            tmp.cleanup()

    print("\n=== catalogue benchmark ===")
    if "scan" in report:
        s = report["scan"]
        print(f"catalogue: {s['catalogue_files']:,} files ({s['catalogue_points']:,} points claimed), "
              f"SQLite {s['db_bytes'] / 1e6:.1f} MB")
        print(f"scan: {s['scanned']:,} files in {s['seconds']:.1f} s = {s['files_per_s']:.0f} files/s "
              f"({args.threads} threads); rescan of unchanged files: {s['rescan_seconds']:.1f} s")
    p = report.get("plan")
    ok = p is not None and p["total_seconds"] <= 60 and p["peak_rss_bytes"] <= 2 * 1024 ** 3
    if p is not None:
        print(f"plan: {p['chunks']:,} chunks ({p['file_refs']:,} file refs, max {p['max_files_per_chunk']} "
              f"files/chunk) in {p['total_seconds']:.1f} s (extent {p['extent_seconds']:.1f} + plan "
              f"{p['plan_seconds']:.1f} + stream {p['stream_seconds']:.1f}), peak RSS "
              f"{p['peak_rss_bytes'] / 2 ** 20:.0f} MiB -> {'PASS' if ok else 'FAIL'} (<= 60 s, <= 2 GB)")
        print(f"  pickling every task as well (dask submission payload): {p['pickle_stream_seconds']:.1f} s, "
              f"{p['pickled_bytes'] / 1e6:.0f} MB = {p['pickled_bytes'] / max(p['chunks'], 1):.0f} B/chunk")
    for c in report.get("copc", []):
        print(f"COPC {c['file']}: box {c['area_fraction']:.4f} of area -> nodes {c['nodes']}, "
              f"{c['points_in_box']:,}/{c['points_total']:,} pts, read {c['bytes_read']:,}/{c['file_size']:,} B "
              f"= {c['read_fraction']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
