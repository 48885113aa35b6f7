"""One chunk, end to end: read → noise → ground → rasterise (→ morphology) → write.

:func:`run_chunk` is the task every Dask worker runs. Its inputs are a
:class:`catalog.plan.ChunkTask` (the tile, its buffered box and the files that feed it)
and a :class:`JobContext` (everything about the job that a worker needs, validated and
picklable). It returns only after the tile has been written, so a chunk the runner sees
as done is a chunk whose cells are in the mosaic.
"""
from __future__ import annotations

import logging
import os
import socket
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from pointmill.catalog.grid import MosaicLayout
from pointmill.catalog.plan import ChunkTask
from pointmill.errors import UnreadableFileError

from . import raster
from .events import stage
from .chunk import CLASS_GROUND, CLASS_NOISE, PointChunk
from .reader import read_chunk
from .writer import DTM_FILLED, MosaicWriter

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class JobContext:
    """What a worker needs to process any chunk of one job. Picklable."""

    output: str
    layout: MosaicLayout
    crs_wkt: str
    products: tuple[str, ...]
    buffer: float
    ground_method: str
    ground_params: Any
    noise_params: Any
    dsm_fill_holes: int = 3
    dtm_max_edge: float | None = None
    dtm_fill: str = "nearest"
    dtm_thin: float = 0.0
    dtm_max_gap: float = 50.0
    dtm_max_fill: float = 10.0
    morphology_params: Any = None
    grid_dir: str | None = None
    # ((source CRS WKT, catalog.transform.TransformPlan), ...): the operation chosen for each source CRS
    # when the job was prepared (PROJ's choice as a pipeline string, or the user's Helmert); workers
    # apply exactly these and never plan one of their own
    transforms: tuple = ()
    mosaic_id: str = ""  # pointmill:mosaic_id of the mosaic this context writes (from create_mosaic)
    window_tile: float | None = None  # side of the window processed, when a tile is split into sub-windows

    @property
    def window(self) -> raster.RasterWindow:
        return raster.RasterWindow(self.window_tile or self.layout.grid.tile, self.layout.grid.cell, self.buffer)

    def dtm_margin(self) -> float:
        """Metres beyond the tile where the DTM is needed (the morphology stage's reach)."""
        if "morphology" in self.products:
            return self.morphology_params.neighbourhood(self.layout.grid.cell) + 3 * self.layout.grid.cell
        return 0.0


@dataclass
class ChunkResult:
    key: str
    points: int
    seconds: float
    status: str  # "done" | "empty"
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    skipped_files: list[tuple[str, str]] = field(default_factory=list)
    points_read: int = 0
    worker: str = ""
    transforms: dict[str, str] = field(default_factory=dict)
    lost: list[dict] = field(default_factory=list)  # files whose decoded points were partly left out (reader)


@dataclass
class ChunkProducts:
    """The buffered rasters and per-point classes of one processed chunk (before cropping)."""

    chunk: PointChunk
    layers: dict[str, np.ndarray]
    timings: dict[str, float]


def _near_tile(chunk: PointChunk, reach: float) -> np.ndarray:
    """Mask of the points within ``reach`` m of the tile (in x and in y)."""
    x0, y0, x1, y1 = chunk.local_tile_bounds
    return (chunk.x >= x0 - reach) & (chunk.x <= x1 + reach) & (chunk.y >= y0 - reach) & (chunk.y <= y1 + reach)


