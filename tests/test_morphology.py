"""Morphology layers on analytic cities: answers known in closed form (or exactly, by polygon
clipping), at 0.5 m cells, each within 2 %."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from pydantic import ValidationError
from shapely.geometry import Polygon, box

from pointmill.catalog.errors import OptionError
from pointmill.workers.morphology import (
    LAYERS_2D,
    LAYERS_DIR,
    MorphologyParams,
    attributes,
    buffer_cells_needed,
    directions,
    tile_morphology,
)

CELL = 0.5
PARAMS = MorphologyParams()  # 100 m cells, 16 directions
BUF = buffer_cells_needed(PARAMS, CELL) + 1  # cells
THETA = directions(PARAMS)


# ----------------------------------------------------------------------------- scenes
def square_array(b, w, phi_deg=0.0, origin=(0.0, 0.0), extent=(-20.0, -20.0, 220.0, 220.0)):
    """Squares of side b, gap w (period b + w), rotated phi° anticlockwise about ``origin``,
    one of them with its south-west corner at ``origin``; those touching ``extent``."""
    period = b + w
    c, s = math.cos(math.radians(phi_deg)), math.sin(math.radians(phi_deg))
    n = int(math.hypot(extent[2] - extent[0], extent[3] - extent[1]) / period) + 3
    area = box(*extent)
    out = []
    for i in range(-n, n + 1):
        for j in range(-n, n + 1):
            u = np.array([0, b, b, 0]) + i * period
            v = np.array([0, 0, b, b]) + j * period
            p = Polygon(np.column_stack([origin[0] + u * c - v * s, origin[1] + u * s + v * c]))
            if p.intersects(area):
                out.append(p)
    return out


def rasterise(polys, heights, x0, y1, shape, cell=CELL):
    """North-up raster (NW corner at (x0, y1)): the height of the polygon holding each pixel centre."""
    h, w = shape
    xs = x0 + (np.arange(w) + 0.5) * cell
    ys = y1 - (np.arange(h) + 0.5) * cell
    out = np.zeros(shape)
    for p, z in zip(polys, np.broadcast_to(heights, (len(polys),))):
        bx0, by0, bx1, by1 = p.bounds
        c0, c1 = max(0, int((bx0 - x0) / cell) - 1), min(w, int((bx1 - x0) / cell) + 2)
        r0, r1 = max(0, int((y1 - by1) / cell) - 1), min(h, int((y1 - by0) / cell) + 2)
        if c0 >= c1 or r0 >= r1:
            continue
        gx, gy = np.meshgrid(xs[c0:c1], ys[r0:r1])
        inside = shapely.contains_xy(p, gx, gy)
        out[r0:r1, c0:c1][inside] = z
    return out


def tile_raster(polys, heights, tile, buf=BUF, origin=(0.0, 0.0)):
    """Buffered raster of the tile whose SW corner is ``origin`` (the pipeline's layout)."""
    n = int(round(tile / CELL)) + 2 * buf
    return rasterise(polys, heights, origin[0] - buf * CELL, origin[1] + tile + buf * CELL, (n, n))


def truth(polys, heights, tile, mcell=100.0, theta=THETA):
    """Exact per-cell λp, λf(θ) and wall area index of flat-roofed polygons on flat ground.

    A wall on a cell boundary belongs to the cell its building lies in."""
    m = int(round(tile / mcell))
    t = np.radians(theta)
    wv = np.column_stack([np.sin(t), np.cos(t)])
    lp = np.zeros((m, m))
    lf = np.zeros((len(theta), m, m))
    wai = np.zeros((m, m))
    for p, z in zip(polys, np.broadcast_to(heights, (len(polys),))):
        ring = np.asarray(shapely.geometry.polygon.orient(p, 1.0).exterior.coords)
        for i in range(m):
            for j in range(m):
                cb = box(j * mcell, tile - (i + 1) * mcell, (j + 1) * mcell, tile - i * mcell)
                if not p.intersects(cb):
                    continue
                lp[i, j] += p.intersection(cb).area
                for a, b in zip(ring[:-1], ring[1:]):
                    d = (b - a) / np.linalg.norm(b - a)
                    nrm = np.array([d[1], -d[0]])  # outward (anticlockwise ring)
                    inward = 1e-7 * nrm
                    seg = shapely.LineString([a - inward, b - inward]).intersection(cb)
                    if seg.length > 0:
                        lf[:, i, j] += z * seg.length * np.maximum(0.0, wv @ nrm)
                        wai[i, j] += z * seg.length
    a = mcell * mcell
    return lp / a, lf / a, wai / a


def rel(a, b):
    return np.abs(np.asarray(a) / np.asarray(b) - 1.0)


# ----------------------------------------------------------------------------- options
def test_params_defaults_and_validation():
    p = MorphologyParams()
    assert p.cell == 100.0 and p.directions == 16 and p.use_classes and p.height_threshold == 2.0
    assert (p.macdonald_alpha, p.macdonald_beta, p.drag_coefficient, p.von_karman) == (4.43, 1.0, 1.2, 0.4)
    assert (p.kanda_a0, p.kanda_b0, p.kanda_c0, p.kanda_a1, p.kanda_b1, p.kanda_c1) == (
        1.29, 0.36, -0.17, 0.71, 20.21, -0.77)
    np.testing.assert_allclose(directions(p), np.arange(16) * 22.5)
    np.testing.assert_allclose(directions(MorphologyParams(directions=[270, 90.5])), [270.0, 90.5])
    for bad in ({"directions": 0}, {"directions": [10, 10]}, {"directions": [360]}, {"cell": -1},
                {"wall_step": 0}, {"colour": "red"}):
        with pytest.raises(ValidationError):
            MorphologyParams(**bad)
    with pytest.raises(OptionError) as exc:
        p.check_grid(tile=250.0, cell=1.0)
    assert exc.value.field == "morphology.cell"
    with pytest.raises(OptionError):
        MorphologyParams(cell=100.0).check_grid(tile=500.0, cell=0.3)
    MorphologyParams(cell=100.0).check_grid(tile=500.0, cell=0.5)
    assert p.neighbourhood(0.5) >= buffer_cells_needed(p, 0.5) * 0.5
    attrs = attributes(p)
    assert "clockwise from north" in attrs["wind_direction_convention"]
    assert attrs["directions_deg"][4] == 90.0


def test_buffer_and_grid_checked():
    h = np.zeros((200 + 2 * 3, 200 + 2 * 3))
    with pytest.raises(OptionError) as exc:
        tile_morphology(h, None, CELL, PARAMS, 3)
    assert exc.value.field == "buffer"
    h = np.zeros((150 + 2 * BUF,) * 2)  # 75 m tile: not whole 100 m cells
    with pytest.raises(OptionError) as exc:
        tile_morphology(h, None, CELL, PARAMS, BUF)
    assert exc.value.field == "morphology.cell"


# ----------------------------------------------------------------------------- regular arrays
@pytest.mark.parametrize("b,w,h", [(10.0, 10.0, 10.0), (8.0, 12.0, 15.0)])
def test_cube_array_closed_form(b, w, h):
    polys = square_array(b, w)
    res = tile_morphology(tile_raster(polys, h, 200.0), None, CELL, PARAMS, BUF)
    assert set(LAYERS_2D) | set(LAYERS_DIR) <= set(res)
    assert res["lambda_p"].shape == (2, 2) and res["lambda_f"].shape == (16, 2, 2)
    lp = b * b / (b + w) ** 2
    np.testing.assert_allclose(res["lambda_p"], lp, rtol=1e-12)
    lf0 = h * b / (b + w) ** 2
    # wind normal to the faces: h·b per cube; at θ: h·b·(|sin θ| + |cos θ|); at 45°: frontal width b√2
    expect = lf0 * (np.abs(np.sin(np.radians(THETA))) + np.abs(np.cos(np.radians(THETA))))
    assert np.all(rel(res["lambda_f"], expect[:, None, None]) < 0.02)
    np.testing.assert_allclose(res["lambda_f"][0], lf0, rtol=1e-9)
    np.testing.assert_allclose(res["lambda_f"][2], lf0 * math.sqrt(2), rtol=0.02)
    np.testing.assert_allclose(res["zh_mean"], h)
    np.testing.assert_allclose(res["zh_max"], h)
    np.testing.assert_allclose(res["zh_std"], 0.0, atol=1e-12)
    # four walls of b·h per cube, scaled by the true wall length (not the pixel count)
    np.testing.assert_allclose(res["wall_area_index"], 4 * b * h / (b + w) ** 2, rtol=1e-9)
    np.testing.assert_allclose(res["lambda_f_mean"], res["lambda_f"].mean(axis=0))
    np.testing.assert_allclose(res["nodata_fraction"], 0.0)


def test_shift_by_5m_does_not_change_lambda_f():
    """UMEP's centre-line λf flips between 0.5 and 0 when the array moves by 5 m; the truth is 0.25."""
    base = tile_morphology(tile_raster(square_array(10.0, 10.0), 10.0, 200.0), None, CELL, PARAMS, BUF)
    for shift in ((5.0, 0.0), (0.0, 5.0), (5.0, 5.0), (2.5, 7.5)):
        res = tile_morphology(tile_raster(square_array(10.0, 10.0, origin=shift), 10.0, 200.0), None, CELL,
                              PARAMS, BUF)
        np.testing.assert_allclose(res["lambda_f"][0], 0.25, rtol=1e-9)
        np.testing.assert_allclose(res["lambda_f"], base["lambda_f"], rtol=1e-9)
        np.testing.assert_allclose(res["lambda_p"], 0.25, rtol=1e-12)


@pytest.mark.parametrize("phi", [17.0, 30.0, 45.0])
def test_rotated_arrays_match_exact_clipping(phi):
    polys = square_array(10.0, 10.0, phi, origin=(1.37, 2.71))
    res = tile_morphology(tile_raster(polys, 10.0, 200.0), None, CELL, PARAMS, BUF)
    lp, lf, wai = truth(polys, 10.0, 200.0)
    assert np.all(rel(res["lambda_p"], lp) < 0.02)
    assert np.all(rel(res["lambda_f"], lf) < 0.02), rel(res["lambda_f"], lf).max()
    assert np.all(rel(res["wall_area_index"], wai) < 0.02)
    # and the closed form over the whole tile: λp = 1/4, λf = (h·b/(b+w)²)(|cos| + |sin|) relative to the faces
    rel_angle = np.radians(THETA + phi)
    expect = 0.25 * (np.abs(np.cos(rel_angle)) + np.abs(np.sin(rel_angle)))
    assert np.all(rel(res["lambda_f"].mean(axis=(1, 2)), expect) < 0.02)
    assert abs(res["lambda_p"].mean() - 0.25) < 0.005


def test_45_degree_squares_with_45_degree_wind():
    """Counting axis-aligned edges weighted by |sin θ|, |cos θ| is 2× wrong here."""
    polys = square_array(10.0, 10.0, 45.0, origin=(0.3, 0.1))
    p = MorphologyParams(directions=[45.0, 0.0, 135.0])
    res = tile_morphology(tile_raster(polys, 10.0, 200.0), None, CELL, p, BUF)
    lp, lf, _ = truth(polys, 10.0, 200.0, theta=directions(p))
    assert np.all(rel(res["lambda_f"], lf) < 0.02)
    # over the tile: wind normal to a face (45°, 135°): width b; along a diagonal (0°): b√2
    np.testing.assert_allclose(res["lambda_f"].mean(axis=(1, 2)), [0.25, 0.25 * math.sqrt(2), 0.25], rtol=0.02)


def test_building_straddling_cell_boundary_counted_once():
    # one 30 × 12 m building, 10 m high, across the boundary x = 100 between cells (0,0) and (0,1),
    # and another across the corner of four cells
    a = box(85.0, 150.0, 115.0, 162.0)
    c = shapely.affinity.rotate(box(88.0, 90.0, 112.0, 110.0), 20.0)
    res = tile_morphology(tile_raster([a, c], 10.0, 200.0), None, CELL, PARAMS, BUF)
    lp, lf, wai = truth([a, c], 10.0, 200.0)
    assert np.all(np.abs(res["lambda_p"] - lp) <= 0.02 * lp + 1e-12)
    np.testing.assert_allclose(res["lambda_p"].sum() * 1e4, a.area + c.area, rtol=0.01)
    # where a wall crosses a cell boundary the split is good to a pixel of wall (h·c / A)
    assert np.all(np.abs(res["lambda_f"] - lf) <= 0.02 * lf + 10.0 * CELL / 1e4)
    np.testing.assert_allclose(res["lambda_f"].sum(axis=(1, 2)), lf.sum(axis=(1, 2)), rtol=0.02)
    # whole frontal area of both buildings, once: north wind sees 30 m + the rotated one's width
    width_c = np.ptp(np.asarray(c.exterior.coords)[:, 0])
    np.testing.assert_allclose(res["lambda_f"][0].sum() * 1e4, 10.0 * (30.0 + width_c), rtol=0.02)
    np.testing.assert_allclose(res["wall_area_index"].sum() * 1e4, 10.0 * (a.length + c.length), rtol=0.02)
    # the axis-aligned one alone, exactly: 15 m of its north wall in each cell, its east wall in the east one
    res = tile_morphology(tile_raster([a], 10.0, 200.0), None, CELL, PARAMS, BUF)
    np.testing.assert_allclose(res["lambda_f"][0][0] * 1e4, [150.0, 150.0], rtol=1e-9)
    np.testing.assert_allclose(res["lambda_f"][4][0] * 1e4, [0.0, 120.0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(res["lambda_p"][0] * 1e4, [180.0, 180.0], rtol=1e-12)
    np.testing.assert_allclose(res["wall_area_index"][0] * 1e4, [10.0 * (15 + 12 + 15), 10.0 * (15 + 12 + 15)],
                               rtol=1e-9)


def test_empty_cell_zero_with_open_country_roughness():
    polys = [box(10.0, 110.0, 40.0, 140.0)]  # only cell (0, 0) is built
    res = tile_morphology(tile_raster(polys, 12.0, 200.0), None, CELL, PARAMS, BUF)
    for key in ("lambda_p", "lambda_f_mean", "zh_mean", "zh_max", "zh_std", "wall_area_index", "veg_fraction"):
        assert np.all(res[key].ravel()[1:] == 0.0), key
    assert np.all(res["lambda_f"][:, 1:, :] == 0.0) and np.all(res["lambda_f"][:, 0, 1] == 0.0)
    for key, val in (("zd_macdonald", PARAMS.zd_open), ("zd_kanda", PARAMS.zd_open),
                     ("z0_macdonald", PARAMS.z0_open), ("z0_kanda", PARAMS.z0_open)):
        assert np.all(res[key].ravel()[1:] == val), key
    assert PARAMS.z0_open == 0.03 and PARAMS.zd_open == 0.1
    assert res["lambda_p"][0, 0] == pytest.approx(0.09)
    assert res["zd_macdonald"][0, 0] > 0.1


# ----------------------------------------------------------------------------- roughness
def macdonald_by_hand(lp, lf, zh):
    zd = zh * (1 + 4.43 ** (-lp) * (lp - 1))
    z0 = zh * (1 - zd / zh) * math.exp(-(0.5 * 1.0 * 1.2 / 0.4 ** 2 * (1 - zd / zh) * lf) ** -0.5)
    return zd, z0


def kanda_by_hand(lp, lf, zh, zmax, sd):
    _, z0mac = macdonald_by_hand(lp, lf, zh)
    x = (sd + zh) / zmax
    zd = (-0.17 * x * x + (1.29 * lp ** 0.36 + 0.17) * x) * zmax
    y = lp * sd / zh
    z0 = (20.21 * y * y - 0.77 * y + 0.71) * z0mac
    return zd, z0


def test_roughness_formulas_by_hand():
    # cubes of three heights (6, 9, 18 m) in repeating columns: σH > 0 and X = (σH + zH)/zHmax in (0, 1)
    polys = square_array(10.0, 10.0, extent=(-20.0, -20.0, 320.0, 320.0))
    cx = np.array([p.centroid.x for p in polys])
    heights = np.array([6.0, 9.0, 18.0])[np.floor(cx / 20.0).astype(int) % 3]
    res = tile_morphology(tile_raster(polys, heights, 300.0), None, CELL, PARAMS, BUF)
    zh = heights.mean()  # every 100 m cell holds whole columns only approximately; use the cell stats
    assert res["zh_max"].max() == 18.0
    assert res["zh_std"].min() > 0 and 6.0 < res["zh_mean"].min() < zh + 4
    for i in range(3):
        for j in range(3):
            lp, lf = res["lambda_p"][i, j], res["lambda_f_mean"][i, j]
            zmean, zmax, sd = res["zh_mean"][i, j], res["zh_max"][i, j], res["zh_std"][i, j]
            assert 0 < (sd + zmean) / zmax <= 1
            zd, z0 = macdonald_by_hand(lp, lf, zmean)
            assert res["zd_macdonald"][i, j] == pytest.approx(zd, rel=1e-12)
            assert res["z0_macdonald"][i, j] == pytest.approx(z0, rel=1e-12)
            zd, z0 = kanda_by_hand(lp, lf, zmean, zmax, sd)
            assert res["zd_kanda"][i, j] == pytest.approx(zd, rel=1e-12)
            assert res["z0_kanda"][i, j] == pytest.approx(z0, rel=1e-12)
            for d in (0, 5):
                _, z0d = macdonald_by_hand(lp, res["lambda_f"][d, i, j], zmean)
                assert res["z0_macdonald_dir"][d, i, j] == pytest.approx(z0d, rel=1e-12)
    # the uniform 10 m array: λp = λf = 1/4 at 0°
    res = tile_morphology(tile_raster(square_array(10.0, 10.0), 10.0, 200.0), None, CELL, PARAMS, BUF)
    zd, _ = macdonald_by_hand(0.25, 0.25, 10.0)
    assert res["zd_macdonald"][0, 0] == pytest.approx(zd, rel=1e-12)
    assert zd == pytest.approx(10 * (1 - 0.75 * 4.43 ** -0.25))
    assert res["zd_kanda"][0, 0] == pytest.approx(1.29 * 0.25 ** 0.36 * 10.0, rel=1e-12)  # X = 1


# ----------------------------------------------------------------------------- no data, vegetation
def test_nan_pixel_is_not_a_tall_building():
    polys = square_array(10.0, 10.0)
    h = tile_raster(polys, 10.0, 200.0)
    base = tile_morphology(h, None, CELL, PARAMS, BUF)
    h2 = h.copy()
    h2[BUF + 30, BUF + 25] = np.nan  # on open ground, in cell (0, 0)
    h2[BUF + 250, BUF + 250] = np.nan  # on open ground, in cell (1, 1)
    res = tile_morphology(h2, None, CELL, PARAMS, BUF)
    for key in ("zh_max", "zh_mean", "lambda_f", "lambda_p", "wall_area_index", "z0_kanda"):
        np.testing.assert_array_equal(res[key], base[key], err_msg=key)
    assert res["nodata_fraction"][0, 0] == pytest.approx(1 / 40000) and res["nodata_fraction"][0, 1] == 0
    # no data inside a roof: the pixel is not a building, no wall is drawn against it, nothing is tall
    h3 = h.copy()
    roof = (BUF + 25, BUF + 5)
    assert h3[roof] == 10.0
    h3[roof] = np.nan
    res = tile_morphology(h3, None, CELL, PARAMS, BUF)
    assert res["zh_max"].max() == 10.0
    assert res["lambda_p"][0, 0] == pytest.approx(0.25 - 0.25 / 10000)
    np.testing.assert_allclose(res["lambda_f"], base["lambda_f"], rtol=1e-12)


def test_vegetation_fraction_and_height():
    n = 400 + 2 * BUF
    veg = np.zeros((n, n))
    veg[BUF:BUF + 50, BUF:BUF + 100] = 6.0  # 25 m × 50 m of 6 m trees in cell (0, 0)
    veg[BUF:BUF + 50, BUF + 100:BUF + 150] = np.nan  # no data is not vegetation
    veg[BUF + 200:BUF + 300, BUF + 200:BUF + 400] = 2.0
    veg[BUF + 300:BUF + 400, BUF + 200:BUF + 400] = 4.0
    res = tile_morphology(np.zeros((n, n)), veg, CELL, PARAMS, BUF)
    np.testing.assert_allclose(res["veg_fraction"], [[0.125, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(res["veg_height_mean"], [[6.0, 0.0], [0.0, 3.0]])


# ----------------------------------------------------------------------------- seam-free
def random_city(rng, extent, n):
    """Rectangles of random size, angle and height (some gabled-like two-level blocks), not overlapping."""
    polys, hs = [], []
    x0, y0, x1, y1 = extent
    tries = 0
    while len(polys) < n and tries < 20 * n:
        tries += 1
        cx, cy = rng.uniform(x0, x1), rng.uniform(y0, y1)
        L, W = rng.uniform(6, 40), rng.uniform(5, 15)
        p = shapely.affinity.rotate(box(cx - L / 2, cy - W / 2, cx + L / 2, cy + W / 2), rng.uniform(0, 180))
        if any(p.distance(q) < 1.0 for q in polys):
            continue
        polys.append(p)
        hs.append(rng.uniform(3, 30))
    return polys, np.array(hs)


def test_seam_free_one_tile_equals_nine():
    rng = np.random.default_rng(5)
    tile = 100.0
    polys, hs = random_city(rng, (-20, -20, 320, 320), 130)
    # add a tower on a podium and some no-data, all across tile boundaries
    polys.append(shapely.affinity.rotate(box(95.0, 95.0, 108.0, 104.0), 33.0))
    hs = np.append(hs, 45.0)
    big = tile_raster(polys, hs, 3 * tile)
    big[BUF + 195:BUF + 206, BUF + 180:BUF + 230] = np.nan
    veg = np.where((np.arange(big.shape[1])[None, :] % 37) < 9, 5.0, 0.0) * np.ones_like(big)
    # a wall offset raster (as object_rasters gives: signed, NaN away from walls), a pure function of position
    rr_, cc_ = np.mgrid[0:big.shape[0], 0:big.shape[1]]
    off = np.where(np.arange(big.size).reshape(big.shape) % 3 == 0, np.nan,
                   np.where(big > 0, 0.05 + 0.2 * np.abs(np.sin(rr_ * 0.7 + cc_ * 1.3)),
                            -0.05 - 0.2 * np.abs(np.cos(rr_ * 1.1 - cc_ * 0.4))))
    one = tile_morphology(big, veg, CELL, PARAMS, BUF, wall_offset=off)
    assert one["lambda_p"].shape == (3, 3) and one["lambda_p"].min() > 0.02
    n = int(tile / CELL)
    for ti in range(3):
        for tj in range(3):
            # tile (ti, tj): columns eastwards, rows northwards; raster rows are north-up
            r0 = (2 - tj) * n
            c0 = ti * n
            sub = big[r0:r0 + n + 2 * BUF, c0:c0 + n + 2 * BUF]
            vsub = veg[r0:r0 + n + 2 * BUF, c0:c0 + n + 2 * BUF]
            osub = off[r0:r0 + n + 2 * BUF, c0:c0 + n + 2 * BUF]
            res = tile_morphology(sub, vsub, CELL, PARAMS, BUF, wall_offset=osub)
            for key in LAYERS_2D:
                np.testing.assert_allclose(res[key], one[key][2 - tj:3 - tj, ti:ti + 1], rtol=1e-12, atol=1e-12,
                                           err_msg=f"{key} tile {ti},{tj}")
            for key in LAYERS_DIR:
                np.testing.assert_allclose(res[key], one[key][:, 2 - tj:3 - tj, ti:ti + 1], rtol=1e-12,
                                           atol=1e-12, err_msg=f"{key} tile {ti},{tj}")


def test_job_spec_validates_morphology_options():
    from pointmill.service.spec import JobSpec, SpecError

    base = {"catalog": "c.sqlite", "output": "o.zarr", "crs": "EPSG:2154", "products": ["dsm", "dtm", "morphology"]}
    spec = JobSpec.parse(dict(base, morphology={"cell": 50, "directions": [0, 90], "use_classes": False}))
    p = spec.morphology_params()
    assert p.cell == 50.0 and list(directions(p)) == [0.0, 90.0] and not p.use_classes
    for bad, name in (({"colour": 1}, "colour"), ({"directions": 0}, "directions"),
                      ({"low_veg_max": 3.0, "medium_veg_max": 1.0}, "veg")):
        with pytest.raises(SpecError) as exc:
            JobSpec.parse(dict(base, morphology=bad))
        field, msg = exc.value.errors[0]
        assert field.split(".")[0] == "morphology" and name in field + msg
