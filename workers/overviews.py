"""Overview levels of a mosaic: NaN-aware 2×2 reductions, and which overview chunks a set of tiles touches.

Level k of a grid has cells 2^k times the base cell and ``ceil(shape(k-1) / 2)`` cells per side;
its chunks have the base chunk's shape (one tile's cells), so overview chunk (R, C) of level k is
made from exactly chunks (2R..2R+1, 2C..2C+1) of level k-1 and covers base tiles
(R·2^k .. (R+1)·2^k - 1) in both directions. Levels stop at the first one that fits in one chunk.

Every reduction ignores cells without data: an overview cell has data when any of its children
has, so sparse data stays visible however far out one zooms (a plain mean or cubic filter over
NaN, or a mode that counts no-data as a class, would wipe it out):

======================  ====================================================================
``mean``                mean of the valid children (DTM, λp, λf, fractions, indices, zd, z0)
``max``                 largest valid child (DSM, CHM, building height, zh_max)
``mode``                most frequent valid class, ties to the larger class (flags and masks:
                        ``dtm_filled`` 1 = filled wins a tie, so invented terrain is never hidden)
``weighted_mean:W``     mean weighted by layer W of the same level (zh_mean by λp, the mean
                        vegetation height by the vegetation fraction); plain mean where ΣW = 0
``pooled_std:W:M``      the standard deviation of the union of the children's populations,
                        weights W, means M: sqrt(Σw(σ² + (μ - μ̄)²) / Σw)
======================  ====================================================================

The functions here are pure (arrays in, arrays out); :mod:`workers.writer` creates the level
arrays and :func:`build_chunk` / :func:`update_overviews` fill them.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["REDUCTIONS", "reduce2", "level_shapes", "chunks_above", "parse_reduction", "LevelPlan",
           "build_chunk", "update_overviews"]


def _blocks(a: np.ndarray, fill) -> np.ndarray:
    """(..., H, W) -> (..., ceil(H/2), ceil(W/2), 4), padding the odd edge with ``fill``."""
    h, w = a.shape[-2:]
    ph, pw = h % 2, w % 2
    if ph or pw:
        pad = [(0, 0)] * (a.ndim - 2) + [(0, ph), (0, pw)]
        a = np.pad(a, pad, constant_values=fill)
    H, W = a.shape[-2] // 2, a.shape[-1] // 2
    b = a.reshape(a.shape[:-2] + (H, 2, W, 2))
    b = np.moveaxis(b, -3, -2)  # (..., H, W, 2, 2)
    return b.reshape(b.shape[:-2] + (4,))


def _mean(a, nodata=None, **_):
    b = _blocks(np.asarray(a, np.float64), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(b, axis=-1)


def _max(a, nodata=None, **_):
    b = _blocks(np.asarray(a, np.float64), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmax(b, axis=-1)


def _mode(a, nodata=255, **_):
    """Most frequent valid value among the four children; ties to the larger value."""
    a = np.asarray(a)
    b = _blocks(a, nodata).astype(np.int64)
    valid = b != nodata
    best = np.full(b.shape[:-1], nodata, np.int64)
    best_n = np.zeros(b.shape[:-1], np.int64)
    for i in range(4):
        v = b[..., i]
        n = ((b == v[..., None]) & valid).sum(axis=-1)
        take = valid[..., i] & ((n > best_n) | ((n == best_n) & (v > best)))
        best = np.where(take, v, best)
        best_n = np.where(take, n, best_n)
    return best


def _weighted_mean(a, nodata=None, *, weights=None, **_):
    v = _blocks(np.asarray(a, np.float64), np.nan)
    w = _blocks(np.asarray(weights, np.float64), np.nan)
    ok = np.isfinite(v) & np.isfinite(w)
    sw = np.where(ok, w, 0.0).sum(axis=-1)
    swv = np.where(ok, w * np.where(ok, v, 0.0), 0.0).sum(axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        plain = np.nanmean(v, axis=-1)
        return np.where(sw > 0, swv / np.where(sw > 0, sw, 1.0), plain)


def _pooled_std(a, nodata=None, *, weights=None, means=None, **_):
    s = _blocks(np.asarray(a, np.float64), np.nan)
    w = _blocks(np.asarray(weights, np.float64), np.nan)
    m = _blocks(np.asarray(means, np.float64), np.nan)
    ok = np.isfinite(s) & np.isfinite(w) & np.isfinite(m)
    w0 = np.where(ok, w, 0.0)
    sw = w0.sum(axis=-1)
    mbar = np.where(sw > 0, (w0 * np.where(ok, m, 0.0)).sum(axis=-1) / np.where(sw > 0, sw, 1.0), 0.0)
    var = (w0 * (np.where(ok, s, 0.0) ** 2 + (np.where(ok, m, 0.0) - mbar[..., None]) ** 2)).sum(axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        plain = np.nanmean(s, axis=-1)
        return np.where(sw > 0, np.sqrt(var / np.where(sw > 0, sw, 1.0)), plain)


REDUCTIONS = {"mean": _mean, "max": _max, "mode": _mode, "weighted_mean": _weighted_mean,
              "pooled_std": _pooled_std}


def parse_reduction(text: str) -> tuple[str, list[str]]:
    """``"pooled_std:lambda_p:zh_mean"`` -> ("pooled_std", ["lambda_p", "zh_mean"])."""
    name, *deps = text.split(":")
    if name not in REDUCTIONS:
        raise ValueError(f"unknown overview reduction {text!r}; known: {sorted(REDUCTIONS)}")
    want = {"weighted_mean": 1, "pooled_std": 2}.get(name, 0)
    if len(deps) != want:
        raise ValueError(f"overview reduction {text!r} needs {want} layer name(s)")
    return name, deps


def reduce2(a: np.ndarray, reduction: str, *, nodata=None, deps: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """One 2×2 reduction of ``a`` (..., H, W) -> (..., ceil(H/2), ceil(W/2)); see the module docstring.

    ``deps`` holds the child-level arrays a reduction refers to (weights, means), same shape as ``a``.
    """
    name, names = parse_reduction(reduction)
    kw = {}
    if name == "weighted_mean":
        kw["weights"] = deps[names[0]]
    elif name == "pooled_std":
        kw["weights"], kw["means"] = deps[names[0]], deps[names[1]]
    return REDUCTIONS[name](a, nodata=nodata, **kw)


def level_shapes(shape: tuple[int, int], chunk: int) -> list[tuple[int, int]]:
    """Shapes of levels 0, 1, ...: halving (rounding up) until a level fits in one ``chunk`` × ``chunk`` chunk."""
    out = [tuple(int(v) for v in shape)]
    while out[-1][0] > chunk or out[-1][1] > chunk:
        h, w = out[-1]
        out.append((math.ceil(h / 2), math.ceil(w / 2)))
    return out


def chunks_above(tiles_rc, levels: int) -> list[set[tuple[int, int]]]:
    """Overview chunks (row, col) of levels 1..levels above base chunks ``tiles_rc`` (row, col from the north-west)."""
    cur = {(int(r), int(c)) for r, c in tiles_rc}
    out = []
    for _ in range(levels):
        cur = {(r // 2, c // 2) for r, c in cur}
        out.append(cur)
    return out


@dataclass(frozen=True)
class LevelPlan:
    """Which chunks of which grid's levels to rebuild, level by level (level 1 first)."""

    grid: str  # "base" or "morphology"
    chunks: tuple[frozenset, ...]  # chunks[k-1]: chunk (row, col) set of level k

    @property
    def total(self) -> int:
        return sum(len(c) for c in self.chunks)


