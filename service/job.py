"""Preparing a job: spec → layout, chunk plan, transform checks, empty mosaic, worker context.

Everything that can fail because of the spec or the catalogue fails here, before a
single chunk is submitted: an unknown CRS, a vertical shift whose geoid grid is missing,
an area holding no data.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator

from pointmill.catalog.db import Catalog
from pointmill.errors import CatalogError
from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.catalog.plan import ChunkTask, Plan, catalog_extent, plan_chunks

from .area import job_area
from .spec import LIBRARY_LIMITS, JobSpec, Limits, SpecError

log = logging.getLogger(__name__)


@dataclass
class PreparedJob:
    spec: JobSpec
    context: "object"  # workers.pipeline.JobContext
    layout: MosaicLayout
    plan: Plan
    report_extras: dict = field(default_factory=dict)
    record: "object | None" = None  # service.modes.MosaicRecord: the mosaic's done tiles
    lost_files: list = field(default_factory=list)  # files this job cannot use (_lost_before_reading)

    @property
    def total(self) -> int:
        return self.plan.total

    def tasks(self) -> Iterator[ChunkTask]:
        return self.plan.tasks()

    def clear_tile(self, key: str) -> None:
        """Reset chunk ``key``'s tile to nodata in every layer (a chunk that failed for good, whose last
        attempt may have died halfway through its write)."""
        from pointmill.workers.writer import MosaicWriter

        _, ti, tj = key.split("_")
        ctx = self.context
        MosaicWriter(ctx.output, ctx.layout, ctx.mosaic_id or None).clear_tile(int(ti), int(tj))

    def finish(self, client=None) -> dict:
        """After the chunk stream: rebuild the overview chunks above this job's tiles (Dask tasks with
        ``client``, else here). Returns what was rebuilt, for the report."""
        from pointmill.workers.overviews import update_overviews
        from pointmill.workers.store import open_store

        store = open_store(self.spec.output)
        if not store.exists():
            return {"chunks": 0, "skipped": f"no mosaic at {store}"}
        L = self.layout
        rc = [(L.tj1 - tj, ti - L.ti0) for ti, tj in self.plan.tile_keys()]
        return update_overviews(store, rc, client=client)


def _area_bbox_and_tiles(spec: JobSpec, catalog: Catalog, grid: TileGrid, exclude=()):
    """(bbox in the mosaic CRS, the polygon in the mosaic CRS or None) of the job's area (:mod:`.area`)."""
    area = job_area(spec)
    if area is None:
        return catalog_extent(catalog, spec.crs, exclude), None
    area = area.in_crs(spec.crs)
    return area.bbox, area.geometry  # the plan keeps the tiles that meet a polygon (Plan.keep_meeting)


def affected_tiles(catalog: Catalog, layout: MosaicLayout, crs: str, buffer: float, since_scan: int
                   ) -> set[tuple[int, int]]:
    """Tiles whose buffered box meets the old or new footprint of a file changed after ``since_scan``.

    Changed means added, changed (size, mtime, header fingerprint), removed, quarantined or given
    another CRS by a scan after ``since_scan``. Old footprints come from the catalogue's file history,
    so the tiles a file no longer covers (it shrank, moved, or went away) are recomputed too.
    The tile rule is the planner's own (:func:`catalog.plan.tiles_meeting`).
    """
    from pointmill.catalog.plan import file_boxes_in, tiles_meeting

    footprints = catalog.footprints_since(since_scan)
    if not footprints:
        return set()
    return tiles_meeting(file_boxes_in(footprints, crs), layout, buffer)


