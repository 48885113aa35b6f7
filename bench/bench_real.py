"""`pointmill run` as a whole process on real tiles, against a plain laspy decode of the same files.

    python bench/bench_real.py [--data ../shared/data] [--work DIR] [--sets lasr,ign] [--repeat 3]
                               [--workers 2] [--modes nonoise,defaults] [--extra ARG ...]

It builds two sets from ``--data`` (never committed; the benchmark stops when they are absent):

* ``lasr``: the four lasR forest tiles (``lasr/bcts_*.laz``, 2.83 M points), tile 500 m, cell 1 m;
* ``ign``: the six IGN urban tiles (``ign/test_data_770*_62775*.laz``, 3 × 2 tiles of 50 m) copied
  4 × 4 into 96 files by shifting their integer coordinates by 150 m and 100 m steps
  (6.5 M points), tile 200 m, cell 0.5 m;

scans each into a catalogue (not timed), then times, as child processes, alternating within
each repeat:

* ``decode``: a Python process that imports laspy and decodes every file on one core with lazrs
  (the yardstick through which PDAL's figures are converted: issue #16);
* ``pointmill run JOB.toml`` with the noise stage off (``nonoise``) and with the defaults (each
  run's line says whether it ran in-process on threads or on worker processes: see
  ``service.cluster.SMALL_JOB_POINTS``; ``POINTMILL_INPROCESS_POINTS=0`` forces processes).

Wall time, cpu time (user + system of the whole process tree, from ``os.wait4``) and peak
memory (largest process of the tree; and the largest worker's, from the job report) are
printed per run, then medians with the ratios to the decode of the same repeat and the
targets (PDAL's wall time is 2.3× the decode on the lasR tiles and 3.6× on the IGN copies).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PDAL_WALL = {"lasr": 2.3, "ign": 3.6}  # PDAL's whole-process wall time / this decode process (issue #16)
PDAL_CPU = {"lasr": 4.0, "ign": 7.0}
SETS = {"lasr": {"tile": 500.0, "cell": 1.0}, "ign": {"tile": 200.0, "cell": 0.5}}
IGN_TILES = [f"test_data_{x}_{y}_LA93_IGN69.laz" for x in (77050, 77055, 77060) for y in (627755, 627760)]

DECODE = r"""
import sys, laspy
n = 0
for p in sys.argv[1:]:
    with laspy.open(p, laz_backend=laspy.LazBackend.Lazrs) as r:
        for pts in r.chunk_iterator(1_000_000):
            n += len(pts.x)  # scaled coordinates, as any pipeline needs them
            _ = pts.y, pts.z, pts.classification, pts.return_number, pts.number_of_returns
