"""The time line of one whole ``pointmill run`` (issue #16): when each phase ends, when each task runs on which worker.

    python bench/timeline.py JOB.toml [--workers 2] [--json OUT.json]

Runs ``pointmill run JOB.toml --quiet`` in this process (as the CLI does: ``cmd_run.execute``) and
prints, in seconds from the start of this process: imports, planning, cluster start, the first
task's start, the last task's end, the end of the run and of the shutdown; then every Dask task
(bin, noise, chunk) per worker from Dask's task stream, and each worker's idle time between the
cluster start and the last task's end.
"""
from __future__ import annotations

import time

T0 = time.perf_counter()

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("job")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    marks: dict[str, float] = {}

    def mark(name):
        marks.setdefault(name, time.perf_counter() - T0)

    from pointmill.service import cmd_run, job as job_mod, jobs as jobs_mod

    mark("imports")
    prep = job_mod.prepare_job

    def timed_prepare(*a, **k):
        mark("prestart+imports")
        out = prep(*a, **k)
        mark("planned")
        return out

    cmd_run.prepare_job = timed_prepare  # noqa - looked up inside execute() from .job
    job_mod.prepare_job = timed_prepare
    stream: list = []
    real_run = jobs_mod.run

    def timed_run(spec, *, client=None, **k):
        mark("cluster up")
        from distributed import get_task_stream

        with get_task_stream(client) as ts:
            rep = real_run(spec, client=client, **k)
        mark("run returned")
        stream.extend(ts.data)
        return rep

    jobs_mod.run = timed_run
    spec, _ = cmd_run.load_job_file(args.job)
    spec = spec.model_copy(update={"mode": "replace"})
    with contextlib.redirect_stderr(sys.stderr):
        cmd_run.execute(spec, n_workers=args.workers, quiet=True)
    mark("shut down")
    # Dask's task stream: per task {key, worker, startstops: [{action, start, stop}]} in wall-clock time
    wall0 = time.time() - (time.perf_counter() - T0)
    tasks = []
    for t in stream:
        for ss in t.get("startstops", []):
            if ss["action"] != "compute":
                continue
            tasks.append({"key": str(t["key"]), "worker": t["worker"], "start": ss["start"] - wall0,
                          "stop": ss["stop"] - wall0})
    tasks.sort(key=lambda d: d["start"])
    for k, v in marks.items():
        print(f"{v:8.2f} s  {k}")
    if tasks:
        first, last = min(t["start"] for t in tasks), max(t["stop"] for t in tasks)
        print(f"{first:8.2f} s  first task starts\n{last:8.2f} s  last task ends")
        workers = sorted({t["worker"] for t in tasks})
        for w in workers:
            mine = [t for t in tasks if t["worker"] == w]
            busy = sum(t["stop"] - t["start"] for t in mine)
            span = last - marks.get("cluster up", first)
            print(f"worker {w}: {len(mine)} tasks, busy {busy:.2f} s of {span:.2f} s from cluster up to the last task "
                  f"(idle {span - busy:.2f} s)")
            for t in mine:
                kind = t["key"].split("-")[1] if t["key"].startswith("pointmill-") else t["key"]
                name = t["key"].rsplit("-", 2)[-2] if kind not in ("bin", "noise", "context") else t["key"].split("-")[-1]
                print(f"    {t['start']:7.2f} – {t['stop']:7.2f}  ({t['stop'] - t['start']:5.2f} s)  {kind:8s} {name}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"marks": marks, "tasks": tasks}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