def _existing_layout(spec: JobSpec, grid: TileGrid, layout: MosaicLayout | None, bbox) -> MosaicLayout | None:
    """Incremental and resumed jobs: the layout of the mosaic being updated (None when it does not exist yet).

    Both keep the mosaic's grid, its CRS and every processing option it was made with (or
    they would not equal a full rebuild): another value is refused, naming the fields. An
    incremental job without an explicit ``area`` keeps the mosaic's layout when the
    catalogue's extent moved since (data outside it is left out with a warning); a resumed
    job finishes the same job, so any other layout is refused. ``layout`` is None when the
    catalogue holds no usable file any more.
    """
    from pointmill.workers.writer import read_attrs

    from .modes import option_mismatches, output_state

    if output_state(spec.output) == "absent":
        return None
    what = "an incremental update" if spec.mode == "incremental" else "a resumed job"
    try:
        attrs = read_attrs(spec.output)
    except Exception as exc:
        raise SpecError([("output", f"mode = '{spec.mode}' writes into an existing mosaic, but {spec.output} cannot "
                                    f"be opened as one: {exc}")]) from None
    old = attrs.get("pointmill:layout")
    if not old:
        raise SpecError([("output", f"{spec.output} is not a pointmill mosaic (no pointmill:layout attribute)")])
    fresh = "run mode = 'replace' to rebuild it, or mode = 'full' into a new output"
    errors = []
    if float(old["tile"]) != spec.tile:
        errors.append(("tile", f"the mosaic {spec.output} has {old['tile']:g} m tiles; {what} "
                               f"keeps them (got {spec.tile:g})"))
    if float(old["cell"]) != spec.cell:
        errors.append(("cell", f"the mosaic {spec.output} has {old['cell']:g} m cells; {what} "
                               f"keeps them (got {spec.cell:g})"))
    made = attrs.get("pointmill:spec") or {}
    if "crs" in made and not _same_crs(made["crs"], spec.crs):
        errors.append(("crs", f"the mosaic {spec.output} is in {made['crs']}; {what} keeps its CRS "
                              f"(got {spec.crs})"))
    for key, was, now in option_mismatches(made, spec):
        errors.append((key, f"the mosaic {spec.output} was made with {key} = {was!r}; {what} "
                            f"must use the same (got {now!r}); {fresh}"))
    if "pointmill:buffer" in attrs and float(attrs["pointmill:buffer"]) != spec.effective_buffer():
        errors.append(("buffer", f"the mosaic {spec.output} was made with a {float(attrs['pointmill:buffer']):g} m "
                                 f"buffer; this job's is {spec.effective_buffer():g} m"))
    existing = MosaicLayout(grid, *(int(v) for v in old["tiles"]))
    if not errors and layout is not None and existing != layout:
        if spec.area is not None or spec.mode == "resume":
            field = "area" if spec.area is not None else "catalog"
            errors.append((field, f"the {'area' if spec.area is not None else 'catalogue now'} gives tiles "
                                  f"{[layout.ti0, layout.tj0, layout.ti1, layout.tj1]} but the mosaic {spec.output} "
                                  f"has tiles {list(old['tiles'])} ({list(existing.bounds)}); {what} keeps the "
                                  f"mosaic's layout: give its area, or {fresh}"))
        else:
            eb = existing.bounds
            if bbox[0] < eb[0] or bbox[1] < eb[1] or bbox[2] > eb[2] or bbox[3] > eb[3]:
                log.warning("the catalogue now extends to %s, beyond the mosaic %s (%s): an incremental update "
                            "keeps the mosaic's layout, so data outside it is left out; run mode = 'replace' to "
                            "grow it", [round(v, 3) for v in bbox], spec.output, list(eb))
    if errors:
        raise SpecError(errors)
    return existing


def _same_crs(a: str, b: str) -> bool:
    from pyproj import CRS

    try:
        return CRS.from_user_input(a).equals(CRS.from_user_input(b))
    except Exception:
        return a == b