def build_chunk(store, grid: str, level: int, row: int, col: int) -> int:
    """Rebuild chunk (row, col) of overview ``level`` of ``grid`` from level - 1, every layer; returns cells written.

    Reads at most 2×2 chunks of each layer of the level below and writes exactly one chunk of
    each layer of this level: two calls never write the same chunk unless they are for the
    same (grid, level, row, col), and rebuilding a chunk twice gives the same bytes.
    """
    from .writer import grid_arrays, level_path, open_mosaic_group

    g = open_mosaic_group(store, mode="r+")
    layers = grid_arrays(g, grid)
    src = _group_at(g, level_path(g, grid, level - 1))
    dst = _group_at(g, level_path(g, grid, level))
    written = 0
    cache: dict[str, np.ndarray] = {}

    def child(name):
        if name not in cache:
            a = src[name]
            n = a.chunks[-1]
            rs = slice(2 * row * n, min(2 * (row + 1) * n, a.shape[-2]))
            cs = slice(2 * col * n, min(2 * (col + 1) * n, a.shape[-1]))
            cache[name] = np.asarray(a[(slice(None),) * (a.ndim - 2) + (rs, cs)])
        return cache[name]

    for name, info in layers.items():
        out = dst[name]
        n = out.chunks[-1]
        r0, c0 = row * n, col * n
        if r0 >= out.shape[-2] or c0 >= out.shape[-1]:
            continue
        a = child(name)
        deps = {d: child(d) for d in parse_reduction(info["reduction"])[1]}
        red = reduce2(a, info["reduction"], nodata=info.get("nodata"), deps=deps)
        if np.dtype(out.dtype).kind == "f":
            red = red.astype(out.dtype)
        else:
            red = np.where(np.isnan(red), info.get("nodata", 0), red).astype(out.dtype) \
                if red.dtype.kind == "f" else red.astype(out.dtype)
        r1, c1 = r0 + red.shape[-2], c0 + red.shape[-1]
        out[(slice(None),) * (red.ndim - 2) + (slice(r0, r1), slice(c0, c1))] = red
        written += red.shape[-1] * red.shape[-2]
    return written


