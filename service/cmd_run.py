"""``pointmill run``, ``pointmill plan`` and ``pointmill demo``."""
from __future__ import annotations

import contextlib
import json
import logging
import signal
import sys
import threading
from pathlib import Path

log = logging.getLogger(__name__)

# options a resumed job must share with the mosaic it finishes (service/job.py names them when they differ)
PROCESSING_FIELDS = ("products", "ground", "noise", "dsm", "dtm", "morphology", "zarr_format", "helmert", "grid_dir")
# options of the one-command form (pointmill run --input ... --out ...), by their argparse names
INPUT_ONLY = ("input", "out", "crs", "assume_crs", "cell", "tile", "products", "area")
MODES = ("full", "resume", "incremental", "replace")


def _err(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def register(sub):
    r = sub.add_parser(
        "run", help="run a job: from a job file (TOML), or straight from input files",
        description="pointmill run JOB.toml, or pointmill run --input PATH... --out OUT.zarr. An existing "
                    "output of the same job is resumed: tiles already done from the same inputs are kept.",
        epilog="Ctrl-C stops the job cleanly; the same command resumes it.")
    r.add_argument("job", nargs="?", metavar="JOB.toml", help="job file (TOML); or give --input and --out instead")
    g = r.add_argument_group("without a job file (these apply only with --input)")
    g.add_argument("--input", nargs="+", metavar="PATH",
                   help="LAS/LAZ/COPC files, folders (searched recursively), globs or .vpc files")
    g.add_argument("--out", metavar="OUT.zarr",
                   help="the mosaic to write; its catalogue is kept beside it as OUT.catalog.sqlite")
    g.add_argument("--crs", help="mosaic CRS, projected, in metres (default: the CRS of the input files "
                                 "holding most points; always printed)")
    g.add_argument("--assume-crs", metavar="CRS",
                   help="CRS of the input files that carry none (or one that contradicts their coordinates)")
    g.add_argument("--cell", type=float, help="cell size in metres (default 1)")
    g.add_argument("--tile", type=float, help="tile size in metres, a whole multiple of --cell (default 500)")
    g.add_argument("--products", metavar="LIST", help="comma-separated: dsm,dtm,chm,morphology (default dsm,dtm,chm)")
    g.add_argument("--area", type=float, nargs=4, metavar=("XMIN", "YMIN", "XMAX", "YMAX"),
                   help="the area to process, in the mosaic CRS (default: the extent of the input files)")
    m = r.add_argument_group("an existing output")
    m.add_argument("--restart", action="store_true",
                   help="recompute everything: delete the existing mosaic and write it anew (mode replace)")
    m.add_argument("--mode", choices=MODES, help="what to do with an existing output (default: the job file's "
                                                 "mode, else resume: keep the tiles done from the same inputs)")
    x = r.add_argument_group("where and how it runs")
    x.add_argument("--scheduler", metavar="URL", help="join this Dask scheduler (tcp://HOST:PORT) instead of "
                                                      "starting a LocalCluster")
    x.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: one per core)")
    x.add_argument("--report", metavar="FILE", help="also write the job report (JSON) to this file")
    x.add_argument("--quiet", action="store_true", help="no progress lines")
    r.set_defaults(func=cmd_run)

    p = sub.add_parser("plan", help="show the grid and list the chunks a job would compute "
                                    "(optionally only those changed since a scan)")
    p.add_argument("job", metavar="JOB.toml", help="job file (TOML)")
    p.add_argument("--changed-since", type=int, metavar="SCAN_ID", help="only chunks affected by later scans")
    p.add_argument("--json", action="store_true", help="one JSON object per chunk")
    p.set_defaults(func=cmd_plan)

    d = sub.add_parser("demo", help="generate a synthetic city, process it on a LocalCluster, report accuracy")
    d.add_argument("--out", metavar="DIR", help="working folder, kept (default: a new temporary folder); also "
                                                "gets city.toml, the demo's job as a job file")
    d.add_argument("--seed", type=int, default=0, help="seed of the synthetic city (default 0): the same seed "
                                                       "gives the same city")
    d.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: one per core)")
    d.set_defaults(func=cmd_demo)


