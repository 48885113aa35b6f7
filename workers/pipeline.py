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
from pointmill.errors import UnreadableFileError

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
    window_tile: float | None = None  # side of the window processed, when a tile is split into sub-windows

    @property
    def window(self) -> raster.RasterWindow:
        return raster.RasterWindow(self.window_tile or self.layout.grid.tile, self.layout.grid.cell, self.buffer)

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


def _run_stages(chunk: PointChunk, layers: dict, ctx: JobContext, win, which, timings: dict):
    """Run the job's stages of indices ``which`` in order on ``chunk`` (``win``: its window, origin set),
    each given its (final, margin) (:func:`workers.stages.stage_windows`); their times add into ``timings``."""
    for i in which:
        stage = ctx.stages[i]
        final, margin = ctx.stage_windows[i]
        stage_event(stage.type)  # progress: the chunk enters this stage
        tic = time.perf_counter()
        chunk, layers = stage(chunk, layers, replace(win, final=final, margin=margin))
        _add(timings, stage.type, time.perf_counter() - tic)
    return chunk, layers


def process_points(chunk: PointChunk, ctx: JobContext, skip: tuple[str, ...] = ()) -> ChunkProducts:
    """Every stage between reading and writing, on an in-memory chunk (pure: no I/O).

    The stages run in the job's order, each given the chunk's window with how far beyond
    the tile its inputs are final and how far later stages need its results
    (:func:`workers.stages.stage_windows`): the ground filter sees the points within
    ``buffer − noise reach`` of the tile, the DTM covers the tile plus what morphology needs.
    The stages of types ``skip`` are left out (their work is already in ``chunk``).
    """
    t: dict[str, float] = {}
    win = replace(ctx.window, origin=tuple(chunk.origin))
    which = [i for i, s in enumerate(ctx.stages) if s.type not in skip]
    chunk, layers = _run_stages(chunk, {}, ctx, win, which, t)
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
        stage_event("read")
        if len(windows) == 1:
            # the noise tasks' verdicts (workers.noise_prepass), when the scratch store ran them
            pre = (bins or {}).get("noise") if ctx.stage("noise") is not None else None
            chunk, st = read_chunk(task, ctx.crs_wkt, transforms=ctx.transforms, bins=bins, skip=skip,
                                   positions=pre is not None)
            timings["read"] = time.perf_counter() - t0
            _merge_stats(stats, skipped, st)
            stage_event("read", points=int(stats["points_read"]), done=True)
            n_tile = int(chunk.in_tile().sum()) if len(chunk) else 0
            if len(chunk):
                done = ()
                if pre is not None:
                    chunk, done = _noise_from_prepass(chunk, st.pop("positions"), pre, ctx, task.key, timings)
                prod = process_points(chunk, ctx, skip=done)
                layers = prod.layers
                timings.update(prod.timings)
            else:
                layers = _empty_layers(ctx)
            del chunk
        else:
            bins, local = _bin_locally(task, ctx, dict(bins or {}), skip or {}, timings)
            tiles, n_tile = _split_layers(task, ctx, windows, bins, skip, timings, stats, skipped)
            layers = None
        stage_event("write")
        tic = time.perf_counter()
        if layers is not None:
            tiles = crop_tile(ctx, layers)
            del layers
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


