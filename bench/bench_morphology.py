"""Time the morphology stages against the DSM/DTM/CHM pipeline on the same points, in one run.

    python bench/bench_morphology.py [--size 300] [--density 12] [--cell 0.5] [--repeat 3] [--no-ign]

Datasets: the six IGN urban tiles of ../shared/data/ign (150 × 100 m, ~27 pts/m², when
present) and a synthetic city (workers.synthetic, ``--size`` m square at ``--density``
pts/m²), each processed as one chunk. For each, with medians over ``--repeat`` runs:

* pipeline: workers.pipeline.process_points (noise → SMRF ground → DSM, DTM, CHM) and its stages;
* morphology: height above the DTM at the points, classify_objects (geometry only,
  vendor classes ignored), object_rasters (building / vegetation heights at the base
  cell), tile_morphology (λp, λf × 16 directions, heights, walls, vegetation, zd, z0),
  and, apart, footprints (polygons and rectangles).

It prints every stage and the ratio morphology / pipeline (target: ≤ 30 %). Reading and
writing are left out of both: they do not change with morphology.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"


def ign_chunk():
    import laspy

    from pointmill.workers.chunk import PointChunk

    files = sorted((DATA / "ign").glob("test_data_770*.laz"))
    if len(files) != 6:
        return None
    cols = {k: [] for k in ("x", "y", "z", "c", "rn", "nr")}
    for f in files:
        las = laspy.read(f)
        for k, v in (("x", las.x), ("y", las.y), ("z", las.z), ("c", las.classification),
                     ("rn", las.return_number), ("nr", las.number_of_returns)):
            cols[k].append(np.asarray(v))
    x, y, z, c, rn, nr = (np.concatenate(cols[k]) for k in ("x", "y", "z", "c", "rn", "nr"))
    o = (770500.0, 6277500.0)
    tile = 150.0
    return PointChunk(x - o[0], y - o[1], z.astype(np.float64), c.astype(np.uint8), rn.astype(np.uint8),
                      nr.astype(np.uint8), o, (o[0] - 10, o[1] - 10, o[0] + tile + 10, o[1] + tile + 10),
                      (o[0], o[1], o[0] + tile, o[1] + tile)), tile, 25.0


def synthetic_chunk(size: float, density: float):
    from pointmill.workers.chunk import PointChunk
    from pointmill.testing.synthetic import make_scene, sample_points

    b = (500000.0, 5700000.0, 500000.0 + size, 5700000.0 + size)
    pts = sample_points(make_scene(seed=11, bounds=b, kind="urban"), density=density)
    o = b[:2]
    return PointChunk(pts["x"] - o[0], pts["y"] - o[1], pts["z"], np.ones(len(pts["x"]), np.uint8),
                      pts["return_number"], pts["number_of_returns"], o,
                      (o[0] - 10, o[1] - 10, b[2] + 10, b[3] + 10), b), size, 100.0


def context(tile: float, cell: float, buffer: float):
    from pointmill.catalog.grid import MosaicLayout, TileGrid
    from pointmill.service.job import job_context
    from pointmill.service.spec import JobSpec

    spec = JobSpec.parse({"catalog": "-", "output": "", "crs": "EPSG:25832", "tile": tile, "cell": cell,
                          "buffer": buffer, "allow_seams": True})
    return job_context(spec, MosaicLayout(TileGrid(tile, cell), 0, 0, 0, 0))


def run(name, chunk, tile, mcell, cell, repeat):
    from pointmill.workers import raster
    from pointmill.workers.buildings import classify_objects, object_rasters
    from pointmill.workers.footprints import footprints
    from pointmill.workers.morphology import MorphologyParams, buffer_cells_needed, tile_morphology
    from pointmill.workers.pipeline import process_points

    p = MorphologyParams(cell=mcell, use_classes=False)
    buffer = max(10.0, buffer_cells_needed(p, cell) * cell)
    buffer = np.ceil(buffer / cell) * cell
    ctx = context(tile, cell, buffer)
    win = ctx.window
    t = defaultdict(list)
    for _ in range(repeat):
        tic = time.perf_counter()
        prod = process_points(chunk, ctx)
        t["pipeline"].append(time.perf_counter() - tic)
        for k, v in prod.timings.items():
            t["  " + k].append(v)
        out = prod.chunk
        tic = time.perf_counter()
        hag = out.z - raster.sample_bilinear(win, prod.layers["dtm"], out.x, out.y)
        t1 = time.perf_counter()
        cls = classify_objects(out, hag, p)
        t2 = time.perf_counter()
        bh, vh, off = object_rasters(win, out.x, out.y, hag, cls, p, out.return_number, with_offset=True)
        t3 = time.perf_counter()
        res = tile_morphology(bh, vh, cell, p, win.b, wall_offset=off)
        t4 = time.perf_counter()
        t["morphology"].append(t4 - tic)
        t["  height above ground"].append(t1 - tic)
        t["  classify_objects"].append(t2 - t1)
        t["  object_rasters"].append(t3 - t2)
        t["  tile_morphology"].append(t4 - t3)
        tic = time.perf_counter()
        fp = footprints(bh, cell, win.x0, win.y1, tile=win.tile_slice)
        t["footprints (apart)"].append(time.perf_counter() - tic)
    med = {k: statistics.median(v) for k, v in t.items()}
    print(f"\n{name}: {len(chunk):,} points, tile {tile:g} m, base cell {cell} m, morphology cell {mcell:g} m, "
          f"buffer {buffer:g} m; {int((cls == 6).sum()):,} building points, {fp.num_rows} footprints, "
          f"mean λp {res['lambda_p'].mean():.3f}")
    for k, v in med.items():
        print(f"  {k:<28s} {v:8.3f} s")
    ratio = med["morphology"] / med["pipeline"]
    print(f"  morphology / pipeline        {100 * ratio:7.1f} %   (target ≤ 30 %)")
    return {"name": name, "points": len(chunk), "cell": cell, "seconds": med, "ratio": ratio}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=float, default=300.0, help="side of the synthetic city (m)")
    ap.add_argument("--density", type=float, default=12.0)
    ap.add_argument("--cell", type=float, default=0.5, help="base raster cell (m)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-ign", action="store_true")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    out = []
    warm = synthetic_chunk(100.0, 6.0)  # compile the numba kernels outside the timings
    run("warm-up", warm[0], warm[1], 50.0, args.cell, 1)
    if not args.no_ign and (DATA / "ign").exists():
        c = ign_chunk()
        if c is not None:
            out.append(run("IGN Paris-area tiles", *c, args.cell, args.repeat))
    c = synthetic_chunk(args.size, args.density)
    out.append(run("synthetic city", *c, args.cell, args.repeat))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