def _group_at(g, path: str):
    return g if not path else g[path]


def plan_updates(store, tiles_rc=None) -> list[LevelPlan]:
    """The overview chunks above base chunks ``tiles_rc`` (row, col; None: every chunk), for every grid."""
    from .writer import grid_info, open_mosaic_group

    g = open_mosaic_group(store, mode="r")
    plans = []
    for grid, info in grid_info(g).items():
        nlev = len(info["levels"]) - 1
        if nlev <= 0:
            continue
        if tiles_rc is None:
            h, w = info["levels"][0]["shape"]
            n = info["chunk"]
            rc = [(r, c) for r in range(math.ceil(h / n)) for c in range(math.ceil(w / n))]
        else:
            rc = tiles_rc  # a base tile is one chunk of every grid
        plans.append(LevelPlan(grid, tuple(frozenset(s) for s in chunks_above(rc, nlev))))
    return plans


def update_overviews(store, tiles_rc=None, *, client=None) -> dict:
    """Rebuild the overview chunks above base chunks ``tiles_rc`` (None: all), level by level.

    With a Dask ``client`` each overview chunk is one task; a level starts when the level below
    is written (its chunks are the inputs). Without one, runs here. Returns counts for the report.
    """
    import time

    import uuid

    t0 = time.perf_counter()
    token = uuid.uuid4().hex[:8]
    plans = plan_updates(store, tiles_rc)
    done = 0
    for plan in plans:
        for k, chunks in enumerate(plan.chunks, start=1):
            if client is None:
                for r, c in sorted(chunks):
                    build_chunk(store, plan.grid, k, r, c)
            else:
                from distributed import wait

                futs = [client.submit(build_chunk, store, plan.grid, k, r, c, pure=False,
                                      key=f"pointmill-overview-{plan.grid}-{k}-{r}-{c}-{token}")
                        for r, c in sorted(chunks)]
                wait(futs)
                for f in futs:
                    f.result()  # raises the first failure
            done += len(chunks)
    return {"chunks": done, "grids": {p.grid: [len(c) for c in p.chunks] for p in plans},
            "seconds": round(time.perf_counter() - t0, 3)}