# -- the job -------------------------------------------------------------------------------------
def spec_from_inputs(inputs, out, **options):
    """:func:`pointmill.service.jobs.spec_from_inputs`, with the scan's progress, the catalogue it keeps,
    the quarantined files and the mosaic CRS printed."""
    from .jobs import InputsScan, spec_from_inputs as build
    from .progress import ProgressDisplay

    def quarantined(path, reason):
        _err(f"quarantined {path}: {reason}")

    info = InputsScan("")
    _quiet_scan_log()
    spec = build(inputs, out, progress=ProgressDisplay(interval=2.0).counter(), quarantined=quarantined,
                 info=info, **options)
    for line in info.lines():
        _err(line)
    return spec


def _quiet_scan_log() -> None:
    """The scan's quarantines are printed as such; its log lines would say them twice (-v shows them)."""
    if logging.getLogger().getEffectiveLevel() >= logging.WARNING:
        logging.getLogger("pointmill.catalog.scan").setLevel(logging.ERROR)


def local_errors(data: dict) -> list[tuple[str, str]]:
    """What a job file names that can be checked on this machine before anything runs: the catalogue
    exists, the output is not something else."""
    from .modes import output_state

    errors = []
    cat = data.get("catalog")
    if isinstance(cat, str) and "://" not in cat and not Path(cat).exists():
        errors.append(("catalog", f"catalogue {cat} does not exist; create it with "
                                  f"'pointmill catalog scan FOLDER --db {cat}'"))
    out = data.get("output")
    if isinstance(out, str) and "\x00" not in out and output_state(out) == "other":
        errors.append(("output", f"{out} exists and is not a pointmill mosaic; pointmill neither writes into it "
                                 f"nor deletes it: choose another output"))
    return errors


def load_job_file(path):
    """(spec, whether the file sets ``mode``) of a job file; every error found in one round (the spec's
    fields, the catalogue, the output)."""
    from .spec import JobSpec, SpecError, read_job_file

    data = read_job_file(path)
    errors: list[tuple[str, str]] = []
    spec = None
    try:
        spec = JobSpec.parse(data, source=str(path))
    except SpecError as exc:
        errors += exc.errors
    named = {f for f, _ in errors}
    errors += [e for e in local_errors(data) if e[0] not in named]
    if errors:
        raise SpecError(errors, str(path))
    return spec, "mode" in data


def load_spec(args):
    """The job of ``pointmill run``: its job file or its --input options, every error in one round, with
    the mode the command line asks for (default: resume)."""
    from .spec import SpecError

    errors = []
    if args.restart and args.mode not in (None, "replace"):
        errors.append(("--restart", f"--restart recomputes everything (mode replace); it cannot go with "
                                    f"--mode {args.mode}"))
    if args.job:
        for name in INPUT_ONLY:
            if getattr(args, name) is not None:
                flag = "--" + name.replace("_", "-")
                errors.append((flag, "give either a job file or --input, not both" if name == "input" else
                               f"applies only with --input; with a job file, set it in {args.job}"
                               + ("" if name in ("out", "assume_crs") else f" ({name} = ...)")))
        if errors:
            raise SpecError(errors, "command line")
        spec, given = load_job_file(args.job)
    else:
        if not args.input or not args.out:
            errors.append(("<command line>", "give a job file (pointmill run JOB.toml), or --input PATH... and "
                                             "--out OUT.zarr"))
        if errors:
            raise SpecError(errors, "command line")
        products = [p.strip() for p in args.products.split(",") if p.strip()] if args.products else None
        spec = spec_from_inputs(args.input, args.out, crs=args.crs, assume_crs=args.assume_crs,
                                cell=1.0 if args.cell is None else args.cell,
                                tile=500.0 if args.tile is None else args.tile, products=products, area=args.area)
        given = False
    mode = "replace" if args.restart else args.mode or (spec.mode if given else "resume")
    return spec.model_copy(update={"mode": mode})


