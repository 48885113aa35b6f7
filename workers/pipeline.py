"""One chunk, end to end: read → the job's stages, in order (:mod:`workers.stages`) → write.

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
from functools import cached_property

import numpy as np

from pointmill.catalog.grid import MosaicLayout
from pointmill.catalog.plan import ChunkTask

from . import raster
from .chunk import PointChunk
from .events import stage as stage_event
from .reader import read_chunk
from .stages import Layer, Stage, stage_windows
from .writer import MosaicWriter

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class JobContext:
    """What a worker needs to process any chunk of one job. Picklable.

    ``stages`` run in order (:class:`workers.stages.Stage`); the layers of the stage types in
    ``products`` are written into the mosaic.
    """

    output: str
    layout: MosaicLayout
    crs_wkt: str
    stages: tuple[Stage, ...]
    products: tuple[str, ...]
    buffer: float
    grid_dir: str | None = None
    # ((source CRS WKT, catalog.transform.TransformPlan), ...): the operation chosen for each source CRS
    # when the job was prepared (PROJ's choice as a pipeline string, or the user's Helmert); workers
    # apply exactly these and never plan one of their own
    transforms: tuple = ()
    mosaic_id: str = ""  # pointmill:mosaic_id of the mosaic this context writes (from create_mosaic)

    @property
    def window(self) -> raster.RasterWindow:
        return raster.RasterWindow(self.layout.grid.tile, self.layout.grid.cell, self.buffer)

    @cached_property
    def stage_windows(self) -> tuple[tuple[float, float], ...]:
        """Per stage, (final, margin): see :func:`workers.stages.stage_windows`."""
        return tuple(stage_windows(self.stages, self.layout.grid.cell, self.buffer))

    @cached_property
    def outputs(self) -> tuple[Layer, ...]:
        """The layers the mosaic stores: those of the stages in ``products``, in stage order."""
        return tuple(a for s in self.stages if s.type in self.products for a in s.outputs(self.layout))

    def stage(self, type_: str) -> Stage | None:
        """This job's stage of ``type_``, or None."""
        return next((s for s in self.stages if s.type == type_), None)

    @property
    def ground_method(self) -> str | None:
        g = self.stage("ground")
        return g.method if g is not None else None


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


def process_points(chunk: PointChunk, ctx: JobContext) -> ChunkProducts:
    """Every stage between reading and writing, on an in-memory chunk (pure: no I/O).

    The stages run in the job's order, each given the chunk's window with how far beyond
    the tile its inputs are final and how far later stages need its results
    (:func:`workers.stages.stage_windows`): the ground filter sees the points within
    ``buffer − noise reach`` of the tile, the DTM covers the tile plus what morphology needs.
    """
    t = {}
    win = replace(ctx.window, origin=tuple(chunk.origin))
    layers: dict[str, np.ndarray] = {}
    for stage, (final, margin) in zip(ctx.stages, ctx.stage_windows):
        stage_event(stage.type)  # progress: the chunk enters this stage
        tic = time.perf_counter()
        chunk, layers = stage(chunk, layers, replace(win, final=final, margin=margin))
        t[stage.type] = time.perf_counter() - tic
    return ChunkProducts(chunk, layers, t)


def crop_tile(ctx: JobContext, layers: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The tile proper of each layer the mosaic stores, in its dtype (a layer a stage did not make: its fill)."""
    rs, cs = ctx.window.tile_slice
    out = {}
    for a in ctx.outputs:
        arr = layers.get(a.name)
        if arr is None:
            out[a.name] = _filled(a, a.chunk_per_tile)
        elif a.grid == "base":
            out[a.name] = arr[..., rs, cs].astype(a.dtype)
        else:  # already the tile's cells of its own grid
            out[a.name] = arr.astype(a.dtype, copy=False)
    return out


def _filled(a: Layer, shape) -> np.ndarray:
    return np.full(shape, a.fill, np.dtype(a.dtype))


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
    stage_event("read")
    chunk, stats = read_chunk(task, ctx.crs_wkt, transforms=ctx.transforms)
    t_read = time.perf_counter() - t0
    n_tile = int(chunk.in_tile().sum()) if len(chunk) else 0
    stage_event("read", points=int(stats["points_read"]), done=True)
    if len(chunk):
        prod = process_points(chunk, ctx)
        layers, timings = prod.layers, prod.timings
    else:
        layers, timings = _empty_layers(ctx), {}
    stage_event("write")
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
    """What the stages' layers hold for a chunk without points: their fill, over the buffered
    window for base-grid layers, over the tile for the others."""
    shape = ctx.window.shape
    return {a.name: _filled(a, (a.chunk_per_tile[:-2] + shape) if a.grid == "base" else a.chunk_per_tile)
            for a in ctx.outputs}
