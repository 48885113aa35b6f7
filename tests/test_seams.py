"""Seam-free by construction: random tilings and ragged data edges give identical mosaics.

Every chunk is processed by the pipeline's own ``process_points`` on the points of its
buffered box (local coordinates, as the reader makes them), and the tiles are put back on
the global cell grid; two tilings must agree on every common cell (1e-6 m, flags exactly,
the same NaN cells). The data is a synthetic scene with a random polygon cut out of it, so
that the data's edges are ragged and nothing lines up with any tile.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.service.job import job_context
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points
from pointmill.workers.chunk import PointChunk
from pointmill.workers.pipeline import JobContext, crop_tile, process_points

ORIGIN = (500000.0, 5700000.0)
SIZE = 120.0
# stage options with short reaches, so that a chunk is small and the test fast; every rule
# that makes a stage chunk-dependent is still exercised (windows, ranks, TIN coverage)
COMPACT = {
    "noise": {"sor_cell": 5.0, "sor_window_cells": 1, "sor_max_distance": 4.0, "low_radius": 2.0, "low_passes": 2},
    "ground": {"method": "smrf", "window": 6.0},
    "dtm": {"max_gap": 10.0, "max_fill": 4.0},
}


def _polygon(rng, cx, cy, r, n=9):
    a = np.sort(rng.uniform(0, 2 * np.pi, n))
    rr = r * rng.uniform(0.55, 1.0, n)
    return np.column_stack([cx + rr * np.cos(a), cy + rr * np.sin(a)])


def _inside(poly, x, y):
    from matplotlib.path import Path

    return Path(poly).contains_points(np.column_stack([x, y]))


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(5)
    b = (ORIGIN[0], ORIGIN[1], ORIGIN[0] + SIZE, ORIGIN[1] + SIZE)
    pts = sample_points(make_scene(3, b, kind="urban"), density=4.0, outlier_fraction=0.01)
    # a ragged data edge, and a hole (a lake with no returns) inside
    poly = _polygon(rng, ORIGIN[0] + 60.0, ORIGIN[1] + 60.0, 62.0)
    hole = _polygon(rng, ORIGIN[0] + 70.0, ORIGIN[1] + 55.0, 14.0, n=7)
    keep = _inside(poly, pts["x"], pts["y"]) & ~_inside(hole, pts["x"], pts["y"])
    out = {k: v[keep] for k, v in pts.items()}
    # the files' 0.01 m quantum, as the reader gives it (absolute float64)
    out["x"] = np.round(out["x"], 2)
    out["y"] = np.round(out["y"], 2)
    out["classification"] = np.where(out["classification"] == 7, 1, out["classification"]).astype(np.uint8)
    return out


def _context(spec: JobSpec, layout: MosaicLayout) -> JobContext:
    return job_context(spec, layout)


def mosaic(pts, tile: float, cell: float = 1.0, **options):
    """{layer: (array north-up, global column of column 0, global row of row 0)} of the
    pipeline run in tiles of ``tile`` m (global row = floor(y / cell), growing north)."""
    spec = JobSpec.parse({"catalog": "-", "output": "-", "crs": "EPSG:25832", "tile": tile, "cell": cell,
                          **{**COMPACT, **options}})
    X, Y = pts["x"], pts["y"]
    layout = MosaicLayout.covering(TileGrid(tile, cell), (X.min(), Y.min(), X.max(), Y.max()), closed=True)
    ctx = _context(spec, layout)
    b = ctx.buffer
    out: dict[str, np.ndarray] = {}
    cls = np.zeros(len(X), np.uint8)  # every point's class, from the chunk whose tile holds it
    for ti, tj in layout.tiles():
        x0, y0, x1, y1 = layout.grid.tile_bounds(ti, tj)
        m = (X >= x0 - b) & (X <= x1 + b) & (Y >= y0 - b) & (Y <= y1 + b)
        if not m.any():
            continue
        chunk = PointChunk(X[m] - x0, Y[m] - y0, pts["z"][m], pts["classification"][m], pts["return_number"][m],
                           pts["number_of_returns"][m], (x0, y0), (x0 - b, y0 - b, x1 + b, y1 + b), (x0, y0, x1, y1))
        prod = process_points(chunk, ctx)
        own = chunk.in_tile()
        cls[np.nonzero(m)[0][own]] = prod.chunk.classification[own]
        for name, arr in crop_tile(ctx, prod.layers).items():
            if name not in out:
                out[name] = np.full(layout.shape, 255.0 if name == "dtm_filled" else np.nan)
            out[name][layout.tile_slices(ti, tj)] = arr
    n = layout.grid.cells_per_tile
    res = {k: (v, layout.ti0 * n, (layout.tj1 + 1) * n - 1) for k, v in out.items()}
    res["classes"] = cls
    return res


def assert_same(a, b, tol=1e-6):
    assert set(a) == set(b)
    # every point gets the same class (noise 7, ground 2) in every tiling
    np.testing.assert_array_equal(a["classes"], b["classes"])
    assert (a["classes"] == 7).sum() > 50 and (a["classes"] == 2).sum() > 1000
    for name in a:
        if name == "classes":
            continue
        (va, ca, ra), (vb, cb, rb) = a[name], b[name]
        c0, c1 = max(ca, cb), min(ca + va.shape[1], cb + vb.shape[1])
        r1, r0 = min(ra, rb), max(ra - va.shape[0] + 1, rb - vb.shape[0] + 1)
        assert c1 - c0 > 30 and r1 - r0 > 30, name
        sa = va[ra - r1:ra - r0 + 1, c0 - ca:c1 - ca]
        sb = vb[rb - r1:rb - r0 + 1, c0 - cb:c1 - cb]
        np.testing.assert_array_equal(np.isnan(sa), np.isnan(sb), err_msg=name)
        ok = ~np.isnan(sa)
        if name == "dtm_filled":
            np.testing.assert_array_equal(sa, sb, err_msg=name)
        else:
            np.testing.assert_allclose(sa[ok], sb[ok], atol=tol, rtol=0, err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_random_tilings_of_a_ragged_cloud_give_one_mosaic(cloud, seed):
    rng = np.random.default_rng(seed)
    one = mosaic(cloud, 200.0)
    data = np.isfinite(one["dsm"][0])
    assert np.isfinite(one["dtm"][0])[data].mean() > 0.95
    flags = one["dtm_filled"][0]
    assert (flags == 1).sum() > 50 and (flags == 255).any() and (flags == 0)[data].mean() > 0.9  # all three kinds
    for tile in rng.choice([19.0, 23.0, 31.0, 37.0, 45.0], 2, replace=False):
        assert_same(one, mosaic(cloud, float(tile)))


@pytest.mark.slow
def test_half_metre_cells_and_tiles_off_every_stage_grid(cloud):
    """37.5 m tiles: corners on neither the 1 m SMRF/noise grid nor the 5 m SOR windows."""
    sub = {k: v[(cloud["x"] < ORIGIN[0] + 70) & (cloud["y"] < ORIGIN[1] + 70)] for k, v in cloud.items()}
    assert_same(mosaic(sub, 200.0, cell=0.5), mosaic(sub, 37.5, cell=0.5))


def test_buffer_below_the_stages_is_refused_unless_allowed():
    base = {"catalog": "c", "output": "o", "crs": "EPSG:2154"}
    spec = JobSpec.parse(base)
    need = spec.required_buffer()
    r = spec.stage_reaches()
    # the stages chain: noise, then the ground filter, then the DTM
    assert need == pytest.approx(math.ceil(r["noise"] + r["ground"] + r["dtm"]))
    from pointmill.service.spec import SpecError

    with pytest.raises(SpecError) as e:
        JobSpec.parse({**base, "buffer": need - 1})
    (field, msg), = e.value.errors
    assert field == "buffer" and f"{need:g} m" in msg and "allow_seams" in msg
    assert JobSpec.parse({**base, "buffer": need - 1, "allow_seams": True}).effective_buffer() == need - 1
    assert JobSpec.parse({**base, "buffer": need}).effective_buffer() == need


def test_points_on_the_east_and_north_edge_of_the_data_are_kept():
    g = TileGrid(50.0, 1.0)
    # a data extent ends exactly on a tile line: its last points are in the next tile
    assert g.tiles_covering((0.0, 0.0, 100.0, 100.0), closed=True) == (0, 0, 2, 2)
    assert g.tiles_covering((0.0, 0.0, 100.0, 100.0)) == (0, 0, 1, 1)  # an area: half-open
    assert g.tiles_covering((0.0, 0.0, 99.99, 99.99), closed=True) == (0, 0, 1, 1)
    # and the pipeline puts such a point in its own cell
    pts = {"x": np.array([0.0, 100.0, 100.0, 50.0]), "y": np.array([0.0, 100.0, 0.0, 100.0]),
           "z": np.array([1.0, 2.0, 3.0, 4.0]), "classification": np.full(4, 2, np.uint8),
           "return_number": np.ones(4, np.uint8), "number_of_returns": np.ones(4, np.uint8)}
    m = mosaic(pts, 50.0, noise={"enabled": False}, ground={"method": "existing"}, dsm={"fill_holes": 0},
             dtm={"max_fill": 0.0})
    v, c0, r0 = m["dsm"]
    assert list(m["classes"]) == [2, 2, 2, 2]
    rows, cols = np.nonzero(np.isfinite(v))
    assert sorted(zip(c0 + cols, r0 - rows, v[rows, cols])) == [(0, 0, 1.0), (50, 100, 4.0), (100, 0, 3.0),
                                                              (100, 100, 2.0)]


def test_noise_windows_and_sums_do_not_depend_on_the_chunk():
    """The SOR's window statistics of a point are the same bit for bit from any chunk (tiles
    that are no multiple of the 10 m windows) and for any order of the points."""
    from pointmill.workers.noise import NoiseParams, _local_stats

    rng = np.random.default_rng(4)
    n = 40000
    X = 770000.0 + np.round(rng.uniform(0, 200, n), 2)
    Y = 6277000.0 + np.round(rng.uniform(0, 200, n), 2)
    d = rng.gamma(2.0, 0.3, n)
    p = NoiseParams()
    ref, _ = _local_stats(X - 770000.0, Y - 6277000.0, d, p, origin=(770000.0, 6277000.0))
    for ox, oy in ((770037.0, 6277023.0), (770075.0, 6277112.5)):
        m = (X >= ox - 40) & (X < ox + 60) & (Y >= oy - 40) & (Y < oy + 60)
        idx = rng.permutation(np.nonzero(m)[0])
        mu, sd = _local_stats(X[idx] - ox, Y[idx] - oy, d[idx], p, origin=(ox, oy))
        own = (X[idx] >= ox) & (X[idx] < ox + 20) & (Y[idx] >= oy) & (Y[idx] < oy + 20)
        np.testing.assert_array_equal(mu[own], ref[idx[own]])
        # without the origin the windows fall elsewhere: the statistics differ
        mu0, _ = _local_stats(X[idx] - ox, Y[idx] - oy, d[idx], p)
        assert not np.array_equal(mu0[own], ref[idx[own]])
