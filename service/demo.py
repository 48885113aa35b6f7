"""``pointmill demo``: a synthetic city, end to end, with its error against the truth."""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np


def dtm_errors(scene, mosaic: str) -> dict:
    """RMSE of the mosaic's DTM against the scene's true terrain: over open ground and over all cells."""
    import zarr

    g = zarr.open_group(mosaic, mode="r")
    xs, ys = np.asarray(g["x"][:]), np.asarray(g["y"][:])
    dtm = np.asarray(g["dtm"][:], np.float64)
    gx, gy = np.meshgrid(xs, ys)
    inside = ((gx >= scene.bounds[0]) & (gx <= scene.bounds[2]) & (gy >= scene.bounds[1]) & (gy <= scene.bounds[3])
              & np.isfinite(dtm))
    truth = scene.terrain(gx[inside], gy[inside])
    err = dtm[inside] - truth
    covered = (scene.building_index(gx[inside], gy[inside]) >= 0) | np.isfinite(scene.canopy(gx[inside], gy[inside]))
    open_err = err[~covered]
    return {
        "rmse_all": float(np.sqrt(np.mean(err ** 2))),
        "rmse_open": float(np.sqrt(np.mean(open_err ** 2))) if len(open_err) else float("nan"),
        "p95_abs_all": float(np.percentile(np.abs(err), 95)),
        "cells": int(inside.sum()),
    }


def write_job_file(spec, path: Path) -> Path:
    """The demo's job as a job file beside it (paths relative to it): ``pointmill run`` and ``pointmill
    submit`` take it as it is."""
    import json

    base = path.parent.resolve()

    def rel(p: str) -> str:
        q = Path(p).resolve()
        return str(q.relative_to(base)) if q.is_relative_to(base) else str(q)

    lines = ["# the pointmill demo's job (pointmill demo writes it); paths are relative to this file",
             f"catalog = {json.dumps(rel(spec.catalog))}", f"output = {json.dumps(rel(spec.output))}",
             f"crs = {json.dumps(spec.crs)}", f"tile = {spec.tile:g}", f"cell = {spec.cell:g}",
             f"products = {json.dumps(list(spec.products))}"]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_demo(out: str | None = None, seed: int = 0, n_workers: int | None = None) -> int:
    from pointmill.testing.synthetic import demo_city

    from .cmd_run import execute, print_report, spec_from_inputs
    from .export import quicklook

    from .warmup import cache_is_warm, cache_where, warm

    work = Path(out) if out else Path(tempfile.mkdtemp(prefix="pointmill-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    if not cache_is_warm():
        # compile every kernel once, here, before the workers start (each would compile them all)
        tw = time.perf_counter()
        rep = warm(announce=lambda text: print(f"{text}...", flush=True))
        if rep.compiled:
            print(f"kernels compiled in {time.perf_counter() - tw:.1f} s and cached in {cache_where()}")
    t0 = time.perf_counter()
    scene, paths = demo_city(work / "tiles", seed=seed)
    n_points = 0
    import laspy

    for p in paths:
        with laspy.open(str(p)) as r:
            n_points += r.header.point_count
    print(f"synthetic city: {len(paths)} LAZ tiles, {n_points:,} points, {scene.crs}, "
          f"{len(scene.buildings)} buildings, {len(scene.trees)} trees ({time.perf_counter() - t0:.1f} s) "
          f"in {work / 'tiles'}")
    spec = spec_from_inputs([str(work / "tiles")], str(work / "city.zarr"), cell=1.0, tile=400.0)
    job_file = write_job_file(spec, work / "city.toml")
    spec = spec.model_copy(update={"mode": "replace"})  # a rerun in the same --out makes the city anew
    t1 = time.perf_counter()
    report = execute(spec, n_workers=n_workers)
    wall = time.perf_counter() - t1
    if report.state.value == "running":  # Ctrl-C: the line saying so is printed
        print(f"resume it with: pointmill run {job_file}")
        return 130
    print_report(report)
    png = quicklook(spec.output, work / "city_quicklook.png", title=f"pointmill demo city (seed {seed})")
    errs = dtm_errors(scene, spec.output)
    print(f"mosaic:    {spec.output}")
    print(f"quicklook: {png}")
    print(f"throughput: {n_points / wall / 1e6:.2f} M points/s wall ({wall:.1f} s for {n_points:,} points, "
          f"catalogue scan and cluster start included)")
    print(f"DTM error vs true terrain: RMSE {errs['rmse_open']:.3f} m over open ground, "
          f"{errs['rmse_all']:.3f} m over all {errs['cells']:,} cells (95th pct |err| {errs['p95_abs_all']:.3f} m)")
    print(f"job file:  {job_file} (pointmill run {job_file} resumes or, with --restart, recomputes it)")
    print("open it:   python -c \"import xarray as xr; print(xr.open_zarr('%s'))\"" % spec.output)
    from .report import exit_code

    return exit_code(report.state)