def classify_points(chunk: PointChunk, ctx: JobContext):
    """The noise and ground stages: (classes, valid (not noise), ground, timings) of every point.

    The noise stage sees all the points, the ground filter those within ``buffer − noise reach``
    of the tile (further out the noise verdicts are not final)."""
    from pointmill.workers.ground import classify_ground
    from pointmill.workers.noise import classify_noise

    t = {}
    tic = time.perf_counter()
    cls = chunk.classification.copy()
    noise_params = ctx.noise_params
    if len(chunk) and getattr(noise_params, "enabled", True):
        stage("noise")
        noise = classify_noise(chunk.x, chunk.y, chunk.z, noise_params, origin=chunk.origin)
        cls[noise] = CLASS_NOISE
    t["noise"] = time.perf_counter() - tic

    stage("ground")
    tic = time.perf_counter()
    valid = cls != CLASS_NOISE
    ground = np.zeros(len(chunk), bool)
    n_reach = noise_params.neighbourhood() if getattr(noise_params, "enabled", True) else 0.0
    usable = valid & _near_tile(chunk, ctx.buffer - n_reach) if ctx.buffer - n_reach > 0 else valid
    if usable.any():  # a rule on the chunk's point count would not be local
        g = classify_ground(chunk.x[usable], chunk.y[usable], chunk.z[usable], ctx.ground_method, ctx.ground_params,
                            classification=chunk.classification[usable], return_number=chunk.return_number[usable],
                            number_of_returns=chunk.number_of_returns[usable], origin=chunk.origin)
        ground[np.nonzero(usable)[0][g]] = True
    cls[ground] = CLASS_GROUND
    cls[valid & ~ground & (cls == CLASS_GROUND)] = 1  # a file's ground the filter rejected
    t["ground"] = time.perf_counter() - tic
    return cls, valid, ground, t


def process_points(chunk: PointChunk, ctx: JobContext) -> ChunkProducts:
    """Every stage between reading and writing, on an in-memory chunk (pure: no I/O).

    Each stage sees the points that can matter to the next (:func:`classify_points`), the DTM
    the ground points within its own reach of the cells it computes.
    """
    win = replace(ctx.window, origin=tuple(chunk.origin))
    cls, valid, ground, t = classify_points(chunk, ctx)

    layers: dict[str, np.ndarray] = {}
    tic = time.perf_counter()
    want_dsm = bool({"dsm", "chm", "morphology"} & set(ctx.products))
    want_dtm = bool({"dtm", "chm", "morphology"} & set(ctx.products))
    top = None
    if want_dsm or want_dtm:
        top = raster.highest(win, chunk.x[valid], chunk.y[valid], chunk.z[valid])
    if want_dsm:
        stage("dsm")
        layers["dsm"] = raster.fill_small_holes(top, ctx.dsm_fill_holes)
    t["dsm"] = time.perf_counter() - tic
    tic = time.perf_counter()
    if want_dtm:
        stage("dtm")
        # only the tile is interpolated, unless the morphology stage needs heights above
        # ground across the buffer; cells with returns are filled as far as max_gap
        d = raster.dtm(win, chunk.x[ground], chunk.y[ground], chunk.z[ground], max_gap=ctx.dtm_max_gap,
                       max_edge=ctx.dtm_max_edge, max_fill=ctx.dtm_max_fill, fill=ctx.dtm_fill,
                       margin=ctx.dtm_margin(), thin=ctx.dtm_thin, data=np.isfinite(top))
        layers["dtm"] = d.z
        layers[DTM_FILLED] = d.flag
    t["dtm"] = time.perf_counter() - tic
    if want_dsm and want_dtm:
        layers["chm"] = raster.chm(layers["dsm"], layers["dtm"])
    out = PointChunk(chunk.x, chunk.y, chunk.z, cls, chunk.return_number, chunk.number_of_returns,
                     chunk.origin, chunk.bounds, chunk.tile_bounds, chunk.crs_wkt, chunk.extra)
    if "morphology" in ctx.products:
        stage("morphology")
        tic = time.perf_counter()
        from .morphology_stage import morphology_layers

        layers.update(morphology_layers(out, layers, ctx))
        t["morphology"] = time.perf_counter() - tic
    return ChunkProducts(out, layers, t)


_UINT8_LAYERS = {DTM_FILLED, "building_mask", "vegetation_mask"}
_MORPH_BASE = {"building_height", "building_mask", "vegetation_mask"}


