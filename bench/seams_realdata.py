"""Issue #10's seam table on real data: the same job at two tile sizes, compared cell by cell.

    python bench/seams_realdata.py [--data ../shared/data] [--dask]

Rows (as in the issue):

* IGN urban tiles (six 50 m LAS 1.4 tiles), ``pointmill run --input … --cell 0.5 --tile 25``
  against ``--tile 100`` (the spec ``pointmill run --input`` builds: area = the data);
* the same with job files over ``area = [770500, 6277500, 770700, 6277600]``: ``[noise]
  enabled = false``; then also ``[ground] method = "existing"``; then also ``[dtm] thin = 0``;
* lasR forest tiles, ``--cell 1.0``, tile 25 against 100, defaults.

For each row, over the cells both mosaics cover (``xr.align(..., join="inner")``): how
many DSM / DTM / CHM cells differ by more than 1e-3 m and the worst difference, how many
cells are NaN in one mosaic only, and how many ``dtm_filled`` flags differ. Also the
points kept in the tiles against the points of the files (after the reader's drop of
withheld and class 7/18 points). Chunks run serially in this process (``run_serial``: the
same ``run_chunk`` as a Dask worker), or on a LocalCluster with ``--dask``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

AREA = [770500.0, 6277500.0, 770700.0, 6277600.0]


def compare(a, b) -> dict:
    import xarray as xr

    A, B = xr.align(xr.open_zarr(a), xr.open_zarr(b), join="inner")
    out = {}
    for name in ("dsm", "dtm", "chm"):
        va, vb = A[name].values.astype(np.float64), B[name].values.astype(np.float64)
        na, nb = np.isnan(va), np.isnan(vb)
        d = np.abs(va - vb)[~na & ~nb]
        out[name] = (int((d > 1e-3).sum()), float(d.max()) if d.size else 0.0, int((na != nb).sum()))
    fa, fb = A["dtm_filled"].values, B["dtm_filled"].values  # xarray reads the 255 of no data as NaN
    out["dtm_filled"] = int((~((fa == fb) | (np.isnan(fa) & np.isnan(fb)))).sum())
    out["cells"] = int(A["dsm"].size)
    return out


def file_points(files) -> int:
    import laspy

    n = 0
    for f in files:
        las = laspy.read(f)
        keep = ~np.isin(np.asarray(las.classification), (7, 18))
        try:
            keep &= ~np.asarray(las.withheld, bool)
        except (AttributeError, ValueError):
            pass
        n += int(keep.sum())
    return n


def run(spec, dask: bool):
    from pointmill.service.job import run_serial
    from pointmill.workers import reader

    reader.CACHE.clear()
    t0 = time.perf_counter()
    if dask:
        from pointmill.service.cmd_run import execute

        execute(spec, quiet=True)
        pts = None
    else:
        res = run_serial(spec)
        pts = sum(r.points for r in res)
    return time.perf_counter() - t0, pts


def fmt(c: dict) -> str:
    cells = []
    for name in ("dsm", "dtm", "chm"):
        n, worst, nan = c[name]
        s = "identical" if n == 0 and nan == 0 else f"{n} cells, worst {worst:.3f} m"
        if nan:
            s += f", {nan} NaN in one only"
        cells.append(s)
    return " | ".join(cells) + f" | {c['dtm_filled']}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--dask", action="store_true", help="run each job on a LocalCluster, as `pointmill run` does")
    ap.add_argument("--only", choices=("ign", "lasr"), help="only the IGN rows, or only the lasR row")
    args = ap.parse_args(argv)
    from pointmill.service.cmd_run import spec_from_inputs
    from pointmill.service.spec import JobSpec

    data = Path(args.data)
    ign = sorted((data / "ign").glob("test_data_770*_IGN69.laz"))
    lasr = sorted((data / "lasr").glob("bcts_*.laz"))
    if len(ign) != 6 or len(lasr) != 4:
        print(f"need the six IGN tiles and the four lasR tiles under {data}", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="pointmill-seams-"))
    rows = []

    def pair(label, make, files=None):
        outs, secs, pts = [], [], []
        for tile in (25.0, 100.0):
            spec = make(tile)
            t, p = run(spec, args.dask)
            outs.append(spec.output)
            secs.append(t)
            pts.append(p)
            print(f"{label}, tile {tile:g}: {t:.1f} s, buffer {spec.effective_buffer():g} m", file=sys.stderr)
        c = compare(*outs)
        extra = ""
        if files is not None and pts[0] is not None:
            n = file_points(files)
            extra = f"; points in tiles {pts[0]:,} (tile 25) / {pts[1]:,} (tile 100) of {n:,}"
        rows.append((label, c, extra))

    def cli(files, name, cell):
        def make(tile):
            return spec_from_inputs([str(f) for f in files], work / f"{name}_t{tile:g}.zarr", cell=cell, tile=tile)
        return make

    def job(name, **options):
        db = work / "ign_job.catalog.sqlite"
        if not db.exists():
            from pointmill.catalog.db import Catalog
            from pointmill.catalog.scan import scan

            with Catalog(db) as cat:
                scan(cat, [str(f) for f in ign])

        def make(tile):
            return JobSpec.parse({"catalog": str(db), "output": str(work / f"{name}_t{tile:g}.zarr"),
                                  "crs": "EPSG:2154", "area": AREA, "tile": tile, "cell": 0.5, **options})
        return make

    if args.only != "lasr":
        pair("IGN, defaults (noise on, SMRF)", cli(ign, "ign", 0.5), ign)
        pair("IGN, [noise] enabled = false", job("nonoise", noise={"enabled": False}))
        pair('IGN, noise off, [ground] method = "existing"',
             job("existing", noise={"enabled": False}, ground={"method": "existing"}))
        pair("IGN, the same with [dtm] thin = 0",
             job("thin0", noise={"enabled": False}, ground={"method": "existing"}, dtm={"thin": 0.0}))
    if args.only != "ign":
        pair("lasR forest, defaults, cell 1 m", cli(lasr, "lasr", 1.0), lasr)

    print("\n| job | DSM | DTM | CHM | dtm_filled flags differing |")
    print("|---|---|---|---|---|")
    for label, c, _ in rows:
        print(f"| {label} | {fmt(c)} |")
    print()
    for label, c, extra in rows:
        print(f"{label}: {c['cells']:,} common cells{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