def _noise_from_prepass(chunk, positions, results, ctx: JobContext, key: str, timings: dict):
    """The noise stage's classes from the noise tasks (and for the points they did not cover, run
    here): (chunk, the stage types done). This tile's own task's seconds count as its noise and read."""
    from .noise_prepass import apply_noise

    stage_event("noise")
    tic = time.perf_counter()
    chunk, _ = apply_noise(chunk, positions, results, ctx.stage("noise"))
    own = next((r for r in results if isinstance(r, dict) and r.get("tile") == key), None) or {}
    _add(timings, "noise", time.perf_counter() - tic + float(own.get("seconds", 0.0)) -
         float(own.get("read_seconds", 0.0)))
    _add(timings, "read", float(own.get("read_seconds", 0.0)))
    return chunk, ("noise",)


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
    """The tile's layers (cropped, in their dtypes) computed one sub-window at a time, equal to a whole-tile run.

    The tile's buffered box is partitioned among the sub-windows (each owns its part of the tile,
    and the border ones the adjacent part of the buffer); each reads its part plus the full
    buffer around it and runs the job's point stages (``split_mode`` "points": noise, ground), so
    the classes of the points it owns are those of a whole-tile run (every stage is seam-free).
    Its owned non-noise points then go into the tile's highest returns (exact in any order) and
    its owned ground points, thinned as the DTM stage thins them (per square of the global grid,
    so exactly as a whole run thins them), into scratch files, one per raster block. The raster
    stages ("rasters": DSM, DTM, CHM) then run block by block (:func:`_raster_blocks`), each block
    with the buffer their reach needs, and fill the tile's arrays. Memory: one sub-window's
    points, or one block's ground and rasters, plus the tile's highest returns and its outputs;
    nothing grows with the tile's point count.
    """
    import shutil
    import tempfile

    from .chunk import CLASS_GROUND, CLASS_NOISE

    ox, oy = task.tile_bounds[0], task.tile_bounds[1]
    modes = [s.split_mode for s in ctx.stages]
    point_stages = [i for i, m in enumerate(modes) if m == "points"]
    raster_stages = [i for i, m in enumerate(modes) if m == "rasters"]
    dtm = ctx.stage("dtm")
    thin = dtm.thin if dtm is not None else 0.0
    k = task.split
    rwin = _raster_window(ctx, (ox, oy))  # the tile and the raster stages' reach
    blocks = _GroundBlocks(rwin, raster_block_cells(rwin.n, rwin.b))
    high = np.full(rwin.shape[0] * rwin.shape[1], -np.inf)  # highest non-noise return per cell (-inf: none)
    n_tile = 0
    seen = False
    blocks.open(tempfile.mkdtemp(prefix=f"pointmill-{task.key}-ground-"))
    try:
        for key, bounds, tile_bounds, (a, c) in windows:
            tic = time.perf_counter()
            chunk, st = read_chunk(task, ctx.crs_wkt, transforms=ctx.transforms, bins=bins,
                                   window=(key, bounds, tile_bounds), skip=skip)
            _add(timings, "read", time.perf_counter() - tic)
            _merge_stats(stats, skipped, st)
            stage_event("read", points=int(stats["points_read"]))
            if not len(chunk):
                continue
            seen = True
            wctx = replace(ctx, window_tile=tile_bounds[2] - tile_bounds[0])
            n_tile += int(chunk.in_tile().sum())
            chunk, _ = _run_stages(chunk, {}, wctx, replace(wctx.window, origin=tuple(chunk.origin)), point_stages,
                                   timings)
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
            cls = chunk.classification
            if raster_stages:
                v = own & (cls != CLASS_NOISE)
                raster.highest_into(rwin, x[v], y[v], chunk.z[v], high)
            if dtm is not None:
                g = own & (cls == CLASS_GROUND)
                if thin > 0 and g.any():
                    tx, ty, tz = raster.thin_nearest_centre(x[g], y[g], chunk.z[g], thin * rwin.cell, rwin.origin)
                else:
                    tx, ty, tz = x[g], y[g], chunk.z[g]
                blocks.add(tx, ty, tz)
            _add(timings, "dsm", time.perf_counter() - tic)  # the highest returns, as in the DSM stage
            del chunk, x, y, cls
        stage_event("read", points=int(stats["points_read"]), done=True)
        if not seen:  # no point anywhere in the buffered box: as a whole-tile run, empty layers
            return crop_tile(ctx, _empty_layers(ctx)), 0
        blocks.close()
        high[high == -np.inf] = np.nan
        tiles = _raster_blocks(task, ctx, rwin, high.reshape(rwin.shape), blocks, raster_stages, timings)
    finally:
        blocks.close()
        shutil.rmtree(blocks.folder, ignore_errors=True)
    return tiles, n_tile


def _raster_window(ctx: JobContext, origin) -> raster.RasterWindow:
    """The tile's window for the raster stages of a split chunk: buffered by what they need of the
    highest returns and the ground around a cell (the most, over those stages, of their
    neighbourhood plus how far later stages need their results), in whole cells, at most the job's
    buffer."""
    cell = ctx.layout.grid.cell
    need = 0.0
    for s, (_, margin) in zip(ctx.stages, ctx.stage_windows):
        if s.split_mode == "rasters":
            need = max(need, s.neighbourhood(cell) + margin)
    b = min(int(np.ceil(need / cell - 1e-9)) + 1, int(round(ctx.buffer / cell)))
    return raster.RasterWindow(ctx.layout.grid.tile, cell, b * cell, origin=tuple(origin))


#: side (in cells, its buffer included) of the blocks a split chunk's raster stages run in, at most
#: (unless the buffer alone is wider): a block's ground TIN holds at most this many squared points
RASTER_BLOCK_CELLS = 1024


def raster_block_cells(n: int, b: int, limit: int | None = None) -> int:
    """The side (cells) of the square blocks that a tile of ``n`` cells is cut into for the raster
    stages of a split chunk (blocks buffered by ``b`` cells): the largest divisor of ``n`` whose
    buffered block is at most ``limit`` cells wide (at least ``b``, when the buffer alone is wider)."""
    target = max((limit or RASTER_BLOCK_CELLS) - 2 * b, b, 1)
    return max(d for d in range(1, n + 1) if n % d == 0 and d <= target)


