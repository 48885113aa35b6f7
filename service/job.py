"""Preparing a job: spec → layout, chunk plan, transform checks, empty mosaic, worker context.

Everything that can fail because of the spec or the catalogue fails here, before a
single chunk is submitted: an unknown CRS, a vertical shift whose geoid grid is missing,
an area holding no data.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterator

from pointmill.catalog.db import Catalog
from pointmill.catalog.errors import CatalogError
from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.catalog.plan import ChunkTask, Plan, catalog_extent, plan_chunks

from .spec import JobSpec, SpecError

log = logging.getLogger(__name__)


@dataclass
class PreparedJob:
    spec: JobSpec
    context: "object"  # workers.pipeline.JobContext
    layout: MosaicLayout
    plan: Plan
    report_extras: dict = field(default_factory=dict)

    @property
    def total(self) -> int:
        return self.plan.total

    def tasks(self) -> Iterator[ChunkTask]:
        return self.plan.tasks()


def _area_bbox_and_tiles(spec: JobSpec, catalog: Catalog, grid: TileGrid):
    if spec.area is None:
        return catalog_extent(catalog, spec.crs), None
    if isinstance(spec.area, list):
        return tuple(spec.area), None
    from shapely.geometry import box, shape

    geom = shape(spec.area)
    area_crs = spec.area.get("crs") if isinstance(spec.area.get("crs"), str) else None
    if area_crs:
        from pyproj import Transformer
        from shapely.ops import transform

        tr = Transformer.from_crs(area_crs, spec.crs, always_xy=True)
        geom = transform(tr.transform, geom)
    layout = MosaicLayout.covering(grid, geom.bounds)
    tiles = {(ti, tj) for ti, tj in layout.tiles() if box(*grid.tile_bounds(ti, tj)).intersects(geom)}
    return geom.bounds, tiles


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
    """Incremental jobs: the layout of the mosaic being updated (None when it does not exist yet).

    An incremental update keeps the mosaic's grid. Without an explicit ``area`` the catalogue's
    extent may have moved since the mosaic was made (files added or removed at its edges): the
    mosaic's own layout is kept, and data outside it is left out with a warning. An explicit
    ``area``, ``tile`` or ``cell`` that gives another grid is refused, naming the fields, and so
    are processing options other than those the mosaic was made with. ``layout`` is None when
    the catalogue holds no usable file any more.
    """
    from pathlib import Path

    if not Path(spec.output).exists():
        return None
    import zarr

    try:
        attrs = dict(zarr.open_group(spec.output, mode="r").attrs)
    except Exception as exc:
        raise SpecError([("output", f"mode = 'incremental' updates an existing mosaic, but {spec.output} cannot be "
                                    f"opened as one: {exc}")]) from None
    old = attrs.get("pointmill:layout")
    if not old:
        raise SpecError([("output", f"{spec.output} is not a pointmill mosaic (no pointmill:layout attribute)")])
    errors = []
    if float(old["tile"]) != spec.tile:
        errors.append(("tile", f"the mosaic {spec.output} has {old['tile']:g} m tiles; an incremental update "
                               f"keeps them (got {spec.tile:g})"))
    if float(old["cell"]) != spec.cell:
        errors.append(("cell", f"the mosaic {spec.output} has {old['cell']:g} m cells; an incremental update "
                               f"keeps them (got {spec.cell:g})"))
    # the processing options must be those the mosaic was made with, or it would not equal a full rebuild
    made = attrs.get("pointmill:spec") or {}
    now = spec.model_dump(mode="json")
    if "crs" in made and not _same_crs(made["crs"], spec.crs):
        errors.append(("crs", f"the mosaic {spec.output} is in {made['crs']}; an incremental update keeps its CRS "
                              f"(got {spec.crs})"))
    for key in ("products", "ground", "noise", "dsm", "dtm", "morphology", "grid_dir"):
        if key in made and made[key] != now.get(key):
            errors.append((key, f"the mosaic {spec.output} was made with {key} = {made[key]!r}; an incremental "
                                f"update must use the same (got {now.get(key)!r}); run mode = 'full' into a new output"))
    if "pointmill:buffer" in attrs and float(attrs["pointmill:buffer"]) != spec.effective_buffer():
        errors.append(("buffer", f"the mosaic {spec.output} was made with a {float(attrs['pointmill:buffer']):g} m "
                                 f"buffer; this job's is {spec.effective_buffer():g} m"))
    existing = MosaicLayout(grid, *(int(v) for v in old["tiles"]))
    if not errors and layout is not None and existing != layout:
        if spec.area is not None:
            errors.append(("area", f"the area gives tiles {[layout.ti0, layout.tj0, layout.ti1, layout.tj1]} but the "
                                   f"mosaic {spec.output} has tiles {list(old['tiles'])} ({list(existing.bounds)}); "
                                   f"an incremental update keeps the mosaic's layout: give its area, or run "
                                   f"mode = 'full' into a new output"))
        else:
            eb = existing.bounds
            if bbox[0] < eb[0] or bbox[1] < eb[1] or bbox[2] > eb[2] or bbox[3] > eb[3]:
                log.warning("the catalogue now extends to %s, beyond the mosaic %s (%s): an incremental update "
                            "keeps the mosaic's layout, so data outside it is left out; run mode = 'full' into a new "
                            "output to grow it", [round(v, 3) for v in bbox], spec.output, list(eb))
    if errors:
        raise SpecError(errors)
    return existing


def _same_crs(a: str, b: str) -> bool:
    from pyproj import CRS

    try:
        return CRS.from_user_input(a).equals(CRS.from_user_input(b))
    except Exception:
        return a == b


def prepare_job(spec: JobSpec, *, create_output: bool = True, only_tiles: set[tuple[int, int]] | None = None
                ) -> PreparedJob:
    """Validate ``spec`` against its catalogue and get everything ready to run."""
    from pyproj import CRS

    from pointmill.catalog.transform import plan_transform
    from pointmill.workers.pipeline import JobContext
    from pointmill.workers.writer import create_mosaic, mosaic_arrays

    grid = TileGrid(spec.tile, spec.cell)
    try:
        catalog = Catalog(spec.catalog, readonly=True)
    except CatalogError as exc:
        raise SpecError([("catalog", str(exc))]) from None
    try:
        try:
            bbox, tiles = _area_bbox_and_tiles(spec, catalog, grid)
        except CatalogError:
            if spec.mode != "incremental" or spec.area is not None:
                raise
            bbox, tiles = None, None  # every file is gone: the mosaic's own layout is updated (to NaN)
        # a data extent (no explicit area) holds the points on its east and north edges too
        layout = MosaicLayout.covering(grid, bbox, closed=spec.area is None) if bbox is not None else None
        buffer = spec.effective_buffer()
        empty_tiles = None
        incremental = None
        if spec.mode == "incremental":
            # only the tiles around changed files, in the layout of the mosaic being updated; tiles
            # left without any file are planned as zero-file chunks, which write NaN over stale cells
            existing = _existing_layout(spec, grid, layout, bbox)
            if existing is not None:
                layout = existing
            elif create_output or layout is None:
                raise SpecError([("mode", f"mode = 'incremental' updates an existing mosaic, and {spec.output} "
                                          f"does not exist; run the job with mode = 'full' first")])
            since = spec.changed_since if spec.changed_since is not None else _previous_scan(catalog)
            inc = affected_tiles(catalog, layout, spec.crs, buffer, since)
            tiles = inc if tiles is None else tiles & inc
            empty_tiles = tiles
            incremental = {"changed_since": since, "affected_tiles": len(tiles)}
        if only_tiles is not None:
            tiles = only_tiles if tiles is None else tiles & only_tiles
        plan = plan_chunks(catalog, layout, spec.crs, buffer, only_tiles=tiles, empty_tiles=empty_tiles)
        if plan.total == 0 and spec.mode == "full":
            raise SpecError([("area", f"the area {list(map(float, bbox))} holds no usable file of the catalogue "
                                      f"{spec.catalog}")])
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
        quarantined = [(r.path, r.reason) for r in catalog.files("quarantined")]
    finally:
        catalog.close()

    ground_params = spec.ground.params()
    ctx = JobContext(
        output=spec.output, layout=layout, crs_wkt=crs_wkt, products=tuple(spec.products), buffer=buffer,
        ground_method=spec.ground.method, ground_params=ground_params, noise_params=spec.noise_params(),
        dsm_fill_holes=spec.dsm.fill_holes, dtm_max_edge=spec.dtm.max_edge, dtm_fill=spec.dtm.fill,
        dtm_thin=spec.dtm.thin, dtm_max_gap=spec.dtm.max_gap, dtm_max_fill=spec.dtm.max_fill,
        morphology_params=spec.morphology_params() if "morphology" in spec.products else None,
        grid_dir=spec.grid_dir,
        helmert=tuple((src, h) for src in transforms if (h := spec.helmert_for(src)) is not None),
    )
    if create_output:
        extra_arrays, extra_coords, extra_attrs = [], {}, {}
        if "morphology" in spec.products:
            from pointmill.workers.morphology_stage import morphology_arrays

            extra_arrays, extra_coords, extra_attrs = morphology_arrays(layout, ctx.morphology_params)
        create_mosaic(spec.output, layout, crs_wkt, mosaic_arrays(layout, spec.products, extra_arrays),
                      extra_coords=extra_coords,
                      attrs={"pointmill:spec": spec.model_dump(mode="json"), "pointmill:buffer": buffer,
                             **extra_attrs})
    extras = {
        "layout": {"tiles": [layout.ti0, layout.tj0, layout.ti1, layout.tj1], "shape": list(layout.shape),
                   "bounds": list(layout.bounds)},
        "buffer": buffer,
        "transforms": {src[:80]: {"description": tp.description, "accuracy_m": tp.accuracy, "noop": tp.noop,
                                  "vertical": tp.vertical} for src, tp in transforms.items()},
        "warnings": warnings,
        "quarantined_files": quarantined,
    }
    if incremental is not None:
        extras["incremental"] = incremental
    for w in warnings:
        log.warning(w)
    return PreparedJob(spec, ctx, layout, plan, extras)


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
    return [run_chunk(task, prepared.context) for task in prepared.tasks()]