print(n)
"""


def build_lasr(data: Path, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for src in sorted((data / "lasr").glob("bcts_*.laz")):
        dst = out / src.name
        if not dst.exists():
            shutil.copyfile(src, dst)
        paths.append(dst)
    return paths


def build_ign(data: Path, out: Path, nx: int = 4, ny: int = 4, dx: float = 150.0, dy: float = 100.0,
              i0: int = 0, j0: int = 0) -> list[Path]:
    """The six IGN tiles copied ``nx`` × ``ny`` times (copy (i, j) for i in i0 … i0 + nx − 1, j
    likewise), shifted by (i·dx, j·dy) metres through their integer coordinates (so every copy
    decodes to exactly shifted points)."""
    import laspy
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in IGN_TILES:
        src = data / "ign" / name
        las = None
        for i in range(i0, i0 + nx):
            for j in range(j0, j0 + ny):
                dst = out / (f"{src.stem}_c{i}{j}.laz" if (i0, j0) == (0, 0) else f"{src.stem}_c{i}_{j}.laz")
                paths.append(dst)
                if dst.exists():
                    continue
                if las is None:
                    las = laspy.read(str(src))
                    X, Y = np.array(las.X), np.array(las.Y)
                sx, sy = las.header.scales[:2]
                las.X = X + int(round(i * dx / sx))
                las.Y = Y + int(round(j * dy / sy))
                las.update_header()
                las.write(str(dst))
    return paths


def build_tile10(out: Path, seed: int = 16, margin: float = 80.0) -> list[Path]:
    """One 500 m tile of a synthetic city at 10 points/m² with ``margin`` m of data around it
    (item 4 of issue #16): the tile (500000, 5700000)-(500500, 5700500), EPSG:25832."""
    from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

    done = sorted(out.glob("*.laz"))
    if done:
        return done
    bounds = (500000.0 - margin, 5700000.0 - margin, 500500.0 + margin, 5700500.0 + margin)
    scene = make_scene(seed=seed, bounds=bounds, kind="urban")
    pts = sample_points(scene, density=8.6, seed=seed)  # 8.6 pulses/m²: 10 points/m² with the extra returns
    return write_tiles(scene, pts, out, tile=220.0)


def build_dense(data: Path, out: Path) -> list[Path]:
    """The six IGN tiles copied 10 × 15 times (150 m and 100 m steps) around one 1250 m tile of
    Lambert-93, (770000, 6277500)-(771250, 6278750): its buffered box holds about 50 M points."""
    return build_ign(data, out, nx=10, ny=15, i0=-4, j0=-1)


def scan(folder: Path, db: Path) -> None:
    if db.exists():
        return
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan as scan_files

    with Catalog(db) as cat:
        scan_files(cat, [folder])


def write_job(path: Path, catalog: Path, output: Path, crs: str, tile: float, cell: float, noise: bool) -> None:
    lines = [f'catalog = "{catalog}"', f'output = "{output}"', f'crs = "{crs}"', f"tile = {tile}",
             f"cell = {cell}", 'mode = "replace"']
    if not noise:
        lines += ["", "[noise]", "enabled = false"]
    path.write_text("\n".join(lines) + "\n")


def run_child(cmd: list[str], env=None) -> dict:
    """Run ``cmd``: its wall time, and the cpu time and peak RSS of its process tree (``os.wait4``; the
    pipes are read by threads so that wait4 itself reaps the child)."""
    import threading

    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    bufs = {"out": b"", "err": b""}

    def drain(stream, k):
        bufs[k] = stream.read()

    ts = [threading.Thread(target=drain, args=(p.stdout, "out")), threading.Thread(target=drain, args=(p.stderr, "err"))]
    for t in ts:
        t.start()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    cpu, peak = ru.ru_utime + ru.ru_stime, ru.ru_maxrss
    # descendants that outlived the child (a forkserver, its workers) were re-parented to this
    # process (a subreaper): reap them too, so that their cpu time counts
    while True:
        try:
            _, _, r = os.wait4(-1, 0)
        except ChildProcessError:
            break
        cpu += r.ru_utime + r.ru_stime
        peak = max(peak, r.ru_maxrss)
    for t in ts:
        t.join()
    p.returncode = os.waitstatus_to_exitcode(status)
    return {"wall": wall, "cpu": cpu, "peak_mb": peak / 1024, "rc": p.returncode,
            "stdout": bufs["out"].decode(errors="replace"), "stderr": bufs["err"].decode(errors="replace")}


def become_subreaper() -> bool:
    """Make orphaned descendants children of this process (Linux), so their rusage is reaped here."""
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0) == 0  # PR_SET_CHILD_SUBREAPER
    except (OSError, AttributeError):
        return False


MEMORY_RUN = r"""
import json, sys, time
from pointmill.service.jobs import run
if __name__ == "__main__":
    spec, limit = json.loads(sys.argv[1]), sys.argv[2]
    t0 = time.perf_counter()
    rep = run(spec, n_workers=1, memory_limit=limit, local=False)
    print(json.dumps({"state": rep.state.value, "points": rep.points, "seconds": time.perf_counter() - t0,
                      "extras": rep.extras, "failures": rep.failures[:3], "timings": rep.timings}, default=str))
"""


