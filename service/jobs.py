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
        limits=None, ledger=None, **runner_options):
    """Prepare and run ``spec`` (a :class:`~pointmill.service.spec.JobSpec`, a dict or a job file path).

    ``spec.mode`` says what happens to an existing output (see :mod:`service.modes`): ``full``
    refuses it, ``resume`` skips the tiles it holds as done from the same inputs,
    ``incremental`` recomputes the changed tiles, ``replace`` recreates it. ``limits``
    (:class:`~pointmill.service.spec.Limits`) defaults to the library's generous ones.
    Returns the :class:`~pointmill.service.runner.JobReport`; the report is also stored in the
    mosaic's ``pointmill:report`` attribute and, with ``report_path``, written as JSON.
    """
    from .job import prepare_job
    from .modes import with_mosaic_record
    from .runner import run_job
    from .spec import JobSpec

    if isinstance(spec, (str, Path)):
        spec = JobSpec.from_toml(spec)
    elif isinstance(spec, dict):
        spec = JobSpec.parse(spec)
    t0 = time.perf_counter()
    if prepared is None:
        prepared = prepare_job(spec, limits=limits)
    report = run_job(spec, prepared=prepared, scheduler=scheduler, client=client, n_workers=n_workers,
                     progress=progress, ledger=with_mosaic_record(prepared, ledger), **runner_options)
    report.elapsed = report.elapsed or (time.perf_counter() - t0)
    d = report.to_dict()
    save_report(spec.output, d)
    if report_path:
        Path(report_path).write_text(json.dumps(d, indent=2, default=str))
    return report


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