# -- running it ----------------------------------------------------------------------------------
@contextlib.contextmanager
def _sigint(handler):
    """``handler`` for SIGINT inside the block (main thread only; elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def _cluster(scheduler, n_workers, opts=None, early=None):
    """A Dask client (LocalCluster unless ``scheduler``, with ``opts``: see
    ``service.cluster.local_options``; ``early``'s when it started one of that kind while the job
    was planned), whose worker processes ignore Ctrl-C: the terminal sends SIGINT to the whole
    process group, and only this process should act on it."""
    from .cluster import connect

    opts = dict(opts or {})
    if opts.get("processes", True) is False:
        _err(f"a small job: running in this process on {opts['threads_per_worker']} threads "
             f"(POINTMILL_INPROCESS_POINTS=0 starts worker processes)")
    with contextlib.ExitStack() as cleanup:
        got = early.take(opts) if early is not None and scheduler is None else None
        if got is not None:
            from distributed import Client

            cluster, stack = got
            cleanup.enter_context(stack)
            client = cleanup.enter_context(Client(cluster))
        else:
            with _sigint(signal.SIG_IGN):  # inherited by worker processes spawned now
                client = connect(cleanup, scheduler, opts.pop("n_workers", n_workers), **opts)
        if logging.getLogger().getEffectiveLevel() > logging.INFO:
            # a lost scheduler makes tornado log the client's broken callbacks as tracebacks before the
            # job's own one-line error says what happened (-v shows them)
            logging.getLogger("tornado.application").setLevel(logging.CRITICAL)
        if scheduler is None and got is None:
            _workers_ignore_sigint(client)
        if scheduler is None and logging.getLogger().getEffectiveLevel() > logging.INFO:
            try:  # our own workers: a chunk cancelled by Ctrl-C is not worth a warning (-v shows it)
                client.run(_quiet_worker_logs)
            except Exception:  # noqa: BLE001
                pass
        yield client
        if _quiet_close.is_set() and logging.getLogger().getEffectiveLevel() > logging.INFO:
            # after Ctrl-C the cluster goes down with chunks still running: its noise is not news (-v shows it)
            _silence_dask_logs()
            if scheduler is None:
                try:
                    client.run(_silence_dask_logs)
                except Exception:  # noqa: BLE001 - a worker already gone
                    pass


_quiet_close = threading.Event()


def _workers_ignore_sigint(client) -> None:
    try:  # a worker forked from a forkserver started earlier gets back that server's own handler
        client.run(_ignore_sigint)
    except Exception:  # noqa: BLE001
        pass


def _ignore_sigint() -> None:
    """On a local worker (in its main thread, where Dask runs ``client.run``): Ctrl-C is the driver's."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _quiet_worker_logs() -> None:
    logging.getLogger("distributed.worker.state_machine").setLevel(logging.ERROR)


def _silence_dask_logs() -> None:
    # dask's logging config gives some children a level of their own (distributed.client: warning)
    names = [n for n in list(logging.root.manager.loggerDict) if n.startswith(("distributed.", "tornado.", "asyncio."))]
    for name in ("distributed", "tornado", "asyncio", *names):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def describe_job(prepared) -> list[str]:
    """What ``pointmill run`` and ``pointmill plan`` say about a prepared job before it runs."""
    spec, L = prepared.spec, prepared.layout
    n_tiles = L.ntiles_x * L.ntiles_y
    x0, y0, x1, y1 = L.bounds
    lines = [f"job: {prepared.total} chunk{'s' * (prepared.total != 1)} of {spec.tile:g} m tiles "
             f"(buffer {prepared.context.buffer:g} m), cell {spec.cell:g} m, CRS {spec.crs}, "
             f"products {','.join(spec.products)} -> {spec.output}",
             f"grid: {L.ntiles_x} × {L.ntiles_y} tiles, {L.shape[1]:,} × {L.shape[0]:,} cells, "
             f"x {x0:.0f}–{x1:.0f}, y {y0:.0f}–{y1:.0f}"
             + (f"; {n_tiles - prepared.total} tile{'s' * (n_tiles - prepared.total != 1)} without data skipped"
                if n_tiles > prepared.total and spec.mode != "incremental" else "")]
    return lines


