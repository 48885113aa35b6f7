"""The noise stage once per point: a per-tile pre-pass with the noise stage's own small buffer.

A point's noise verdict depends only on the points within the noise stage's reach R (40 m by
default), so it is the same whichever window computes it, as long as that window holds its
reach. The chunk buffer, though, is the chain of every stage's reach (150 m by default), and
running the noise stage over it makes each 200 m chunk classify 6× its own points. Instead, one
*noise task* per tile (:func:`run_noise_tile`) reads the tile's scratch blocks, classifies the
points within R of the tile and records the verdicts of the tile's own points, keyed by (file id,
position in the file) — what the scratch store's ``.idx`` files give every point, in every window.
A chunk then looks its points up (:func:`apply_noise`) and runs the noise stage itself only for
the points no noise task covered (outside the job's tiles, read directly, a failed task), each
group of them with its own reach: the classes are those a single run gives.
"""
from __future__ import annotations

import os
import time
import uuid

import numpy as np

from .chunk import CLASS_NOISE

_FID_SHIFT = 40  # key = file id << 40 | position in the file (files of < 2^40 points)


def _keys(fid: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return (fid.astype(np.int64) << _FID_SHIFT) | pos.astype(np.int64)


def reach_margin(stage) -> float:
    """How far beyond a tile the noise task reads: the stage's reach, and 1 m for rounding."""
    return float(stage.neighbourhood()) + 1.0


def run_noise_tile(task, ctx, root: str, bins: dict | None = None, skip: dict | None = None) -> dict:
    """The noise verdicts of the points of ``task``'s tile (a :class:`catalog.plan.ChunkTask`) read
    from its scratch blocks. Never raises (a chunk computes what a failed task did not):
    ``{"ok": True, "tile", "file", "n", "noise", "seconds", "read_seconds"}`` or ``{"ok": False, ...}``."""
    from .reader import read_chunk

    t0 = time.perf_counter()
    try:
        stage = ctx.stage("noise")
        r = reach_margin(stage)
        tb = task.tile_bounds
        box = (tb[0] - r - 1.0, tb[1] - r - 1.0, tb[2] + r + 1.0, tb[3] + r + 1.0)  # and the exact test below
        chunk, st = read_chunk(task, ctx.crs_wkt, transforms=ctx.transforms, bins=bins, skip=skip,
                               positions=True, within=box)
        t_read = time.perf_counter() - t0
        fid, pos = st["positions"]
        x0, y0, x1, y1 = chunk.local_tile_bounds
        near = (chunk.x >= x0 - r) & (chunk.x <= x1 + r) & (chunk.y >= y0 - r) & (chunk.y <= y1 + r)
        sub = chunk.select(near)
        fid, pos = fid[near], pos[near]
        noise = _classify(sub, stage, need=(x0, y0, x1, y1))  # the verdicts of the tile's points only
        own = sub.in_tile() & (fid >= 0)
        keys = _keys(fid[own], pos[own])
        order = np.argsort(keys, kind="stable")
        fn = os.path.join(root, f"noise-{task.key}-{uuid.uuid4().hex[:8]}.npy")
        rec = np.empty(len(keys), [("key", "<i8"), ("noise", "u1")])
        rec["key"], rec["noise"] = keys[order], noise[own][order]
        np.save(fn, rec)
        return {"ok": True, "tile": task.key, "file": fn, "n": int(len(keys)), "noise": int(rec["noise"].sum()),
                "seconds": time.perf_counter() - t0, "read_seconds": t_read}
    except Exception as exc:  # noqa: BLE001 - the chunks then classify these points themselves
        return {"ok": False, "tile": task.key, "error": f"{type(exc).__name__}: {exc}",
                "seconds": time.perf_counter() - t0}


def _classify(chunk, stage, need=None) -> np.ndarray:
    """The noise mask of ``chunk``'s points; with ``need`` (a local box), of the points in it only."""
    from .noise import classify_noise

    if not len(chunk):
        return np.zeros(0, bool)
    return classify_noise(chunk.x, chunk.y, chunk.z, stage, origin=chunk.origin, need=need)


def apply_noise(chunk, positions, results, stage):
    """``chunk`` with class 7 on its noise points: the verdicts of the noise tasks ``results`` for the
    points they cover (``positions``: (file id, position) per point, from
    :func:`~workers.reader.read_chunk`), the noise stage run here for the others, group by group (the
    uncovered points of one tile of the grid, with every point of the chunk within the stage's reach
    of them). Returns (chunk, points covered by the tasks)."""
    from dataclasses import replace

    n = len(chunk)
    if n == 0:
        return chunk, 0
    fid, pos = positions
    found = np.zeros(n, bool)
    noise = np.zeros(n, bool)
    recs = []
    for res in results or ():
        if isinstance(res, dict) and res.get("ok") and res.get("n"):
            try:
                recs.append(np.load(res["file"]))
            except (OSError, ValueError):
                continue  # gone: these points are classified here
    if recs:
        _look_up(recs, fid, pos, found, noise)
    covered = int(found.sum())
    if covered < n:
        _classify_rest(chunk, stage, ~found, noise)
    cls = chunk.classification.copy()
    cls[noise] = CLASS_NOISE
    return replace(chunk, classification=cls), covered


def _look_up(recs, fid, pos, found, noise) -> None:
    """Set ``found`` and ``noise`` of the points (file id, position) that the tasks' records cover:
    per file, a dense verdict array over its positions (0 unknown, 1 clean, 2 noise), no search."""
    if not len(fid):
        return
    bounds = np.r_[0, np.nonzero(np.diff(fid))[0] + 1, len(fid)]  # the chunk's points come file by file
    mask = (np.int64(1) << _FID_SHIFT) - 1
    per_file: dict[int, list] = {}  # file id -> [(positions, noise)] of each record (sorted by key)
    for rec in recs:
        key = np.ascontiguousarray(rec["key"])
        f_of = key >> _FID_SHIFT
        cut = np.r_[0, np.nonzero(np.diff(f_of))[0] + 1, len(key)]
        for a, b in zip(cut[:-1], cut[1:]):
            per_file.setdefault(int(f_of[a]), []).append((key[a:b] & mask, rec["noise"][a:b]))
    for a, b in zip(bounds[:-1], bounds[1:]):
        f = int(fid[a])
        if f < 0:
            continue
        rows = slice(a, b)
        p = pos[rows]
        parts = per_file.get(f)
        if not parts:
            continue
        size = max(int(p.max()), max(int(q[-1]) for q, _ in parts)) + 1
        dense = np.zeros(size, np.uint8)
        for q, v in parts:
            dense[q] = 1 + v
        v = dense[p]
        found[rows] = v > 0
        noise[rows] = v == 2


def _classify_rest(chunk, stage, todo: np.ndarray, noise: np.ndarray) -> None:
    """The noise stage on the points ``todo``, per tile of the grid, each with its reach around it."""
    x0, y0, x1, y1 = chunk.local_tile_bounds
    t = x1 - x0
    r = reach_margin(stage)
    idx = np.nonzero(todo)[0]
    gi = np.floor((chunk.x[idx] - x0) / t).astype(np.int64)
    gj = np.floor((chunk.y[idx] - y0) / t).astype(np.int64)
    g = (gi - gi.min()) * (int(gj.max() - gj.min()) + 1) + (gj - gj.min())
    order = np.argsort(g, kind="stable")
    g, idx = g[order], idx[order]
    starts = np.r_[0, np.nonzero(np.diff(g))[0] + 1, len(g)]
    for a, b in zip(starts[:-1], starts[1:]):
        mine = idx[a:b]
        need = (chunk.x[mine].min(), chunk.y[mine].min(), chunk.x[mine].max(), chunk.y[mine].max())
        bx0, bx1 = need[0] - r, need[2] + r
        by0, by1 = need[1] - r, need[3] + r
        near = (chunk.x >= bx0) & (chunk.x <= bx1) & (chunk.y >= by0) & (chunk.y <= by1)
        where = np.nonzero(near)[0]
        verdict = _classify(chunk.select(near), stage, need=need)
        pick = np.zeros(len(chunk), bool)
        pick[mine] = True
        noise[mine] = verdict[pick[where]]
