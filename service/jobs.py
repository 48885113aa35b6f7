"""The one job path: prepare a job, run it, store its report in the mosaic, return the report.

The CLI (``pointmill run``), the service and the benchmarks all call :func:`run`.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)


def run(spec, *, scheduler=None, client=None, n_workers=None, progress=None, report_path=None, prepared=None,
        limits=None, ledger=None, job_id: str | None = None, extras: dict | None = None, **runner_options):
    """Prepare and run ``spec`` (a :class:`~pointmill.service.spec.JobSpec`, a dict or a job file path).

    ``spec.mode`` says what happens to an existing output (see :mod:`service.modes`): ``full``
    refuses it, ``resume`` skips the tiles it holds as done from the same inputs,
    ``incremental`` recomputes the changed tiles, ``replace`` recreates it. ``limits``
    (:class:`~pointmill.service.spec.Limits`) defaults to the library's generous ones.
    ``runner_options`` go to :func:`~pointmill.service.runner.run_job` (cancel, stop,
    max_in_flight, policy, chunk_fn...). Returns the :class:`~pointmill.service.report.JobReport`.
    Unless the job was halted (state ``running``: it resumes later), the report, with ``job_id``
    when given, is stored in the mosaic's ``pointmill:report`` attribute and, with
    ``report_path``, written as JSON. ``extras`` are added to the report's extras.
    """
    from .job import prepare_job
    from .machine import JobState
    from .modes import with_mosaic_record
    from .runner import run_job

    spec = as_spec(spec)
    t0 = time.perf_counter()
    if scheduler is None and client is None:
        from .cluster import catalogue_is_small, prestart

        if not catalogue_is_small(spec):
            prestart()  # the local workers' forkserver imports while the job is planned
    if prepared is None:
        prepared = prepare_job(spec, limits=limits)
    ledger = with_mosaic_record(prepared, ledger)
    report = _nothing_to_do(prepared, ledger)  # a resumed job that is complete: no cluster needed
    if report is None:
        report = run_job(spec, prepared=prepared, scheduler=scheduler, client=client, n_workers=n_workers,
                         progress=progress, ledger=ledger, **runner_options)
    elif progress is not None:
        from .progress import Progress

        progress(Progress("succeeded", report.total, report.total, 0, 0, 0, report.skipped, 0,
                          time.perf_counter() - t0, 0.0, 0.0, 0.0))
    report.elapsed = report.elapsed or (time.perf_counter() - t0)
    report.extras.update(extras or {})  # what the caller knows about the run (e.g. its local cluster)
    if report.state is JobState.RUNNING:
        return report
    d = report_dict(report, job_id)
    save_report(spec.output, d)
    if report_path:
        Path(report_path).write_text(json.dumps(d, indent=2, default=str))
    return report


def _nothing_to_do(prepared, ledger, batch: int = 512):
    """The report of a job whose every chunk the ledger holds as complete from the same inputs (a
    finished job resumed), its overviews rebuilt here; None as soon as one chunk needs computing."""
    from .machine import JobState
    from .report import JobReport

    tasks = iter(prepared.tasks())
    n = 0
    while True:
        chunk = [t for _, t in zip(range(batch), tasks)]
        if not chunk:
            break
        known = ledger.lookup([t.key for t in chunk])
        for t in chunk:
            rec = known.get(t.key)
            if rec is None or not rec.state.complete or rec.fingerprint != getattr(t, "fingerprint", None):
                return None
        n += len(chunk)
    if n == 0:
        return None
    report = JobReport(state=JobState.SUCCEEDED, error=None, total=n, done=0, empty=0, skipped=n, failed=0,
                       points=0, elapsed=0.0, points_per_s=0.0, retries=0,
                       extras=dict(getattr(prepared, "report_extras", {}) or {}))
    finish = getattr(prepared, "finish", None)
    if finish is not None:  # an earlier run may have stopped after its last tile, before the overviews
        from .lock import output_lock

        with output_lock(getattr(prepared.spec, "output", None)):
            report.extras["overviews"] = finish(None)
    return report


def as_spec(spec):
    """A :class:`~pointmill.service.spec.JobSpec` from a spec, a dict or a job file path."""
    from .spec import JobSpec

    if isinstance(spec, (str, Path)):
        return JobSpec.from_toml(spec)
    if isinstance(spec, dict):
        return JobSpec.parse(spec)
    return spec


def report_dict(report, job_id: str | None = None) -> dict:
    """The report as stored (mosaic attribute, service store, ``--report`` file)."""
    d = report.to_dict()
    if job_id is not None:
        d["job_id"] = job_id
    return d


# the spec fields of the one-command form, named as its flags in error messages
INPUT_FLAGS = {"crs": "--crs", "cell": "--cell", "tile": "--tile", "products": "--products", "area": "--area",
               "output": "--out", "catalog": "--input", "mode": "--mode", "assume_crs": "--assume-crs",
               "<spec>": "<command line>"}


@dataclass
class InputsScan:
    """What :func:`spec_from_inputs` did before the job: the catalogue it keeps, the scan, the CRS choice."""

    catalog: str
    scan_id: int = 0
    counts: dict = field(default_factory=dict)
    left_out: int = 0  # catalogued by an earlier run, not among this run's inputs (marked removed)
    quarantined: list = field(default_factory=list)
    files: int = 0  # usable files
    crs_note: str = ""

    def lines(self) -> list[str]:
        c = self.counts
        parts = [f"{c.get(k, 0)} {k}" for k in ("added", "changed", "unchanged") if c.get(k)]
        if self.left_out:
            parts.append(f"{self.left_out} left out (not among this run's inputs)")
        if self.quarantined:
            parts.append(f"{len(self.quarantined)} quarantined")
        out = [f"catalogue {self.catalog} (kept beside the output; scan {self.scan_id}: {', '.join(parts) or 'empty'}; "
               f"{self.files} usable file{'s' * (self.files != 1)})"]
        if self.crs_note:
            out.append(self.crs_note)
        return out


def input_option_errors(inputs, out, *, crs=None, assume_crs=None, cell=1.0, tile=500.0, products=None,
                        area=None) -> list[tuple[str, str]]:
    """Everything about the one-command form's options that can be checked before scanning, as
    (flag, message) pairs: the inputs exist, the output can be written, the CRSs are known, the grid,
    the products and the area are valid."""
    from pointmill.catalog.crs import parse_user_crs

    from .modes import output_state
    from .spec import JobSpec, SpecError, unknown_crs, with_flags

    errors: list[tuple[str, str]] = []
    for p in inputs or []:
        if not Path(p).exists() and not (any(c in str(p) for c in "*?[") and list(Path().glob(str(p)))):
            errors.append(("--input", f"no such file or folder: {p}"))
    if not inputs:
        errors.append(("--input", "give the LAS/LAZ/COPC files or folders to process"))
    if not out:
        errors.append(("--out", "give the output mosaic, e.g. --out city.zarr"))
    elif output_state(str(out)) == "other":
        kind = "a file" if Path(out).is_file() else "a folder that is not a pointmill mosaic"
        errors.append(("--out", f"{out} is {kind}; pointmill neither writes into it nor deletes it: choose another "
                                f"--out (a new path, an empty folder, or a pointmill mosaic)"))
    if assume_crs is not None:
        try:
            parse_user_crs(assume_crs)
        except Exception as exc:  # noqa: BLE001 - pyproj's CRSError, our CRSError
            errors.append(("--assume-crs", unknown_crs(assume_crs, getattr(exc, "__cause__", None) or exc)))
    data = {"catalog": "-", "output": str(out or "-"), "crs": crs or "EPSG:3857", "cell": cell, "tile": tile}
    if products:
        data["products"] = products
    if area is not None:
        data["area"] = list(area)
    try:
        JobSpec.parse(data)
    except SpecError as exc:
        errors += with_flags(exc, INPUT_FLAGS).errors
    return errors


def spec_from_inputs(inputs, out, *, crs=None, assume_crs=None, cell=1.0, tile=500.0, products=None, area=None,
                     progress=None, quarantined=None, info: InputsScan | None = None):
    """The job of the common case: scan ``inputs`` into ``OUT.catalog.sqlite`` beside ``out``; the
    mosaic CRS defaults to the CRS holding most points.

    The catalogue holds exactly this run's inputs: files catalogued by an earlier run and not
    named now are marked removed, and every file's CRS is judged with this run's ``assume_crs``
    (a file quarantined for want of a CRS is released by it; without it, a file that had only the
    assumed CRS is quarantined again). Every option is checked before anything is written: a
    :class:`~pointmill.service.spec.SpecError` names the flags (``--cell``). ``progress(done, total)``
    follows the scan; ``quarantined(path, reason)`` is called for each file the scan set aside;
    ``info`` (an :class:`InputsScan`) is filled with what was done. Raises SpecError naming
    ``--crs`` when no file has a usable CRS and none is given.
    """
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import iter_lidar_files, scan

    from .spec import JobSpec, SpecError, with_flags

    errors = input_option_errors(inputs, out, crs=crs, assume_crs=assume_crs, cell=cell, tile=tile,
                                 products=products, area=area)
    if errors:
        raise SpecError(errors, "command line")
    out = Path(out).resolve()
    db = out.with_name(out.name.removesuffix(".zarr") + ".catalog.sqlite")
    info = info if info is not None else InputsScan(str(db))
    info.catalog = str(db)
    named = {str(p) for p in iter_lidar_files(inputs)}
    if not named:
        raise SpecError([("--input", f"no .las, .laz or .copc.laz file in {', '.join(map(str, inputs))}")],
                        "command line")
    with Catalog(db) as cat:
        res = scan(cat, inputs, assume_crs=assume_crs, progress=progress, reassess_crs=True)
        stale = [r.path for r in cat.files(status=None) if r.status != "removed" and r.path not in named]
        if stale:  # files of an earlier run, not named now: not part of this job
            cat.mark_removed(stale, res.scan_id)
            cat.commit()
        info.scan_id, info.counts, info.left_out = res.scan_id, res.counts(), len(stale)
        info.quarantined = list(res.quarantined) + [(r.path, r.reason) for r in cat.files("quarantined")
                                                    if r.path not in {p for p, _ in res.quarantined}]
        info.files = sum(1 for _ in cat.files("ok"))
        if quarantined is not None:
            for path, reason in info.quarantined:
                quarantined(path, reason)
        if crs is None:
            crs, info.crs_note = choose_crs(cat)
            if crs is None:
                hint = ("; give --assume-crs for the files that carry none (e.g. --assume-crs EPSG:2154)"
                        if info.quarantined else "")
                raise SpecError([("--crs", f"no input file has a usable CRS{hint}")], "command line")
        else:
            info.crs_note = f"mosaic CRS {crs} (--crs)"
    data = {"catalog": str(db), "output": str(out), "crs": crs, "cell": cell, "tile": tile}
    if products:
        data["products"] = products
    if area is not None:
        data["area"] = [float(v) for v in area]
    try:
        return JobSpec.parse(data, source="command line")
    except SpecError as exc:
        raise with_flags(exc, INPUT_FLAGS) from None


def choose_crs(cat) -> tuple[str | None, str]:
    """The mosaic CRS for the usable files of ``cat`` (the one holding most points), and a line saying
    how it was chosen."""
    from collections import Counter

    files, points = Counter(), Counter()
    for r in cat.files("ok"):
        if r.effective_crs:
            files[r.effective_crs] += 1
            points[r.effective_crs] += r.point_count
    if not points:
        return None, ""
    wkt = points.most_common(1)[0][0]
    name = _crs_name(wkt)
    if len(points) == 1:
        return name, f"mosaic CRS {name}: the CRS of every input file (--crs to choose another)"
    total = sum(points.values())
    others = ", ".join(f"{_crs_name(w)} ({files[w]} file{'s' * (files[w] != 1)})" for w, _ in points.most_common()[1:])
    return name, (f"mosaic CRS {name}: the CRS of {files[wkt]} of {sum(files.values())} input files "
                  f"({100 * points[wkt] / max(total, 1):.0f} % of the points); the others ({others}) are "
                  f"reprojected into it (--crs to choose another)")


def dominant_crs(cat) -> str | None:
    """The CRS (as ``AUTH:CODE`` when it has one) of the usable files holding most points."""
    return choose_crs(cat)[0]


def _crs_name(wkt: str) -> str:
    from pyproj import CRS

    crs = CRS.from_user_input(wkt)
    code = crs.to_epsg()
    if code:
        return f"EPSG:{code}"
    auth = crs.to_authority()
    return ":".join(auth) if auth else crs.to_wkt()


def save_report(output, d: dict) -> None:
    """Store the report (JSON-safe) in the mosaic's ``pointmill:report`` attribute."""
    try:
        import zarr

        from pointmill.workers.writer import consolidate

        g = zarr.open_group(output, mode="r+", use_consolidated=False)
        g.attrs["pointmill:report"] = json.loads(json.dumps(d, default=str))
        consolidate(output)
    except Exception as exc:  # the mosaic is fine; only the attribute is missing
        log.warning("could not store the report in %s: %s", output, exc)


def open_mosaic(path, **kwargs):
    """Open a mosaic with xarray (``xarray.open_zarr``), CRS available through rioxarray."""
    import xarray as xr

    try:
        import rioxarray  # noqa: F401  (registers .rio)
    except ImportError:  # pragma: no cover
        pass
    return xr.open_zarr(str(path), **kwargs)