class _GroundBlocks:
    """A split chunk's thinned ground points (local to the tile's corner), spilled to one scratch file
    per raster block: each point goes to every block whose buffered window holds it."""

    def __init__(self, rwin: raster.RasterWindow, side: int):
        self.rwin, self.side = rwin, side
        self.k = rwin.n // side  # blocks per tile side
        self.folder = None
        self._files: dict[tuple[int, int], object] = {}
        self.counts: dict[tuple[int, int], int] = {}

    def open(self, folder: str) -> None:
        self.folder = folder

    def box(self, i: int, j: int) -> tuple[float, float, float, float]:
        """Block (i, j)'s buffered window, local to the tile's corner (closed)."""
        s, b = self.side * self.rwin.cell, self.rwin.b * self.rwin.cell
        return (i * s - b, j * s - b, (i + 1) * s + b, (j + 1) * s + b)

    def add(self, x, y, z) -> None:
        if not len(x):
            return
        s, b = self.side * self.rwin.cell, self.rwin.b * self.rwin.cell
        i0 = max(int(np.floor((x.min() - b) / s)) - 1, 0)
        i1 = min(int(np.floor((x.max() + b) / s)) + 1, self.k - 1)
        j0 = max(int(np.floor((y.min() - b) / s)) - 1, 0)
        j1 = min(int(np.floor((y.max() + b) / s)) + 1, self.k - 1)
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                bx0, by0, bx1, by1 = self.box(i, j)
                m = (x >= bx0) & (x <= bx1) & (y >= by0) & (y <= by1)
                if not m.any():
                    continue
                f = self._files.get((i, j))
                if f is None:
                    f = self._files[(i, j)] = open(os.path.join(self.folder, f"g_{i}_{j}.f8"), "wb")
                f.write(np.column_stack([x[m], y[m], z[m]]).tobytes())
                self.counts[(i, j)] = self.counts.get((i, j), 0) + int(m.sum())

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()

    def points(self, i: int, j: int):
        """Block (i, j)'s ground points (x, y, z local to the tile's corner)."""
        n = self.counts.get((i, j), 0)
        if not n:
            return np.empty(0), np.empty(0), np.empty(0)
        a = np.fromfile(os.path.join(self.folder, f"g_{i}_{j}.f8"), np.float64).reshape(n, 3)
        return (np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1]), np.ascontiguousarray(a[:, 2]))


def _raster_blocks(task: ChunkTask, ctx: JobContext, rwin: raster.RasterWindow, high: np.ndarray,
                   blocks: _GroundBlocks, raster_stages, timings: dict) -> dict[str, np.ndarray]:
    """The raster stages of a split chunk, run block by block into the tile's arrays.

    Each block is a window of the global grid (its own tile of ``blocks.side`` cells, buffered as
    ``rwin``), given the highest returns and the ground points of its buffered window: since each
    raster stage's result at a cell depends only on those within its reach (which that buffer
    covers), the block's cells are those of a whole-tile run."""
    from .chunk import CLASS_GROUND
    from .stages.dsm import HIGHEST

    ox, oy = rwin.origin
    nb, bb, cell = blocks.side, rwin.b, rwin.cell
    s = nb * cell
    tiles = {a.name: _filled(a, a.chunk_per_tile) for a in ctx.outputs}
    for a in ctx.outputs:
        if a.grid != "base":
            raise ValueError(f"layer {a.name!r} is not on the base grid: its stage cannot run in sub-windows")
    for j in range(blocks.k):
        for i in range(blocks.k):
            bo = (ox + i * s, oy + j * s)
            bwin = raster.RasterWindow(s, cell, bb * cell, origin=bo)
            r = (blocks.k - 1 - j) * nb  # rwin's row (and column) of the block window's first cell
            hb = high[r:r + nb + 2 * bb, i * nb:i * nb + nb + 2 * bb].copy()
            gx, gy, gz = blocks.points(i, j)
            gx -= i * s  # local to the block's corner: exact (whole multiples of the cell)
            gy -= j * s
            n = len(gx)
            ground = PointChunk(gx, gy, gz, np.full(n, CLASS_GROUND, np.uint8), np.ones(n, np.uint8),
                                np.ones(n, np.uint8), bo, (bo[0] - bb * cell, bo[1] - bb * cell, bo[0] + s + bb * cell,
                                                           bo[1] + s + bb * cell), (bo[0], bo[1], bo[0] + s, bo[1] + s),
                                ctx.crs_wkt)
            _, layers = _run_stages(ground, {HIGHEST: hb}, ctx, bwin, raster_stages, timings)
            rs, cs = bwin.tile_slice
            for a in ctx.outputs:
                arr = layers.get(a.name)
                if arr is not None:
                    tiles[a.name][..., r:r + nb, i * nb:i * nb + nb] = arr[..., rs, cs].astype(a.dtype)
            del layers, ground, hb
    return tiles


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
    """What the stages' layers hold for a chunk without points: their fill, over the buffered
    window for base-grid layers, over the tile for the others."""
    shape = ctx.window.shape
    return {a.name: _filled(a, (a.chunk_per_tile[:-2] + shape) if a.grid == "base" else a.chunk_per_tile)
            for a in ctx.outputs}