def prepare_job(spec: JobSpec, *, create_output: bool = True, only_tiles: set[tuple[int, int]] | None = None,
                limits: Limits | None = None, check_files=None) -> PreparedJob:
    """Validate ``spec`` against its catalogue, its ``mode`` and ``limits`` (default: the library's,
    :data:`service.spec.LIBRARY_LIMITS`) and get everything ready to run.

    With ``create_output`` the mosaic is created (``mode = 'replace'``: deleted first, once
    everything else has been checked) and its record of done tiles opened; without, nothing
    is written (``pointmill plan``). ``check_files`` is called with the paths of the files the
    plan reads, before anything is written (the service refuses files outside its roots).
    """
    from pyproj import CRS

    from pointmill.catalog.transform import plan_transform
    from pointmill.workers.writer import create_mosaic, read_attrs

    from .modes import MosaicRecord, check_mode, replace_output, spec_hash

    limits = limits or LIBRARY_LIMITS
    spec.check_limits(limits)
    state = check_mode(spec) if create_output else None
    grid = TileGrid(spec.tile, spec.cell)
    try:
        catalog = Catalog(spec.catalog, readonly=True)
    except CatalogError as exc:
        raise SpecError([("catalog", str(exc))]) from None
    try:
        if spec.area is None and spec.mode != "incremental":
            from .preflight import check_data_extent

            # files far apart (a stray file in another CRS, or one tagged with a wrong CRS), a mostly
            # empty area: refused before any work, listing the groups and how to pick one
            check_data_extent(catalog, spec, grid)
        from pointmill.catalog.crs import misplaced_files

        # files whose footprint lies far outside the mosaic CRS's area of use are left out of the
        # extent and the plan, and reported (lost_files); those only a ballpark operation would bring
        # into the mosaic CRS are refused, naming them and their own CRS
        misplaced = misplaced_files(catalog, spec.crs)
        if misplaced:
            from .preflight import check_transforms

            far = [catalog.get(i) for i in sorted(misplaced)]
            far_wkt = CRS.from_user_input(spec.crs).to_wkt("WKT2_2019")
            check_transforms({src: plan_transform(src, far_wkt, grid_dir=spec.grid_dir, cell=spec.cell,
                                                  helmert=spec.helmert_for(src))
                              for src in {r.effective_crs for r in far}}, far, spec.crs)
        try:
            bbox, geom = _area_bbox_and_tiles(spec, catalog, grid, misplaced)
        except CatalogError:
            if spec.mode != "incremental" or spec.area is not None:
                raise
            bbox, geom = None, None  # every file is gone: the mosaic's own layout is updated (to NaN)
        if bbox is not None:
            errors = limits.check_extent(bbox, spec.tile, spec.cell, field="area" if spec.area is not None else "catalog")
            if errors:
                raise SpecError(errors)
        # a data extent (no explicit area) holds the points on its east and north edges too
        layout = MosaicLayout.covering(grid, bbox, closed=spec.area is None) if bbox is not None else None
        buffer = spec.effective_buffer()
        tiles = empty_tiles = None
        incremental = None
        existing = _existing_layout(spec, grid, layout, bbox) if spec.mode in ("incremental", "resume") else None
        if spec.mode == "incremental":
            # only the tiles around changed files, in the layout of the mosaic being updated; tiles
            # left without any file are planned as zero-file chunks, which write NaN over stale cells
            if existing is not None:
                layout = existing
            elif create_output or layout is None:
                raise SpecError([("mode", f"mode = 'incremental' updates an existing mosaic, and {spec.output} "
                                          f"does not exist; run the job with mode = 'full' first")])
            since = spec.changed_since if spec.changed_since is not None else _previous_scan(catalog)
            tiles = affected_tiles(catalog, layout, spec.crs, buffer, since)
            empty_tiles = tiles
            incremental = {"changed_since": since, "affected_tiles": len(tiles)}
        record = None
        if spec.mode == "resume" and existing is not None and create_output:
            # tiles recorded as done that no file feeds any more are planned too (written empty),
            # so that a resumed job equals a full one even after files were removed
            record = MosaicRecord.ensure(spec.output, [layout.ti0, layout.tj0, layout.ti1, layout.tj1],
                                         spec_hash(spec))
            empty_tiles = record.marked() or None
        if only_tiles is not None:
            tiles = only_tiles if tiles is None else tiles & only_tiles
        plan = plan_chunks(catalog, layout, spec.crs, buffer, only_tiles=tiles, empty_tiles=empty_tiles,
                           exclude=misplaced)
        if geom is not None:
            plan.keep_meeting(geom)
        # a stage that needs every point of its chunk at once (morphology) keeps its chunks whole
        from pointmill.workers.stages import splittable

        plan.configure_split(spec.chunk_points if splittable(spec.stages) else 0, split_quantum(spec))
        if plan.total == 0 and spec.mode in ("full", "replace", "resume"):
            raise SpecError([("area", f"the area {list(map(float, bbox))} holds no usable file of the catalogue "
                                      f"{spec.catalog}")])
        if check_files is not None:
            check_files([r.path for r in plan.records])
        points, where = plan.max_points()
        errors = limits.check_points(points, where)
        if errors:
            raise SpecError(errors)
        crs_wkt = CRS.from_user_input(spec.crs).to_wkt("WKT2_2019")
        # every source CRS's operation is chosen (and refused when a grid is missing) now
        transforms = {}
        warnings = []
        for rec in plan.records:
            src = rec.effective_crs
            if src in transforms:
                continue
            tp = plan_transform(src, crs_wkt, grid_dir=spec.grid_dir, cell=spec.cell,
                                helmert=spec.helmert_for(src))
            transforms[src] = tp
            warnings.extend(tp.warnings)
        from .preflight import check_transforms

        check_transforms(transforms, plan.records, spec.crs)  # no ballpark horizontal operation
        quarantined = [(r.path, r.reason) for r in catalog.files("quarantined")]
        lost_files = _lost_before_reading(catalog, spec, layout, buffer, misplaced, tiles)
        acquisition = _acquisition(catalog.acquisition([r.id for r in plan.records]), len(plan.records))
    finally:
        catalog.close()

    ctx = job_context(spec, layout, crs_wkt=crs_wkt, transforms=tuple(transforms.items()))
    mosaic_id = ""
    if create_output:
        if spec.mode == "replace" and state == "mosaic":
            replace_output(spec.output)
        elif (state == "absent" and "://" not in spec.output and Path(spec.output).is_dir()
              and not any(Path(spec.output).iterdir())):
            Path(spec.output).rmdir()  # an empty folder: the mosaic takes its place (a stub: create_mosaic)
        stored = [s for s in spec.stages if s.type in spec.products]
        grids = [g for s in stored for g in s.grids(layout)]
        extra_attrs = {k: v for s in stored for k, v in s.mosaic_attrs(layout).items()}
        mosaic_id = create_mosaic(spec.output, layout, crs_wkt, list(ctx.outputs),
                                  grids=grids, zarr_format=spec.zarr_format,
                                  attrs={"pointmill:spec": spec.model_dump(mode="json"), "pointmill:buffer": buffer,
                                         "pointmill:created": _now(), **extra_attrs})
        _store_acquisition(spec.output, acquisition, merge=spec.mode == "incremental")
        if record is None:
            record = MosaicRecord.ensure(spec.output, [layout.ti0, layout.tj0, layout.ti1, layout.tj1],
                                         spec_hash(spec))
    else:
        try:
            mosaic_id = str(read_attrs(spec.output).get("pointmill:mosaic_id", ""))
        except Exception:  # noqa: BLE001 - no mosaic yet (planning only)
            mosaic_id = ""
    ctx = replace(ctx, mosaic_id=mosaic_id)
    extras = {
        "layout": {"tiles": [layout.ti0, layout.tj0, layout.ti1, layout.tj1], "shape": list(layout.shape),
                   "bounds": list(layout.bounds)},
        "buffer": buffer,
        "mode": spec.mode,
        "transforms": _transforms_by_name(transforms),
        "warnings": warnings,
        "quarantined_files": quarantined,
        "max_points_per_chunk": {"estimate": round(points), "chunk": where},
    }
    splits = plan.splits()
    if len(splits) and splits.max() > 1:
        extras["sub_windows"] = {"chunks_split": int((splits > 1).sum()), "max_split": int(splits.max()),
                                 "chunk_points": spec.chunk_points}
    if incremental is not None:
        extras["incremental"] = incremental
    for w in warnings:
        log.warning(w)
    for f in lost_files:
        log.warning("%s: not used (%s): %s", f["path"], f["stage"], f["reason"])
    return PreparedJob(spec, ctx, layout, plan, extras, record=record, lost_files=lost_files)


