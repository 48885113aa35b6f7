"""The one job path: prepare a job, run it, store its report in the mosaic, return the report.

The CLI (``pointmill run``), the service and the benchmarks all call :func:`run`.
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

log = logging.getLogger(__name__)


def run(spec, *, scheduler=None, client=None, n_workers=None, progress=None, report_path=None, prepared=None,
        limits=None, ledger=None, job_id: str | None = None, **runner_options):
    """Prepare and run ``spec`` (a :class:`~pointmill.service.spec.JobSpec`, a dict or a job file path).

    ``spec.mode`` says what happens to an existing output (see :mod:`service.modes`): ``full``
    refuses it, ``resume`` skips the tiles it holds as done from the same inputs,
    ``incremental`` recomputes the changed tiles, ``replace`` recreates it. ``limits``
    (:class:`~pointmill.service.spec.Limits`) defaults to the library's generous ones.
    ``runner_options`` go to :func:`~pointmill.service.runner.run_job` (cancel, stop,
    max_in_flight, policy, chunk_fn...). Returns the :class:`~pointmill.service.report.JobReport`.
    Unless the job was halted (state ``running``: it resumes later), the report, with ``job_id``
    when given, is stored in the mosaic's ``pointmill:report`` attribute and, with
    ``report_path``, written as JSON.
    """
    from .job import prepare_job
    from .machine import JobState
    from .modes import with_mosaic_record
    from .runner import run_job

    spec = as_spec(spec)
    t0 = time.perf_counter()
    if scheduler is None and client is None:
        from .cluster import prestart

        prestart()  # the local workers' forkserver imports while the job is planned
    if prepared is None:
        prepared = prepare_job(spec, limits=limits)
    report = run_job(spec, prepared=prepared, scheduler=scheduler, client=client, n_workers=n_workers,
                     progress=progress, ledger=with_mosaic_record(prepared, ledger), **runner_options)
    report.elapsed = report.elapsed or (time.perf_counter() - t0)
    if report.state is JobState.RUNNING:
        return report
    d = report_dict(report, job_id)
    save_report(spec.output, d)
    if report_path:
        Path(report_path).write_text(json.dumps(d, indent=2, default=str))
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


def spec_from_inputs(inputs, out, *, crs=None, assume_crs=None, cell=1.0, tile=500.0, products=None,
                     progress=None, quarantined=None):
    """The job of the common case: scan ``inputs`` into ``OUT.catalog.sqlite`` beside ``out``; the
    mosaic CRS defaults to the CRS holding most points.

    ``progress(done, total)`` follows the scan; ``quarantined(path, reason)`` is called for each
    file the scan set aside. Raises :class:`~pointmill.service.spec.SpecError` naming ``crs`` when
    no file has a usable CRS and none is given.
    """
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan

    from .spec import JobSpec, SpecError

    out = Path(out).resolve()
    db = out.with_name(out.name.removesuffix(".zarr") + ".catalog.sqlite")
    with Catalog(db) as cat:
        res = scan(cat, inputs, assume_crs=assume_crs, progress=progress)
        if quarantined is not None:
            for path, reason in res.quarantined:
                quarantined(path, reason)
        if crs is None:
            crs = dominant_crs(cat)
            if crs is None:
                raise SpecError([("crs", "no input file has a usable CRS; give --crs and/or --assume-crs")])
    data = {"catalog": str(db), "output": str(out), "crs": crs, "cell": cell, "tile": tile}
    if products:
        data["products"] = products
    return JobSpec.parse(data, source="command line")


def dominant_crs(cat) -> str | None:
    """The CRS (as ``AUTH:CODE`` when it has one) of the usable files holding most points."""
    from collections import Counter

    from pyproj import CRS

    counts = Counter()
    for r in cat.files("ok"):
        if r.effective_crs:
            counts[r.effective_crs] += r.point_count
    if not counts:
        return None
    wkt = counts.most_common(1)[0][0]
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
