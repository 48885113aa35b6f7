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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointmill.catalog.grid import MosaicLayout
from pointmill.catalog.plan import ChunkTask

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

    @property
    def window(self) -> raster.RasterWindow:
        return raster.RasterWindow(self.layout.grid.tile, self.layout.grid.cell, self.buffer)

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


def process_points(chunk: PointChunk, ctx: JobContext) -> ChunkProducts:
    """Every stage between reading and writing, on an in-memory chunk (pure: no I/O).

    Each stage sees the points that can matter to the next: the noise stage all of them,
    the ground filter those within ``buffer − noise reach`` of the tile (further out the
    noise verdicts are not final), the DTM the ground points within its own reach of the
    cells it computes.
    """
    from dataclasses import replace

    from pointmill.workers.ground import classify_ground
    from pointmill.workers.noise import classify_noise

    t = {}
    win = replace(ctx.window, origin=tuple(chunk.origin))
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


def run_chunk(task: ChunkTask, ctx: JobContext) -> ChunkResult:
    """Read, process and write one chunk. Raises on failure (the runner retries)."""
    t0 = time.perf_counter()
    stage("read")
    chunk, stats = read_chunk(task, ctx.crs_wkt, transforms=ctx.transforms)
    t_read = time.perf_counter() - t0
    n_tile = int(chunk.in_tile().sum()) if len(chunk) else 0
    stage("read", points=int(stats["points_read"]), done=True)
    if len(chunk):
        prod = process_points(chunk, ctx)
        layers, timings = prod.layers, prod.timings
    else:
        layers, timings = _empty_layers(ctx), {}
    stage("write")
    tic = time.perf_counter()
    tiles = crop_tile(ctx, layers)
    _writer(ctx).write_tile(task.ti, task.tj, tiles)
    timings["write"] = time.perf_counter() - tic
    timings["read"] = t_read
    # empty: the tile holds no cell with data (a tile without points of its own may still hold
    # terrain filled from the buffer's ground points)
    has_data = n_tile > 0 or any(np.isfinite(tiles[k]).any() for k in ("dsm", "dtm", "chm") if k in tiles)
    return ChunkResult(
        key=task.key, points=n_tile, seconds=time.perf_counter() - t0,
        status="done" if has_data else "empty", timings=timings, points_read=stats["points_read"],
        warnings=_product_warnings(ctx, tiles, n_tile),
        worker=f"{socket.gethostname()}:{os.getpid()}", transforms=stats["transforms"],
        lost=stats.get("lost", []),
    )


def _product_warnings(ctx: JobContext, tiles: dict, n_tile: int) -> list[str]:
    """What a chunk with points in its tile could not make (the report's ``warnings``)."""
    if not n_tile or "dtm" not in tiles or not np.isnan(tiles["dtm"]).all():
        return []
    return [f"no ground point in the chunk (ground method {ctx.ground_method!r}): its DTM and CHM are empty"]


def _empty_layers(ctx: JobContext) -> dict[str, np.ndarray]:
    shape = ctx.window.shape
    layers = {p: np.full(shape, np.nan) for p in ("dsm", "dtm", "chm") if p in ctx.products}
    if "dtm" in ctx.products:
        layers[DTM_FILLED] = np.full(shape, 255, np.uint8)
    if "morphology" in ctx.products:
        from .morphology_stage import empty_morphology_layers

        layers.update(empty_morphology_layers(ctx))
    return layers