def memory_runs(data: Path, work: Path, limit: str, env, only=None) -> None:
    """Item 4 (a 500 m tile at 10 points/m² within 1 GB per worker) and issue #13.5 (a dense
    ~50 M-point chunk within a Dask memory limit): one worker, the default job, the worker's peak."""
    cases = [
        ("tile10", build_tile10(work / "tile10") if not only or "tile10" in only else [], "EPSG:25832", [500000.0, 5700000.0, 500500.0, 5700500.0], 500.0, 1.0),
        # the whole seam-free buffer (151 m) around it: 6.7 M points, over chunk_points (sub-windows)
        ("tile10full", build_tile10(work / "tile10full", margin=160.0) if not only or "tile10full" in only else [],
         "EPSG:25832", [500000.0, 5700000.0, 500500.0, 5700500.0], 500.0, 1.0),
        ("dense", build_dense(data, work / "dense") if not only or "dense" in only else [], "EPSG:2154", [770000.0, 6277500.0, 771250.0, 6278750.0], 1250.0, 0.5),
    ]
    import laspy

    for name, paths, crs, area, tile, cell in cases:
        if only and name not in only:
            continue
        db = work / f"{name}.sqlite"
        scan(paths[0].parent, db)
        n = sum(laspy.open(str(p)).header.point_count for p in paths)
        spec = {"catalog": str(db), "output": str(work / f"{name}.zarr"), "crs": crs, "area": area, "tile": tile,
                "cell": cell, "mode": "replace"}
        d = run_child([sys.executable, "-c", MEMORY_RUN, json.dumps(spec), limit], env)
        if d["rc"] != 0:
            print(d["stderr"][-3000:], file=sys.stderr)
            continue
        rep = json.loads(d["stdout"].strip().splitlines()[-1])
        peak = max((rep["extras"].get("worker_peak_mb") or {"?": float("nan")}).values())
        est = rep["extras"].get("max_points_per_chunk", {}).get("estimate")
        print(f"memory {name}: {len(paths)} files, {n:,} points, tile {tile:g} m, cell {cell:g} m; chunk of "
              f"~{est:,} points; sub-windows {rep['extras'].get('sub_windows')}; state {rep['state']}, "
              f"{rep['points']:,} points in its tile; worker limit {limit}, worker peak {peak:.0f} MB; "
              f"whole process {d['wall']:.1f} s wall, {d['cpu']:.1f} s cpu, peak {d['peak_mb']:.0f} MB; "
              f"memory kills {rep['extras'].get('memory_kills')}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--work", default=None, help="where the sets, catalogues and mosaics go (default: a temp dir)")
    ap.add_argument("--sets", default="lasr,ign")
    ap.add_argument("--modes", default="nonoise,defaults")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--extra", nargs="*", default=[], help="more arguments for `pointmill run`")
    ap.add_argument("--keep", action="store_true", help="keep --work (default: removed when it was a temp dir)")
    ap.add_argument("--memory", metavar="LIMIT", default=None,
                    help="instead: one worker under this Dask memory limit (e.g. 1GiB) on a 500 m tile at 10 "
                         "points/m² and on a ~50 M-point chunk of IGN copies, and its peak memory")
    ap.add_argument("--memory-sets", default="tile10,dense", help="with --memory: which of tile10, tile10full, dense")
    args = ap.parse_args(argv)

    if not become_subreaper():
        print("bench_real: cannot become a subreaper: cpu time of orphaned descendants is not counted",
              file=sys.stderr)
    data = Path(args.data)
    if not (data / "lasr").is_dir() or not (data / "ign").is_dir():
        print(f"bench_real: {data} has no lasr/ and ign/ folders (../shared/data is not part of the project)",
              file=sys.stderr)
        return 2
    tmp = args.work is None
    work = Path(args.work or tempfile.mkdtemp(prefix="pointmill-bench-real-"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if args.memory:
        memory_runs(data, work, args.memory, env, only=set(args.memory_sets.split(",")))
        return 0
    pointmill = [str(Path(sys.executable).with_name("pointmill"))]
    if not Path(pointmill[0]).exists():
        pointmill = [sys.executable, "-m", "pointmill.service.cli"]
    env = dict(os.environ)

    sets = [s for s in args.sets.split(",") if s]
    modes = [m for m in args.modes.split(",") if m]
    files: dict[str, list[Path]] = {}
    jobs: dict[tuple[str, str], Path] = {}
    for s in sets:
        folder = work / s
        files[s] = build_lasr(data, folder) if s == "lasr" else build_ign(data, folder)
        db = work / f"{s}.sqlite"
        scan(folder, db)
        crs = "EPSG:3005" if s == "lasr" else "EPSG:2154"
        for m in modes:
            job = work / f"{s}_{m}.toml"
            write_job(job, db, work / f"{s}_{m}.zarr", crs, SETS[s]["tile"], SETS[s]["cell"], noise=m != "nonoise")
            jobs[s, m] = job
        import laspy

        n = sum(laspy.open(str(p)).header.point_count for p in files[s])
        print(f"set {s}: {len(files[s])} files, {n:,} points, tile {SETS[s]['tile']:g} m, cell {SETS[s]['cell']:g} m",
              file=sys.stderr)

    runs: dict[tuple[str, str], list[dict]] = {}
    for r in range(args.repeat):
        for s in sets:
            d = run_child([sys.executable, "-c", DECODE, *map(str, files[s])], env)
            if d["rc"] != 0:
                print(d["stderr"], file=sys.stderr)
                return 1
            runs.setdefault((s, "decode"), []).append(d)
            print(f"[{r}] {s:5s} decode      wall {d['wall']:6.2f} s  cpu {d['cpu']:6.2f} s  peak {d['peak_mb']:6.0f} MB",
                  file=sys.stderr)
            for m in modes:
                rep = work / f"{s}_{m}.report.json"
                cmd = [*pointmill, "run", str(jobs[s, m]), "--quiet", "--report", str(rep),
                       "--workers", str(args.workers), *args.extra]
                d = run_child(cmd, env)
                if d["rc"] != 0:
                    print(d["stdout"], d["stderr"], file=sys.stderr)
                    return 1
                d["report"] = json.loads(rep.read_text())
                d["decode"] = runs[s, "decode"][-1]
                runs.setdefault((s, m), []).append(d)
                w = d["report"].get("extras", {}).get("worker_peak_mb")
                how = d["report"].get("extras", {}).get("local_cluster") or {}
                kind = (f"{how.get('threads')} threads in-process" if how.get("processes") is False else
                        f"{how.get('workers', args.workers)} worker processes") if how else "?"
                print(f"[{r}] {s:5s} {m:11s} wall {d['wall']:6.2f} s  cpu {d['cpu']:6.2f} s  peak {d['peak_mb']:6.0f} MB"
                      f"  ({d['wall'] / d['decode']['wall']:.2f}× decode)"
                      + (f"  worker peak {max(w.values()):.0f} MB" if w else "") + f"  [{kind}]", file=sys.stderr)
                warn = [ln for ln in d["stderr"].splitlines() if "still alive" in ln or "Traceback" in ln]
                if warn:
                    print("    stderr: " + " | ".join(warn[:3]), file=sys.stderr)

    med = statistics.median
    print(f"\npointmill run vs a laspy decode of the same files (medians of {args.repeat}; "
          f"{args.workers} workers; ratios per repeat, then their median)")
    print(f"{'set':5s} {'process':11s} {'wall s':>7s} {'cpu s':>7s} {'peak MB':>8s} {'wall/dec':>9s} {'cpu/dec':>8s}"
          f" {'/PDAL':>6s} {'target':>7s}")
    for s in sets:
        dec = runs[s, "decode"]
        print(f"{s:5s} {'decode':11s} {med(d['wall'] for d in dec):7.2f} {med(d['cpu'] for d in dec):7.2f} "
              f"{med(d['peak_mb'] for d in dec):8.0f}")
        for m in modes:
            rs = runs[s, m]
            rw = med(d["wall"] / d["decode"]["wall"] for d in rs)
            rc = med(d["cpu"] / d["decode"]["cpu"] for d in rs)
            target = PDAL_WALL[s] * (1.0 if m == "nonoise" else 1.3)
            print(f"{s:5s} {m:11s} {med(d['wall'] for d in rs):7.2f} {med(d['cpu'] for d in rs):7.2f} "
                  f"{med(d['peak_mb'] for d in rs):8.0f} {rw:9.2f} {rc:8.2f} {rw / PDAL_WALL[s]:6.2f} "
                  f"{'≤ %.2f' % target:>7s}")
    print("(/PDAL: wall time over PDAL's, converted through the decode: must be ≤ 1 with no noise, ≤ 1.3 with the "
          "defaults; aim 0.5)")
    for s in sets:
        for m in modes:
            rs = runs[s, m]
            stages: dict[str, list[float]] = {}
            for d in rs:
                for k, v in (d["report"].get("timings") or {}).items():
                    stages.setdefault(k, []).append(v)
            txt = ", ".join(f"{k} {med(v):.2f}" for k, v in sorted(stages.items(), key=lambda kv: -med(kv[1])))
            wp = [max(d["report"].get("extras", {}).get("worker_peak_mb", {"?": 0}).values()) for d in rs]
            print(f"{s} {m}: stage seconds summed over chunks (medians): {txt}; largest worker peak "
                  f"{med(wp):.0f} MB")
    if tmp and not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