def _warm_if_cold(scheduler) -> None:
    """Compile the kernels here, once, before a LocalCluster's workers would each compile them."""
    if scheduler is not None:
        return
    from .warmup import cache_is_warm, cache_where, warm

    if cache_is_warm():
        return
    import time

    t0 = time.perf_counter()
    rep = warm(announce=lambda text: _err(f"{text}..."))
    if rep.compiled:
        _err(f"kernels compiled in {time.perf_counter() - t0:.0f} s and cached in {cache_where()}")


def execute(spec, *, scheduler=None, n_workers=None, quiet=False, report_path=None, from_inputs=False):
    """Prepare and run ``spec``, printing what it does; Ctrl-C halts it cleanly (the report's state
    stays ``running``: the same command resumes it). A local cluster starts while the job is planned
    (``service.cluster.EarlyCluster``)."""
    from .modes import output_state

    resuming = spec.mode == "resume" and output_state(spec.output) == "mosaic"
    early = None
    if scheduler is None:
        from .cluster import EarlyCluster, catalogue_is_small, prestart

        small = catalogue_is_small(spec)
        if not small:
            prestart()  # the local workers' forkserver imports while the job is planned
        early = EarlyCluster.start(small, n_workers, on_ready=_workers_ignore_sigint)  # the cluster starts meanwhile
    try:
        return _execute(spec, early, scheduler=scheduler, n_workers=n_workers, quiet=quiet,
                        report_path=report_path, from_inputs=from_inputs, resuming=resuming)
    finally:
        if early is not None:
            early.close()  # not taken (the plan failed, or asked for another kind): closed now


def _execute(spec, early, *, scheduler, n_workers, quiet, report_path, from_inputs, resuming):
    from .job import prepare_job
    from .jobs import INPUT_FLAGS, run
    from .progress import ProgressDisplay
    from .spec import SpecError, with_flags

    try:
        prepared = prepare_job(spec)
    except SpecError as exc:
        if from_inputs:
            exc = with_flags(exc, INPUT_FLAGS)
        if resuming and {f for f, _ in exc.errors} & {"tile", "cell", "crs", "catalog", "area", "buffer",
                                                      "--tile", "--cell", "--crs", "--input", "--area"} | \
                set(PROCESSING_FIELDS):
            exc.hint = (f"{spec.output} holds another job, so it cannot be resumed: --restart replaces it with "
                        f"this one (or write to another {'--out' if from_inputs else 'output'})")
        raise exc from None
    for line in describe_job(prepared):
        _err(line)
    for w in prepared.report_extras.get("warnings", []):
        _err(f"warning: {w}")
    if resuming:
        _err(f"resuming {spec.output}: the tiles it holds as done from the same inputs are kept "
             f"(--restart recomputes everything)")
    _warm_if_cold(scheduler)
    stop = threading.Event()

    def interrupted(signum, frame):
        if stop.is_set():  # a second Ctrl-C: stop waiting
            raise KeyboardInterrupt
        stop.set()
        _quiet_close.set()

    display = None if quiet else ProgressDisplay(interval=2.0)
    _quiet_close.clear()
    from .cluster import describe_local, local_options

    opts = local_options(prepared, n_workers) if scheduler is None else {}
    with _cluster(scheduler, n_workers, opts, early) as client, _sigint(interrupted):
        if scheduler is None:
            report_extras = {"local_cluster": describe_local(opts, n_workers)}
        else:
            report_extras = {}
        report = run(spec, prepared=prepared, client=client, progress=display, report_path=report_path,
                     stop=stop, extras=report_extras)
        if display is not None:
            display.close()
        if getattr(client, "status", "running") != "running":
            _quiet_close.set()  # the scheduler is gone (the report says so): closing the client is noise
        if spec.area is None:  # every point of the files lies in the mosaic
            report.extras.setdefault("points_in_files", sum(int(r.point_count or 0) for r in prepared.plan.records))
        if stop.is_set() and report.state.value == "running":
            _err(f"pointmill: interrupted: {report.complete} of {report.total} chunks done and kept in "
                 f"{spec.output}; run the same command again to resume")
    return report


