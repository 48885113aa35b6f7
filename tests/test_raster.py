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


def test_dtm_coverage_is_local_and_flags_every_cell():
    """A cell's DTM depends only on the ground within dtm_reach of it: cropping the points
    beyond that (a chunk's edge) changes no tile cell, also along a ragged data edge where the
    convex hull and its slivers do change. Flags: 0 interpolated, 1 filled, 255 NaN."""
    rng = np.random.default_rng(7)
    n = 60000
    x, y = rng.uniform(-150, 150, n), rng.uniform(-150, 150, n)
    r = np.hypot(x, y)
    ang = np.arctan2(y, x)
    keep = r < 90 + 25 * np.sin(5 * ang)  # ragged outline, and a hall-sized hole inside
    keep &= ~((np.abs(x - 20) < 35) & (np.abs(y + 10) < 30))
    x, y = x[keep], y[keep]
    z = 50 + 0.1 * x + np.sin(y / 7)
    win = raster.RasterWindow(tile=40.0, cell=1.0, buffer=0.0, origin=(500060.0, 5700030.0))
    lx, ly = x - 60.0, y - 30.0  # local to the tile (60..100, 30..70): on the ragged edge
    full = raster.dtm(win, lx, ly, z, max_gap=30.0, max_fill=8.0)
    reach = raster.dtm_reach(30.0, 8.0, 1.0, 0.0)
    near = (lx > -reach) & (lx < 40 + reach) & (ly > -reach) & (ly < 40 + reach)
    part = raster.dtm(win, lx[near], ly[near], z[near], max_gap=30.0, max_fill=8.0)
    np.testing.assert_array_equal(full.flag, part.flag)
    np.testing.assert_allclose(full.z, part.z, atol=1e-9, equal_nan=True)
    assert {0, 1, 255} <= set(np.unique(full.flag).tolist())
    assert np.isnan(full.z[full.flag == 255]).all() and np.isfinite(full.z[full.flag != 255]).all()


def test_dtm_bridges_gaps_up_to_max_gap_and_fills_roofs():
    """A 60 m hole in the ground: not interpolated with max_gap 40, filled within max_fill of
    the ground, and everywhere when the cells hold returns (a hall's roof)."""
    g = np.arange(-80.0, 80.0, 1.0) + 0.5
    gx, gy = np.meshgrid(g, g)
    hole = (np.abs(gx) < 30) & (np.abs(gy) < 30)
    x, y = gx[~hole], gy[~hole]
    z = 10.0 + 0.05 * x
    win = raster.RasterWindow(tile=160.0, cell=1.0, buffer=0.0, origin=(-80.0, -80.0))
    lx, ly = x + 80.0, y + 80.0
    wide = raster.dtm(win, lx, ly, z, max_gap=100.0, max_fill=5.0)
    rs, cs = slice(50, 110), slice(50, 110)  # the hole's rows/columns
    assert (wide.flag[rs, cs] == 0).all()  # bridged
    d = raster.dtm(win, lx, ly, z, max_gap=40.0, max_fill=5.0)
    inner = d.flag[rs, cs]
    assert (inner[20:40, 20:40] == 255).all() and (inner == 255).mean() > 0.5  # no terrain invented mid-hole
    assert (inner[0:3, :] != 255).all() and (inner[:, -3:] != 255).all() and (inner == 1).sum() > 200
    roof = np.zeros(win.shape, bool)
    roof[rs, cs] = True
    d2 = raster.dtm(win, lx, ly, z, max_gap=40.0, max_fill=5.0, data=roof)
    assert (d2.flag[rs, cs] != 255).all() and (d2.flag[rs, cs] == 1).sum() > 1500
    np.testing.assert_allclose(d2.z[rs, cs], wide.z[rs, cs], atol=0.05 * 30 + 1e-9)
