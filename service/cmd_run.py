"""``pointmill run``, ``pointmill plan`` and ``pointmill demo``."""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

log = logging.getLogger(__name__)


def register(sub):
    r = sub.add_parser("run", help="run a job: from a job file (TOML), or straight from input files",
                       description="pointmill run JOB.toml, or pointmill run --input PATH... --out OUT.zarr")
    r.add_argument("job", nargs="?", help="job file (TOML)")
    r.add_argument("--input", nargs="+", metavar="PATH", help="LAS/LAZ/COPC files or folders (no job file)")
    r.add_argument("--out", help="output mosaic (.zarr) for --input")
    r.add_argument("--crs", help="mosaic CRS (default: the inputs' CRS)")
    r.add_argument("--assume-crs", help="CRS of input files that carry none")
    r.add_argument("--cell", type=float, default=1.0, help="cell size in metres (default 1.0)")
    r.add_argument("--tile", type=float, default=500.0, help="tile size in metres (default 500)")
    r.add_argument("--products", default=None, help="comma-separated products (default dsm,dtm,chm)")
    r.add_argument("--scheduler", help="join this Dask scheduler (tcp://HOST:PORT) instead of a LocalCluster")
    r.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: one per core)")
    r.add_argument("--report", help="write the job report (JSON) to this file")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.set_defaults(func=cmd_run)

    p = sub.add_parser("plan", help="list the chunks a job would compute (optionally only those changed since a scan)")
    p.add_argument("job", help="job file (TOML)")
    p.add_argument("--changed-since", type=int, metavar="SCAN_ID", help="only chunks affected by later scans")
    p.add_argument("--json", action="store_true", help="one JSON object per chunk")
    p.set_defaults(func=cmd_plan)

    d = sub.add_parser("demo", help="generate a synthetic city, process it on a LocalCluster, report accuracy")
    d.add_argument("--out", help="working folder (default: a new temporary folder)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--workers", type=int, default=None)
    d.set_defaults(func=cmd_demo)


def spec_from_inputs(inputs, out, **options):
    """:func:`pointmill.service.jobs.spec_from_inputs`, with the scan's progress and quarantines printed."""
    from .jobs import spec_from_inputs as build
    from .progress import ProgressDisplay

    def quarantined(path, reason):
        print(f"quarantined {path}: {reason}", file=sys.stderr)

    return build(inputs, out, progress=ProgressDisplay(interval=2.0).counter(), quarantined=quarantined, **options)


def load_spec(args):
    from .spec import JobSpec, SpecError

    if args.job and args.input:
        raise SpecError([("<command line>", "give either a job file or --input, not both")])
    if args.job:
        return JobSpec.from_toml(args.job)
    if not args.input or not args.out:
        raise SpecError([("<command line>", "give a job file, or --input PATH... and --out OUT.zarr")])
    products = args.products.split(",") if args.products else None
    return spec_from_inputs(args.input, args.out, crs=args.crs, assume_crs=args.assume_crs, cell=args.cell,
                            tile=args.tile, products=products)


def execute(spec, *, scheduler=None, n_workers=None, quiet=False, report_path=None):
    from .job import prepare_job
    from .jobs import run
    from .progress import ProgressDisplay

    if scheduler is None:
        from .cluster import prestart

        prestart()  # the local workers' forkserver imports while the job is planned
    prepared = prepare_job(spec)
    print(f"job: {prepared.total} chunks of {spec.tile:g} m (buffer {prepared.context.buffer:g} m), "
          f"cell {spec.cell:g} m, CRS {spec.crs}, products {','.join(spec.products)} -> {spec.output}",
          file=sys.stderr)
    for w in prepared.report_extras.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    return run(spec, prepared=prepared, scheduler=scheduler, n_workers=n_workers,
               progress=None if quiet else ProgressDisplay(interval=2.0), report_path=report_path)


def print_report(report, out=None):
    out = out or sys.stdout  # looked up now: the stream at import time may be gone (pytest's capture)
    print(f"state: {report.state.value}; {report.complete}/{report.total} chunks "
          f"({report.done} computed, {report.empty} empty, {report.skipped} already done, {report.failed} failed); "
          f"{report.points:,} points in {report.elapsed:.1f} s ({report.points_per_s / 1e6:.2f} M points/s)",
          file=out)
    for f in report.failures[:20]:
        print(f"  failed {f.get('key')}: {f.get('error')}", file=out)
    for f in report.skipped_files[:20]:
        print(f"  skipped file {f.get('path')}: {f.get('reason')}", file=out)


def cmd_run(args) -> int:
    spec = load_spec(args)
    report = execute(spec, scheduler=args.scheduler, n_workers=args.workers, quiet=args.quiet,
                     report_path=args.report)
    print_report(report)
    print(f"mosaic: {spec.output}")
    return 0 if report.state.value == "succeeded" else 1


def cmd_plan(args) -> int:
    from .job import prepare_job
    from .spec import JobSpec

    spec = JobSpec.from_toml(args.job)
    if args.changed_since is not None:
        spec = spec.model_copy(update={"mode": "incremental", "changed_since": args.changed_since})
    prepared = prepare_job(spec, create_output=False)
    n = 0
    for t in prepared.tasks():
        n += 1
        if args.json:
            print(json.dumps({"key": t.key, "tile": [t.ti, t.tj], "bounds": t.bounds,
                              "files": [f.path for f in t.files], "fingerprint": t.fingerprint}))
        else:
            print(f"{t.key}  {len(t.files)} file(s)  {' '.join(Path(f.path).name for f in t.files)}")
    print(f"{n} chunk(s)", file=sys.stderr)
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(out=args.out, seed=args.seed, n_workers=args.workers)
