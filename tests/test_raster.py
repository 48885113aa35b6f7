"""Rasterisation: DSM, DTM (TIN) and CHM against exact answers."""
from __future__ import annotations

import numpy as np
import pytest

from pointmill.workers import raster


@pytest.fixture()
def win():
    return raster.RasterWindow(tile=20.0, cell=1.0, buffer=5.0)


def test_window_geometry(win):
    assert win.shape == (30, 30) and win.tile_slice == (slice(5, 25), slice(5, 25))
    # cells are half-open in x and in y, like tiles: [x0, x0 + cell) × [y0, y0 + cell)
    r, c, inside = win.cell_index(np.array([-5.0, 0.0, 19.99, 25.0, 0.0]), np.array([24.99, 0.0, 19.99, -5.0, 25.0]))
    assert list(r) == [0, 24, 5, 29, -1] and list(c) == [0, 5, 24, 30, 5]
    assert list(inside) == [True, True, True, False, False]
    assert list(win.flat_index(np.array([-5.0, 0.0, 0.0]), np.array([24.99, 0.0, 25.0]))) == [0, 24 * 30 + 5, -1]


def test_cells_come_from_absolute_coordinates():
    """The same absolute point falls in the same global cell from any chunk, also for cells
    that are not powers of two and origins that are not multiples of them in floats."""
    rng = np.random.default_rng(0)
    cell = 0.3
    X = 770000.0 + np.round(rng.uniform(0, 300, 20000), 2)
    X[:50] = 770000.0 + 0.3 * np.arange(50)  # on cell edges
    Y = 6277000.0 + np.round(rng.uniform(0, 300, 20000), 2)
    cols = []
    for ox in (770000.0, 770075.0, 770150.0, 770225.0):
        w = raster.RasterWindow(tile=75.0, cell=cell, buffer=300.0, origin=(ox, 6277000.0))
        _, col, _ = w.cell_index(X - ox, Y - 6277000.0)
        cols.append(col + w.global_corner[0])
    for c in cols[1:]:
        np.testing.assert_array_equal(c, cols[0])
    np.testing.assert_array_equal(cols[0], np.floor(X / cell).astype(np.int64))


def test_dsm_is_the_highest_point_and_fills_small_holes_only(win):
    x = np.array([0.2, 0.7, 0.5])
    y = np.array([0.3, 0.8, 0.5])
    z = np.array([1.0, 3.0, 2.0])
    g = raster.highest(win, x, y, z)
    assert g[24, 5] == 3.0 and np.isnan(g).sum() == 30 * 30 - 1
    full = np.full(win.shape, 10.0)
    full[10:12, 10:12] = np.nan          # a 2-cell hole: filled
    full[0:12, 20:30] = np.nan           # a 10-cell wide hole: kept
    out = raster.fill_small_holes(full, 3)
    assert np.all(out[10:12, 10:12] == 10.0)
    assert np.isnan(out[0:12, 20:30]).all()


def test_dtm_of_a_plane_is_exact_and_fill_is_flagged(win):
    rng = np.random.default_rng(1)
    x = rng.uniform(-3, 23, 4000)
    y = rng.uniform(-3, 23, 4000)
    keep = ~((x > 8) & (x < 14) & (y > 8) & (y < 14))  # a 6 m void: still inside the TIN
    x, y = x[keep], y[keep]
    z = 100.0 + 0.3 * x - 0.2 * y
    d = raster.dtm(win, x, y, z)
    xs, ys = win.centres()
    gx, gy = np.meshgrid(xs, ys)
    truth = 100.0 + 0.3 * gx - 0.2 * gy
    inner = ~d.filled
    assert inner.mean() > 0.7 and inner[5:25, 5:25].all()
    np.testing.assert_allclose(d.z[inner], truth[inner], atol=1e-9)
    # outside the convex hull (the raster's rim) the nearest value fills and is flagged
    assert d.filled[0, 0] and np.isfinite(d.z).all()
    # max_edge: the void's triangles are dropped and filled instead of interpolated
    d2 = raster.dtm(win, x, y, z, max_edge=3.0)
    assert d2.filled[5 + 20 - 11, 5 + 11] and not d.filled[5 + 20 - 11, 5 + 11]


def test_dtm_margin_gives_identical_tile_cells(win):
    rng = np.random.default_rng(2)
    x, y = rng.uniform(-5, 25, 3000), rng.uniform(-5, 25, 3000)
    z = np.sin(x / 3) + np.cos(y / 4)
    full = raster.dtm(win, x, y, z)
    part = raster.dtm(win, x, y, z, margin=3.0)
    rs, cs = win.tile_slice
    np.testing.assert_array_equal(full.z[rs, cs], part.z[rs, cs])


def test_duplicates_keep_the_lowest_in_any_order():
    x = np.array([1.0, 1.0, 2.0, 1.0])
    y = np.array([1.0, 1.0, 2.0, 1.0])
    z = np.array([5.0, 3.0, 1.0, 4.0])
    for perm in ([0, 1, 2, 3], [3, 2, 1, 0], [2, 0, 3, 1]):
        xx, yy, zz = raster.morton_dedupe(x[perm], y[perm], z[perm])
        assert sorted(zip(xx, yy, zz)) == [(1.0, 1.0, 3.0), (2.0, 2.0, 1.0)]


def test_chm_clamps_at_zero():
    assert raster.chm(np.array([1.0, 5.0, np.nan]), np.array([2.0, 1.0, 1.0])).tolist()[:2] == [0.0, 4.0]


def test_thinning_keeps_the_point_nearest_each_square_centre_in_any_order():
    x = np.array([0.1, 0.45, 0.9, 1.5, 1.5, 1.2])
    y = np.array([0.1, 0.55, 0.2, 1.5, 1.5, 1.9])
    z = np.array([1.0, 2.0, 3.0, 7.0, 4.0, 5.0])
    expect = [(0.45, 0.55, 2.0), (1.5, 1.5, 4.0)]  # (1.5, 1.5) twice: the lower wins
    for perm in ([0, 1, 2, 3, 4, 5], [5, 4, 3, 2, 1, 0], [3, 0, 4, 1, 5, 2]):
        xx, yy, zz = raster.thin_nearest_centre(x[perm], y[perm], z[perm], 1.0)
        assert sorted(zip(xx, yy, zz)) == expect
