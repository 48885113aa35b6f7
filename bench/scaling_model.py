"""A model of a job's time on W workers, from measured task times and Dask's per-task overhead (issue #16.5).

    python bench/scaling_model.py REPORT.json [--wall S] [--tasks 1000] [--chunks N ...]

``REPORT.json`` is a job report written by ``pointmill run --report`` (bench_real.py keeps them,
e.g. ``ign_nonoise.report.json``): its stage seconds summed over the chunks give the mean chunk
time, its scratch figures the number of bin tasks. ``--wall`` is the measured whole-process wall
time of that run, so that its fixed part (start-up, planning, shutdown: wall − the report's
``elapsed``) is kept. The per-task overhead is measured here: ``--tasks`` no-op tasks submitted
one by one (as the runner submits chunks) to a LocalCluster of 2 worker processes, and the
runner's own bookkeeping is taken as the same again (a ledger row per chunk).

Model, for N chunks of mean time t and B bin tasks of mean time b on W single-threaded workers:

    T(W) = fixed + (B·b + N·t) / W  +  tail  +  (N + B)·o

where o is the per-task overhead (the scheduler handles tasks one at a time, so it does not
divide by W), and tail is half a chunk (the last wave is part-full on average) when N > W, else
the slowest chunk (≈ 2 t: the job's chunks are not all alike). It prints the model for the
measured job's N and for larger jobs of the same chunks (``--chunks``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def measure_overhead(n: int) -> float:
    from distributed import Client, LocalCluster

    def noop(i):
        return i

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c, \
            Client(c) as cl:
        cl.submit(noop, -1, pure=False).result()
        t0 = time.perf_counter()
        futs = [cl.submit(noop, i, key=f"noop-{i}", pure=False) for i in range(n)]
        for f in futs:
            f.result()
        return (time.perf_counter() - t0) / n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("report")
    ap.add_argument("--wall", type=float, default=None, help="measured whole-process wall time of that run (s)")
    ap.add_argument("--tasks", type=int, default=1000)
    ap.add_argument("--chunks", type=int, nargs="*", default=[2_500, 250_000])
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2, 10, 100, 1000])
    ap.add_argument("--decode", type=float, default=None,
                    help="cpu seconds of a plain decode of the job's files (bench_real's decode): the bin tasks' time")
    ap.add_argument("--bins-per-chunk", type=float, default=None,
                    help="bin tasks per chunk in the larger jobs (default: the measured job's ratio; national 1 km "
                         "files under 200 m tiles: 0.04)")
    args = ap.parse_args(argv)
    rep = json.loads(open(args.report).read())
    n = int(rep["total"])
    stages = {k: float(v) for k, v in (rep.get("timings") or {}).items()}
    t = sum(stages.values()) / max(1, n)
    scratch = (rep.get("extras") or {}).get("scratch") or {}
    b_count = int(scratch.get("files_binned", 0))
    fixed = max(0.0, (args.wall - float(rep["elapsed"]))) if args.wall else 0.0
    o_dask = measure_overhead(args.tasks)
    o = 2 * o_dask  # Dask's, and the runner's bookkeeping taken as the same again
    # the bin tasks are not in the chunks' stage times (the read stage reads their blocks): they
    # take what a plain decode of the files takes
    b = args.decode / b_count if b_count and args.decode else 0.0
    print(f"measured: {n} chunks, mean chunk {t:.2f} s (stages {', '.join(f'{k} {v:.1f}' for k, v in stages.items())}),"
          f" {b_count} bin tasks{f' of {b:.2f} s' if b else ''}, fixed part {fixed:.1f} s; Dask per-task overhead "
          f"{o_dask * 1e3:.2f} ms (no-op tasks, 2 worker processes), o = {o * 1e3:.2f} ms with the runner's")
    print(f"{'chunks':>8s} " + " ".join(f"{'W=' + str(w):>10s}" for w in args.workers) + "   (seconds; efficiency vs W=1)")
    for N in [n, *args.chunks]:
        ratio = b_count / n if args.bins_per_chunk is None or N == n else args.bins_per_chunk
        B = round(ratio * N)
        row = []
        t1 = None
        for w in args.workers:
            tail = 0.5 * t if N > w else t  # the slowest chunk ≈ 2 t when every chunk runs at once
            T = fixed + (B * b + N * t) / w + tail + (N + B) * o
            t1 = T if t1 is None else t1
            row.append(f"{T:8.1f}/{t1 / (w * T):.2f}" if w > 1 else f"{T:10.1f}")
        print(f"{N:8d} " + " ".join(f"{x:>10s}" for x in row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