def crop_tile(ctx: JobContext, layers: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The tile proper of each buffered base-grid layer the mosaic stores, in its dtype."""
    rs, cs = ctx.window.tile_slice
    wanted = set(ctx.products)
    if "dtm" in wanted:
        wanted.add(DTM_FILLED)
    if "morphology" in wanted:
        wanted |= _MORPH_BASE
    out = {}
    for name, arr in layers.items():
        if name.startswith("morph:"):
            if "morphology" in wanted:
                out[name[len("morph:"):]] = arr  # already on the tile's morphology grid
            continue
        if name not in wanted:
            continue
        tile = arr[..., rs, cs]
        out[name] = tile.astype(np.uint8 if name in _UINT8_LAYERS else np.float32)
    return out


_writers: dict[tuple, MosaicWriter] = {}  # per process: (output, mosaic id, layout) -> writer
_MAX_WRITERS = 8


def _writer(ctx: JobContext) -> MosaicWriter:
    """This process's writer for ``ctx``'s mosaic. Keyed by the mosaic's id and layout too, so that a
    long-lived worker never writes through a writer opened on an earlier mosaic at the same path."""
    key = (ctx.output, ctx.mosaic_id, ctx.layout)
    w = _writers.get(key)
    if w is None:
        if len(_writers) >= _MAX_WRITERS:
            _writers.pop(next(iter(_writers)))
        w = _writers[key] = MosaicWriter(ctx.output, ctx.layout, ctx.mosaic_id or None)
    return w


def run_chunk(task: ChunkTask, ctx: JobContext, bins: dict | None = None, skip: dict | None = None) -> ChunkResult:
    """Read, process and write one chunk. Raises on failure (the runner retries).

    ``bins`` (file id → what the scratch store's bin task returned) and ``skip`` ({path: reason}
    of files known to be unreadable) are passed on to :func:`~workers.reader.read_chunk`. A file
    that cannot be read is left out (listed in ``skipped_files``, with a warning) rather than
    failing the tile. A chunk with ``split`` > 1 is processed in sub-windows (:func:`_split_layers`)
    and written once.
    """
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    skipped: dict[str, str] = {}
    stats = {"points_read": 0, "transforms": {}, "lost": []}
    windows = task.windows()
    local = None
    try:
        stage("read")
        if len(windows) == 1:
            chunk, st = read_chunk(task, ctx.crs_wkt, transforms=ctx.transforms, bins=bins, skip=skip)
            timings["read"] = time.perf_counter() - t0
            _merge_stats(stats, skipped, st)
            stage("read", points=int(stats["points_read"]), done=True)
            n_tile = int(chunk.in_tile().sum()) if len(chunk) else 0
            if len(chunk):
                prod = process_points(chunk, ctx)
                layers = prod.layers
                timings.update(prod.timings)
            else:
                layers = _empty_layers(ctx)
            del chunk
        else:
            bins, local = _bin_locally(task, ctx, dict(bins or {}), skip or {}, timings)
            layers, n_tile = _split_layers(task, ctx, windows, bins, skip, timings, stats, skipped)
        stage("write")
        tic = time.perf_counter()
        tiles = crop_tile(ctx, layers)
        _writer(ctx).write_tile(task.ti, task.tj, tiles)
        timings["write"] = time.perf_counter() - tic
    finally:
        if local is not None:
            import shutil

            shutil.rmtree(local, ignore_errors=True)
    _drop_blocks(bins, windows, local)
    warnings = [f"{path} could not be read and was left out of this tile: {reason}" for path, reason in skipped.items()]
    # empty: the tile holds no cell with data (a tile without points of its own may still hold
    # terrain filled from the buffer's ground points)
    has_data = n_tile > 0 or any(np.isfinite(tiles[k]).any() for k in ("dsm", "dtm", "chm") if k in tiles)
    return ChunkResult(
        key=task.key, points=n_tile, seconds=time.perf_counter() - t0,
        status="done" if has_data else "empty", timings=timings, points_read=stats["points_read"],
        warnings=warnings + _product_warnings(ctx, tiles, n_tile),
        worker=f"{socket.gethostname()}:{os.getpid()}", transforms=stats["transforms"],
        skipped_files=list(skipped.items()), lost=_unique_lost(stats["lost"]),
    )


def _product_warnings(ctx: JobContext, tiles: dict, n_tile: int) -> list[str]:
    """What a chunk with points in its tile could not make (the report's ``warnings``)."""
    if not n_tile or "dtm" not in tiles or not np.isnan(tiles["dtm"]).all():
        return []
    return [f"no ground point in the chunk (ground method {ctx.ground_method!r}): its DTM and CHM are empty"]


def _unique_lost(entries: list[dict]) -> list[dict]:
    """One entry per (file, kind): a file read by several sub-windows reports its counts once."""
    out: dict = {}
    for e in entries:
        out.setdefault((e.get("path"), e.get("kind")), e)
    return list(out.values())


def _merge_stats(stats: dict, skipped: dict, st: dict) -> None:
    stats["points_read"] += st["points_read"] + st.get("from_scratch", 0)
    stats["transforms"].update(st["transforms"])
    stats["lost"].extend(st.get("lost", []))
    for path, reason in st["skipped"]:
        skipped.setdefault(path, reason)


def _split_layers(task: ChunkTask, ctx: JobContext, windows, bins, skip, timings: dict, stats: dict,
                  skipped: dict) -> tuple[dict[str, np.ndarray], int]:
    """The buffered layers of a tile computed one sub-window at a time, equal to a whole-tile run.

    The tile's buffered box is partitioned among the sub-windows (each owns its part of the tile,
    and the border ones the adjacent part of the buffer); each reads its part plus the full
    buffer around it, so the noise and ground classes of the points it owns are those of a
    whole-tile run (every stage is seam-free). Its owned points then go into the tile's highest
    returns (exact in any order) and its owned ground points, thinned (per square of the global
    grid, so exactly as a whole run thins them), into the TIN of the whole tile, built once at the
    end. Memory: one sub-window's points, the tile's rasters and the thinned ground.
    """
    ox, oy = task.tile_bounds[0], task.tile_bounds[1]
    win = replace(ctx.window, origin=(ox, oy))  # the whole tile's window
    want_dsm = bool({"dsm", "chm"} & set(ctx.products))
    want_dtm = bool({"dtm", "chm"} & set(ctx.products))
    k = task.split
    high = np.full(win.shape, np.nan)
    gx, gy, gz = [], [], []
    n_tile = 0
    seen = False
    for key, bounds, tile_bounds, (a, c) in windows:
        tic = time.perf_counter()
        chunk, st = read_chunk(task, ctx.crs_wkt, transforms=ctx.transforms, bins=bins,
                               window=(key, bounds, tile_bounds), skip=skip)
        _add(timings, "read", time.perf_counter() - tic)
        _merge_stats(stats, skipped, st)
        stage("read", points=int(stats["points_read"]))
        if not len(chunk):
            continue
        seen = True
        wctx = replace(ctx, window_tile=tile_bounds[2] - tile_bounds[0])
        n_tile += int(chunk.in_tile().sum())
        cls, valid, ground, t = classify_points(chunk, wctx)
        for name, v in t.items():
            _add(timings, name, v)
        stage("dsm")
        tic = time.perf_counter()
        dx, dy = tile_bounds[0] - ox, tile_bounds[1] - oy  # exact: both are whole multiples of the cells
        x, y = chunk.x + dx, chunk.y + dy  # local to the tile's corner, as a whole-tile read gives them
        own = np.ones(len(chunk), bool)
        if a > 0:
            own &= x >= dx
        if a < k - 1:
            own &= x < tile_bounds[2] - ox
        if c > 0:
            own &= y >= dy
        if c < k - 1:
            own &= y < tile_bounds[3] - oy
        if want_dsm or want_dtm:
            v = own & valid
            high = np.fmax(high, raster.highest(win, x[v], y[v], chunk.z[v]))
        if want_dtm:
            g = own & ground
            if ctx.dtm_thin > 0 and g.any():
                tx, ty, tz = raster.thin_nearest_centre(x[g], y[g], chunk.z[g], ctx.dtm_thin * win.cell, win.origin)
            else:
                tx, ty, tz = x[g], y[g], chunk.z[g]
            gx.append(tx)
            gy.append(ty)
            gz.append(tz)
        _add(timings, "dsm", time.perf_counter() - tic)
        del chunk, x, y, cls, valid, ground
    stage("read", points=int(stats["points_read"]), done=True)
    if not seen:  # no point anywhere in the buffered box: as a whole-tile run, empty layers
        return _empty_layers(ctx), 0
    layers: dict[str, np.ndarray] = {}
    tic = time.perf_counter()
    if want_dsm:
        layers["dsm"] = raster.fill_small_holes(high, ctx.dsm_fill_holes)
    _add(timings, "dsm", time.perf_counter() - tic)
    tic = time.perf_counter()
    if want_dtm:
        stage("dtm")
        cat = [np.concatenate(v) if v else np.empty(0) for v in (gx, gy, gz)]
        d = raster.dtm(win, *cat, max_gap=ctx.dtm_max_gap, max_edge=ctx.dtm_max_edge, max_fill=ctx.dtm_max_fill,
                       fill=ctx.dtm_fill, margin=ctx.dtm_margin(), thin=ctx.dtm_thin, data=np.isfinite(high))
        layers["dtm"] = d.z
        layers[DTM_FILLED] = d.flag
    _add(timings, "dtm", time.perf_counter() - tic)
    if want_dsm and want_dtm:
        layers["chm"] = raster.chm(layers["dsm"], layers["dtm"])
    return layers, n_tile


def _add(d: dict, k: str, v: float) -> None:
    d[k] = d.get(k, 0.0) + v


def _bin_locally(task: ChunkTask, ctx: JobContext, bins: dict, skip: dict, timings: dict):
    """A split chunk's files that no bin task has binned, decoded once into a private scratch folder
    (rather than once per sub-window): (bins including them, that folder)."""
    import tempfile

    from .scratch import BinTask, bin_file

    todo = [f for f in task.files if f.id not in bins and f.path not in skip and not f.is_copc]
    if not todo:
        return bins, None
    tic = time.perf_counter()
    root = tempfile.mkdtemp(prefix=f"pointmill-{task.key}-")
    wins = tuple((k, b) for k, b, _, _ in task.windows())
    for ref in todo:
        try:
            bins[ref.id] = bin_file(BinTask(ref, wins, root), ctx.crs_wkt, ctx.transforms)
        except UnreadableFileError as exc:
            bins[ref.id] = {"ok": False, "path": ref.path, "error": str(exc)}
    _add(timings, "read", time.perf_counter() - tic)
    return bins, root


def _drop_blocks(bins, windows, local) -> None:
    """This chunk's blocks in the job's scratch store, once its tile is written (nobody else reads them)."""
    if not bins:
        return
    from .scratch import drop_block

    for res in bins.values():
        if isinstance(res, dict) and res.get("ok") and (local is None or not str(res.get("dir", "")).startswith(local)):
            for key, *_ in windows:
                drop_block(res, key)


def _empty_layers(ctx: JobContext) -> dict[str, np.ndarray]:
    shape = ctx.window.shape
    layers = {p: np.full(shape, np.nan) for p in ("dsm", "dtm", "chm") if p in ctx.products}
    if "dtm" in ctx.products:
        layers[DTM_FILLED] = np.full(shape, 255, np.uint8)
    if "morphology" in ctx.products:
        from .morphology_stage import empty_morphology_layers

        layers.update(empty_morphology_layers(ctx))
    return layers
