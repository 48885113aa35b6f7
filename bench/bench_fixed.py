"""Fixed costs of ``pointmill run`` (issue #16.2): a small job's whole process, in this process on
threads and on worker processes, and optionally another ``pointmill`` (e.g. main's) for before/after.

    python bench/bench_fixed.py [--repeat 3] [--work DIR] [--other /path/to/pointmill] [--density 3]

It writes a 200 m × 200 m synthetic town (4 LAZ tiles, about 130 k points at ``--density`` 3) once,
then runs ``pointmill run --input TILES --out OUT.zarr --tile 100 --restart --quiet`` alternately:
``threads`` (the default for a job this small), ``processes`` (``POINTMILL_INPROCESS_POINTS=0``)
and, with ``--other``, that program. Wall and cpu time of the whole process tree (``os.wait4``,
as a subreaper, so forked workers count), medians.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_real import become_subreaper, run_child  # noqa: E402

BOUNDS = (499800.0, 5699800.0, 500000.0, 5700000.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--work", default=None)
    ap.add_argument("--other", default=None, help="another pointmill program to time the same way")
    ap.add_argument("--density", type=float, default=3.0)
    args = ap.parse_args(argv)
    become_subreaper()
    work = Path(args.work or tempfile.mkdtemp(prefix="pointmill-bench-fixed-"))
    tiles = work / "tiles"
    if not tiles.is_dir():
        from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

        scene = make_scene(seed=5, bounds=BOUNDS, kind="urban")
        write_tiles(scene, sample_points(scene, density=args.density, seed=5), tiles, tile=100.0)
    mine = str(Path(sys.executable).with_name("pointmill"))
    variants = {"threads": ([mine], {}), "processes": ([mine], {"POINTMILL_INPROCESS_POINTS": "0"})}
    if args.other:
        variants["other"] = ([args.other], {})
    runs: dict[str, list[dict]] = {}
    for r in range(args.repeat):
        for name, (prog, extra) in variants.items():
            env = {**os.environ, **extra}
            if name != "processes":
                env.pop("POINTMILL_INPROCESS_POINTS", None)
            rep = work / f"{name}.report.json"
            d = run_child([*prog, "run", "--input", str(tiles), "--out", str(work / f"{name}.zarr"), "--tile", "100",
                           "--restart", "--quiet", "--report", str(rep)], env)
            if d["rc"] != 0:
                print(d["stderr"][-2000:], file=sys.stderr)
                return 1
            runs.setdefault(name, []).append(d)
            import json

            how = json.loads(rep.read_text()).get("extras", {}).get("local_cluster")
            warn = [ln for ln in d["stderr"].splitlines() if "still alive" in ln or "Traceback" in ln]
            print(f"[{r}] {name:9s} wall {d['wall']:6.2f} s  cpu {d['cpu']:6.2f} s  {how}" + (f"  {warn[:2]}" if warn else ""),
                  file=sys.stderr)
    med = statistics.median
    print(f"pointmill run, whole process, small job ({work / 'tiles'}), medians of {args.repeat}:")
    for name, rs in runs.items():
        print(f"  {name:9s} wall {med(d['wall'] for d in rs):6.2f} s  cpu {med(d['cpu'] for d in rs):6.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