def print_report(report, out=None):
    from .progress import mpts

    out = out or sys.stdout  # looked up now: the stream at import time may be gone (pytest's capture)
    if report.total and report.skipped == report.total:
        print(f"state: {report.state.value}; all {report.total} chunks were already done from the same inputs: "
              f"nothing to compute (--restart recomputes everything)", file=out)
        return
    parts = [f"{report.done} computed"]
    if report.empty:
        parts.append(f"{report.empty} without data")
    if report.skipped:
        parts.append(f"{report.skipped} already done (skipped)")
    parts.append(f"{report.failed} failed")
    rate = ""
    if report.points and report.elapsed > 0:
        rate = f" ({mpts(report.points / report.elapsed)} M points/s)"
    print(f"state: {report.state.value}; {report.complete}/{report.total} chunks: {', '.join(parts)}; "
          f"{report.points:,} points in {report.elapsed:.1f} s{rate}", file=out)
    if report.error:
        print(f"  {report.error}", file=out)
    in_files = report.extras.get("points_in_files")
    if (in_files and report.done and not report.skipped and not report.failed and report.complete == report.total
            and in_files != report.points):  # a job that stopped early holds fewer points for that reason alone
        n = in_files - report.points
        print(f"  the input files hold {in_files:,} points; {n:,} {'is' if n == 1 else 'are'} not in the mosaic: "
              f"withheld or classed 7/18 by their file", file=out)
    for f in report.failures[:20]:
        print(f"  failed {f.get('key')}: {f.get('error')}", file=out)
    for f in report.skipped_files[:20]:
        print(f"  skipped file {f.get('path')}: {f.get('reason')}", file=out)
    for w in report.warnings[:5]:
        print(f"  warning {w.get('chunk')}: {w.get('message')}", file=out)
    if len(report.warnings) > 5:
        print(f"  ... {len(report.warnings) - 5} more warnings (see the report)", file=out)
    for f in report.lost_files[:20]:
        print(f"  points lost ({f.get('stage')}) {f.get('path')}: {f.get('reason')}", file=out)
    if len(report.lost_files) > 20:
        print(f"  ... {len(report.lost_files) - 20} more files lost points (see the report)", file=out)
    if report.retries:
        lost = (f", {report.lost_attempts} lost with a dead worker ({report.lost_seconds:.1f} s of work)"
                if report.lost_attempts else "")
        print(f"  retries: {report.retries}{lost}", file=out)


def cmd_run(args) -> int:
    spec = load_spec(args)
    report = execute(spec, scheduler=args.scheduler, n_workers=args.workers, quiet=args.quiet,
                     report_path=args.report, from_inputs=not args.job)
    if report.state.value == "running":  # halted by Ctrl-C; the line saying so is printed
        return 130
    from .report import exit_code

    print_report(report)
    print(f"mosaic: {spec.output}")
    return exit_code(report.state)


def cmd_plan(args) -> int:
    from .job import prepare_job

    spec, given = load_job_file(args.job)
    if args.changed_since is not None:
        spec = spec.model_copy(update={"mode": "incremental", "changed_since": args.changed_since})
    elif not given:
        spec = spec.model_copy(update={"mode": "resume"})  # as pointmill run would
    prepared = prepare_job(spec, create_output=False)
    for line in describe_job(prepared):
        print(line, file=sys.stderr)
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