def _lost_before_reading(catalog: Catalog, spec: JobSpec, layout, buffer: float, misplaced: dict,
                         tiles) -> list[dict]:
    """The files whose points this job cannot use although they belong to it: quarantined by the scan
    (exact duplicates excepted: their points come from the original) or misplaced (a CRS tag far
    from the mosaic CRS's area of use). A job without an ``area`` is the whole catalogue, so each
    counts; otherwise those whose footprint meets the job's tiles (``tiles``: an incremental job's).
    One entry per file: path, stage (``scan`` or ``plan``), the header's point count, the reason."""
    import math

    import numpy as np

    from pointmill.catalog.plan import file_boxes_in, tiles_meeting

    whole = spec.area is None and spec.mode != "incremental"
    cands = [(r, "scan", r.reason or "quarantined") for r in catalog.files("quarantined")
             if catalog.duplicate_of(r.id) is None and r.reason != "file holds no points"]
    cands += [(catalog.get(i), "plan", why) for i, why in sorted(misplaced.items())]
    out = []
    for r, stage, reason in cands:
        if layout is None:
            continue
        use = whole
        if not whole and r.effective_crs and all(math.isfinite(v) for v in r.bounds2d):
            try:
                box = file_boxes_in([r], spec.crs)[0]
            except Exception:  # noqa: BLE001 - a CRS PROJ cannot use: it cannot be placed in this job
                box = np.full(4, np.nan)
            met = tiles_meeting(box[None], layout, buffer) if np.isfinite(box).all() else set()
            use = bool(met & tiles) if tiles is not None else bool(met)
        if use:
            out.append({"path": r.path, "stage": stage, "points": int(r.point_count or 0), "reason": reason})
    return out


