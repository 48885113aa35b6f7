"""A dense chunk's memory: uneven sub-windows, raster stages block by block, nothing held that grows with the tile.

A chunk over ``chunk_points`` runs its point stages in sub-windows whose edges fall on the
split quantum (sides may differ by one quantum), and its raster stages (DSM, DTM, CHM) block
by block from the ground points spilled per block. Both must give the tile computed whole,
cell for cell; and the memory the chunk holds at its peak must not grow with its tile beyond
the tile's own output arrays.
"""
from __future__ import annotations

import tracemalloc
from dataclasses import replace

import numpy as np
import pytest
import zarr

from pointmill.catalog.db import Catalog
from pointmill.catalog.plan import split_for, tile_windows
from pointmill.catalog.scan import scan
from pointmill.service.job import prepare_job, run_serial, split_quantum
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles
from pointmill.workers import pipeline

# a job with a short buffer (71 m), so that small tiles can be split
SMALL = {"noise": {"enabled": False}, "dtm": {"max_gap": 10.0, "max_fill": 5.0}}


def test_uneven_sub_windows_fall_on_the_quantum_and_cover_the_tile():
    wins = tile_windows(2, 1, 500.0, 59.0, 3, 10.0)
    boxes = [w[2] for w in wins]
    xs = sorted({b[0] for b in boxes} | {b[2] for b in boxes})
    assert xs == [1000.0, 1160.0, 1330.0, 1500.0]  # edges on 10 m, sides 160, 170, 170
    assert all(w[1] == (b[0] - 59.0, b[1] - 59.0, b[2] + 59.0, b[3] + 59.0) for w, b in zip(wins, boxes))
    area = sum((b[2] - b[0]) * (b[3] - b[1]) for b in boxes)
    assert area == 500.0 * 500.0
    # a divisor keeps the even sides (and the very floats) of before
    assert tile_windows(2, 1, 500.0, 59.0, 5, 10.0) == tile_windows(2, 1, 500.0, 59.0, 5)
    # the dense bench's chunk (60.9 M points, 1250 m tile, 151 m buffer, 10 m quantum, 5 M a window):
    # 9 × 9 windows of at most 140 m (4.9 M points each), not 25 × 25 of 50 m (the divisors of 125 quanta)
    assert split_for(60.9e6, 1250.0, 151.0, 5e6, 10.0) == 9


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("dense")
    bounds = (499900.0, 5699900.0, 500300.0, 5700300.0)  # 400 m: tiles of 100 m and their 71 m buffer inside
    scene = make_scene(seed=5, bounds=bounds, kind="urban")
    pts = sample_points(scene, density=2.0, seed=5)
    write_tiles(scene, pts, root / "tiles", tile=100.0)
    db = root / "catalog.sqlite"
    with Catalog(db) as cat:
        scan(cat, [root / "tiles"])
    return root, db


def _spec(root, db, name, area, tile, cell=1.0, **kw):
    return JobSpec.parse({"catalog": str(db), "output": str(root / name), "crs": "EPSG:25832", "area": list(area),
                          "tile": tile, "cell": cell, "mode": "replace", **SMALL, **kw})


@pytest.mark.slow
def test_uneven_sub_windows_and_raster_blocks_equal_the_tile_whole(scene_dir, monkeypatch):
    root, db = scene_dir
    area = (500000.0, 5700000.0, 500200.0, 5700200.0)  # 2 × 2 tiles of 100 m
    whole = _spec(root, db, "whole.zarr", area, 100.0)
    run_serial(whole)
    split = _spec(root, db, "split.zarr", area, 100.0)
    p = prepare_job(split)
    q = split_quantum(split)
    assert q == 1.0 and p.context.buffer == 71.0
    # blocks of 20 cells: 5 × 5 raster blocks a tile (their buffer is the DTM's reach, 13 cells)
    monkeypatch.setattr(pipeline, "RASTER_BLOCK_CELLS", 46)
    rwin = pipeline._raster_window(p.context, (0.0, 0.0))
    assert rwin.b == 13 and pipeline.raster_block_cells(rwin.n, rwin.b) == 20
    results = []
    for t in p.tasks():
        t3 = replace(t, split=3, quantum=q)  # sides of 33, 33 and 34 m
        assert sorted({w[2][2] - w[2][0] for w in t3.windows()}) == [33.0, 34.0]
        results.append(pipeline.run_chunk(t3, p.context))
    assert all(r.status == "done" for r in results)
    g1, g2 = zarr.open_group(whole.output, mode="r"), zarr.open_group(split.output, mode="r")
    assert np.isfinite(g1["dtm"][:]).mean() > 0.9
    assert np.array_equal(g1["dsm"][:], g2["dsm"][:], equal_nan=True)  # highest point, holes filled: exact
    assert np.array_equal(g1["dtm_filled"][:], g2["dtm_filled"][:])
    for name in ("dtm", "chm"):
        a, b = g1[name][:], g2[name][:]
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        assert np.nanmax(np.abs(a - b)) <= 1e-3, name  # the seam tests' tolerance


def _inherent_bytes(ctx) -> int:
    """What a split chunk must hold for its tile whatever it does: the tile's output arrays and
    its highest returns over the raster stages' window."""
    out = sum(int(np.prod(a.chunk_per_tile)) * np.dtype(a.dtype).itemsize for a in ctx.outputs)
    rwin = pipeline._raster_window(ctx, (0.0, 0.0))
    return out + rwin.shape[0] * rwin.shape[1] * 8


def _traced_peak(spec, side: float) -> tuple[int, int, int]:
    """(peak traced bytes, inherent bytes, split) of the one chunk of ``spec``, in sub-windows of ``side`` m."""
    p = prepare_job(spec)
    (t,) = list(p.tasks())
    k = int(round(spec.tile / side))
    t = replace(t, split=k, quantum=split_quantum(spec))
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        pipeline.run_chunk(t, p.context)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    return peak, _inherent_bytes(p.context), k


@pytest.mark.slow
def test_a_split_chunks_peak_does_not_grow_with_its_tile(scene_dir, monkeypatch):
    """The same sub-windows (50 m) and the same density, in a tile of 100 m and one of 200 m (four
    times the points): the traced peak grows by the larger tile's output arrays, not by its points.
    Before the raster stages ran block by block, the tile's ground points, its TIN's inputs and its
    full-window rasters were held at once: the peak grew by 17 MB more than those arrays (20.7 MB to
    40.7 MB); now by 1.5 MB less (15.5 MB to 16.7 MB)."""
    root, db = scene_dir
    small = _spec(root, db, "m100.zarr", (500000.0, 5700000.0, 500100.0, 5700100.0), 100.0, cell=0.5)
    large = _spec(root, db, "m200.zarr", (500000.0, 5700000.0, 500200.0, 5700200.0), 200.0, cell=0.5)
    # raster blocks of 50 m (100 cells, and their buffer of 24), as the tiles are scaled down from 1 km
    monkeypatch.setattr(pipeline, "RASTER_BLOCK_CELLS", 148)
    _traced_peak(small, 50.0)  # once first: what the first chunk of a process allocates for good (caches)
    p1, i1, k1 = _traced_peak(small, 50.0)
    p2, i2, k2 = _traced_peak(large, 50.0)
    assert (k1, k2) == (2, 4)
    grew, inherent = p2 - p1, i2 - i1
    assert grew <= inherent + 1.5e6, (p1, p2, i1, i2)
