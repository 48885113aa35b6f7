"""Pipeline throughput against merely decoding the same LAZ files, measured in one run.

    python bench/bench_pipeline.py [--data DIR] [--tile 500] [--cell 1.0] [--repeat 3] [--workers 2]

Without --data it writes the demo city (workers.synthetic.demo_city: 16 LAZ tiles, ~5 M
points, EPSG:25832) into a temporary folder. It then measures, in the same process and
run, with medians over --repeat runs:

* decode: laspy + lazrs (single-threaded backend) reading every point of every file, one
  file after another, one core;
* serial: the whole pipeline (read → noise → SMRF → DSM/DTM/CHM → Zarr) on one core, every
  chunk in this process (service.job.run_serial), and the per-stage seconds;
* with ``morphology`` in --products, also the same job without it, in each run, and
  the time the morphology layers add (target: <= 30 %);
* dask: the same job through the one job path (``pointmill.service.jobs.run``, as `pointmill run`) on a LocalCluster of --workers
  single-threaded processes (wall time, cluster start excluded).

It prints points, wall times, points/s per worker, and the ratios serial/decode (the
like-for-like figure: PDAL does the same work at ~11× its decode time on one core) and
dask-wall/(decode/workers).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import laspy


def decode_all(paths) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = 0
    for p in paths:
        with laspy.open(str(p), laz_backend=laspy.LazBackend.Lazrs) as r:
            for pts in r.chunk_iterator(1_000_000):
                n += len(pts.x)  # scaled coordinates, as the pipeline needs them
                _ = pts.y, pts.z, pts.classification
    return time.perf_counter() - t0, n


def add_stage_times(stages: dict, results) -> None:
    """Append this run's per-stage seconds, summed over the chunks, to ``stages``."""
    tot = defaultdict(float)
    for r in results:
        for k, v in r.timings.items():
            tot[k] += v
    for k, v in tot.items():
        stages[k].append(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="folder of LAZ files (default: generate the demo city)")
    ap.add_argument("--tile", type=float, default=500.0)
    ap.add_argument("--cell", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--products", default="dsm,dtm,chm")
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--thin", type=float, default=None, help="dtm.thin (default: the job default)")
    ap.add_argument("--no-noise", action="store_true",
                    help="skip the noise stage, as PDAL's reference pipeline has none")
    args = ap.parse_args(argv)

    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.job import prepare_job, run_serial
    from pointmill.service.jobs import run as run_job_path
    from pointmill.service.spec import JobSpec
    from pointmill.workers import reader

    work = Path(tempfile.mkdtemp(prefix="pointmill-bench-"))
    if args.data:
        data = Path(args.data)
    else:
        from pointmill.testing.synthetic import demo_city

        data = work / "tiles"
        demo_city(data, seed=0)
    paths = sorted(p for p in data.rglob("*") if p.suffix.lower() in (".las", ".laz"))
    with Catalog(work / "c.sqlite") as cat:
        scan(cat, [data])
        crs = next(iter(cat.files())).crs_epsg
    base = {"catalog": str(work / "c.sqlite"), "crs": f"EPSG:{crs}", "tile": args.tile, "cell": args.cell,
            "products": args.products.split(",")}
    if args.thin is not None:
        base["dtm"] = {"thin": args.thin}
    if args.no_noise:
        base["noise"] = {"enabled": False}

    dec, ser, dsk, without = [], [], [], []
    stages = defaultdict(list)
    stages_without = defaultdict(list)
    n_points = 0
    n_chunks = 0
    for i in range(args.repeat):
        t, n_points = decode_all(paths)
        dec.append(t)
        reader.CACHE.clear()
        spec = JobSpec.parse({**base, "output": str(work / f"serial{i}.zarr")})
        t0 = time.perf_counter()
        res = run_serial(spec)
        ser.append(time.perf_counter() - t0)
        n_chunks = len(res)
        add_stage_times(stages, res)
        print(f"run {i}: decode {t:.2f} s, serial pipeline {ser[-1]:.2f} s", file=sys.stderr)
        if "morphology" in base["products"]:
            # the same job without the morphology layers, in the same run: what they add
            reader.CACHE.clear()
            plain = [p for p in base["products"] if p != "morphology"]
            spec = JobSpec.parse({**base, "products": plain, "output": str(work / f"plain{i}.zarr")})
            t0 = time.perf_counter()
            res0 = run_serial(spec)
            without.append(time.perf_counter() - t0)
            add_stage_times(stages_without, res0)
            print(f"run {i}: serial pipeline without morphology {without[-1]:.2f} s", file=sys.stderr)

    if not args.no_dask:
        from distributed import Client, LocalCluster

        with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            for i in range(args.repeat):
                spec = JobSpec.parse({**base, "output": str(work / f"dask{i}.zarr")})
                prepared = prepare_job(spec)
                t0 = time.perf_counter()
                rep = run_job_path(spec, prepared=prepared, client=client)  # the one job path
                dsk.append(time.perf_counter() - t0)
                assert rep.state.value == "succeeded", rep.failures
                print(f"run {i}: dask wall {dsk[-1]:.2f} s on {args.workers} workers", file=sys.stderr)

    md, ms = statistics.median(dec), statistics.median(ser)
    print(f"\npointmill pipeline benchmark ({args.products}; noise stage {'off' if args.no_noise else 'on'}; "
          f"dtm.thin {base.get('dtm', {}).get('thin', 'default')}; tile {args.tile:g} m, cell {args.cell:g} m; "
          f"{len(paths)} files, {n_chunks} chunks; medians of {args.repeat} runs)")
    print(f"points:                     {n_points:,}")
    print(f"decode only (lazrs, 1 core): {md:7.2f} s  {n_points / md / 1e6:6.2f} M pts/s")
    print(f"pipeline serial (1 core):    {ms:7.2f} s  {n_points / ms / 1e6:6.2f} M pts/s per worker")
    for k in ("read", "noise", "ground", "dsm", "dtm", "chm", "morphology", "write"):
        if k in stages:
            plain = (f"   ({statistics.median(stages_without[k]):.2f} s without morphology)"
                     if stages_without.get(k) else "")
            print(f"    {k:10s} {statistics.median(stages[k]):7.2f} s{plain}")
    print(f"ratio serial / decode:       {ms / md:7.2f}   (target <= 6; PDAL ~11)")
    if without:
        mw = statistics.median(without)
        added = statistics.median((a - b) / b for a, b in zip(ser, without))
        print(f"pipeline serial without morphology: {mw:7.2f} s; morphology adds {100 * added:.1f} % "
              f"(median of the per-run ratios; target <= 30 %)")
    if dsk:
        mk = statistics.median(dsk)
        print(f"pipeline dask ({args.workers} workers):   {mk:7.2f} s  {n_points / mk / 1e6:6.2f} M pts/s, "
              f"{n_points / mk / args.workers / 1e6:.2f} M pts/s per worker")
        print(f"ratio dask wall / (decode / workers): {mk / (md / args.workers):7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