def _transforms_by_name(transforms: dict) -> dict:
    """The report's transformations, keyed by the source CRS's name (``EPSG:2154``, or its WKT name)."""
    from pyproj import CRS

    from pointmill.catalog.crs import crs_label

    out = {}
    for src, tp in transforms.items():
        try:
            name = crs_label(CRS.from_user_input(src))
        except Exception:  # noqa: BLE001 - a CRS PROJ reads but cannot name
            name = src[:80]
        if name in out:  # two WKTs with one name: keep both
            name = f"{name} ({len(out)})"
        out[name] = {"description": tp.description, "accuracy_m": tp.accuracy, "noop": tp.noop,
                     "vertical": tp.vertical, "pipeline": tp.pipeline, "warnings": list(tp.warnings)}
    return out


def split_quantum(spec: JobSpec) -> float:
    """The least length that every cell a stage of ``spec`` bins on divides (m): a sub-window's
    side is a whole multiple of it (:func:`workers.stages.split_quantum`)."""
    from pointmill.workers.stages import split_quantum as _quantum

    return _quantum(spec.stages, spec.cell)


def job_context(spec: JobSpec, layout: MosaicLayout, *, crs_wkt: str = "", transforms: tuple = (),
                mosaic_id: str = ""):
    """The worker's :class:`workers.pipeline.JobContext` of ``spec`` over ``layout``: its stages, in order."""
    from pointmill.workers.pipeline import JobContext

    return JobContext(output=spec.output, layout=layout, crs_wkt=crs_wkt, stages=tuple(spec.stages),
                      products=tuple(spec.products), buffer=spec.effective_buffer(), grid_dir=spec.grid_dir,
                      transforms=transforms, mosaic_id=mosaic_id)


def _now() -> str:
    import datetime as dt

    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def _acquisition(acq: dict, n_files: int) -> dict | None:
    """The acquisition period of a job's files (``pointmill:acquisition``), from their headers' dates."""
    import datetime as dt

    if not acq:
        return None
    start = min(a for a, _, _ in acq.values())
    end = max(b for _, b, _ in acq.values())
    iso = lambda t: dt.datetime.fromtimestamp(t, tz=dt.timezone.utc).isoformat(timespec="seconds")  # noqa: E731
    return {"start": iso(start), "end": iso(end), "source": ", ".join(sorted({s for _, _, s in acq.values()})),
            "files_dated": len(acq), "files": n_files}


def _store_acquisition(output: str, acq: dict | None, *, merge: bool) -> None:
    """Record the acquisition period in the mosaic; an incremental job widens the one it has."""
    from pointmill.workers.writer import consolidate, open_mosaic_group

    if acq is None:
        return
    g = open_mosaic_group(output, "r+")
    old = g.attrs.get("pointmill:acquisition")
    if merge and old:
        acq = {**acq, "start": min(old["start"], acq["start"]), "end": max(old["end"], acq["end"]),
               "source": ", ".join(sorted(set(old["source"].split(", ")) | set(acq["source"].split(", "))))}
    if old != acq:
        g.attrs["pointmill:acquisition"] = acq
        consolidate(output)


def _previous_scan(catalog: Catalog) -> int:
    scans = catalog.scans()
    if len(scans) < 2:
        return 0
    return scans[-2]["id"]


def run_serial(spec: JobSpec, *, only_tiles: set[tuple[int, int]] | None = None) -> list:
    """Run every chunk of ``spec`` in this process, one after the other (no Dask).

    For tests, debugging and tiny jobs; the results equal a distributed run's, since each
    chunk is independent.
    """
    from pointmill.workers.pipeline import run_chunk

    prepared = prepare_job(spec, only_tiles=only_tiles)
    results = [run_chunk(task, prepared.context) for task in prepared.tasks()]
    prepared.finish()
    return results
