"""Building / vegetation classification from point geometry, and the object rasters."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from pointmill.workers.buildings import classify_objects, object_rasters, point_features, with_object_classes
from pointmill.workers.chunk import PointChunk
from pointmill.workers.morphology import MorphologyParams
from pointmill.workers.raster import RasterWindow
from pointmill.testing.synthetic import make_scene, sample_points

DATA = Path(os.environ.get("POINTMILL_SHARED_DATA") or Path(__file__).resolve().parents[1].parent / "shared" / "data")
IGN = sorted((DATA / "ign").glob("test_data_770*.laz")) if DATA.exists() else []


def chunk_of(x, y, z, cls, rn, nr, origin, tile, buffer=0.0):
    ox, oy = origin
    return PointChunk(np.asarray(x, np.float64) - ox, np.asarray(y, np.float64) - oy, np.asarray(z, np.float64),
                      np.asarray(cls, np.uint8), np.asarray(rn, np.uint8), np.asarray(nr, np.uint8), origin,
                      (ox - buffer, oy - buffer, ox + tile + buffer, oy + tile + buffer), (ox, oy, ox + tile, oy + tile))


@pytest.fixture(scope="module")
def city():
    bounds = (500040.0, 5700000.0, 500160.0, 5700120.0)
    scene = make_scene(seed=3, bounds=bounds, kind="urban")
    pts = sample_points(scene, density=10.0)
    hag = pts["z"] - scene.terrain(pts["x"], pts["y"])
    return scene, pts, hag


def test_point_features_on_known_shapes():
    rng = np.random.default_rng(0)
    # a tilted plane, a random blob (a crown) and a line (a wire)
    u, v = rng.uniform(0, 10, 4000), rng.uniform(0, 10, 4000)
    plane = np.column_stack([u, v, 0.3 * u + 0.1 * v + rng.normal(0, 0.01, 4000)])
    blob = rng.normal(0, 2.0, (4000, 3)) + [30, 30, 10]
    t = rng.uniform(0, 20, 2000)
    line = np.column_stack([50 + t, 5 + 0 * t, 8 + 0.01 * rng.normal(size=2000)]) + rng.normal(0, 0.005, (2000, 3))
    p = np.vstack([plane, blob, line])
    f = point_features(p[:, 0], p[:, 1], p[:, 2], np.zeros(len(p)), k=16, radius=1.5)
    pl, bl, li = slice(0, 4000), slice(4000, 8000), slice(8000, None)
    inner = (u > 1) & (u < 9) & (v > 1) & (v < 9)
    assert np.nanmedian(f["curvature"][pl][inner]) < 0.002 and np.nanmedian(f["inliers"][pl]) == 1.0
    assert np.nanmedian(f["normal_z"][pl]) == pytest.approx(1 / np.sqrt(1 + 0.09 + 0.01), abs=0.01)
    assert np.nanmedian(f["planarity"][pl]) > 0.5
    assert np.nanmedian(f["scattering"][bl]) > 0.2 and np.nanmedian(f["curvature"][bl]) > 0.1
    assert np.nanmedian(f["inliers"][bl]) < 0.6
    assert np.nanmedian(f["linearity"][li]) > 0.9
    assert f["count"].max() == 16
    # independent of point order
    perm = rng.permutation(len(p))
    g = point_features(p[perm, 0], p[perm, 1], p[perm, 2], np.zeros(len(p)))
    for key in ("curvature", "inliers", "normal_z", "l1"):
        np.testing.assert_array_equal(g[key], f[key][perm], err_msg=key)


def test_anchored_share_on_a_sparse_gable():
    """The anchored plane keeps a roof face's points planar at a few points per face, where
    one neighbour across the ridge spoils the least-squares plane; a crown stays scattered."""
    rng = np.random.default_rng(4)
    n = 400  # 0.3 pts/m² over a 20 x 60 m gable (pitch 35°) and a 60 m wide blob
    u, v = rng.uniform(0, 20, n), rng.uniform(0, 60, n)
    z = 10 + np.tan(np.radians(35)) * (10 - np.abs(u - 10)) + rng.normal(0, 0.02, n)
    blob = rng.normal(0, 3.0, (n, 3)) + [100, 30, 12]
    p = np.vstack([np.column_stack([u, v, z]), blob])
    f = point_features(p[:, 0], p[:, 1], p[:, 2], np.zeros(len(p)), k=12, radius=4.0)
    roof, crown = slice(0, n), slice(n, None)
    ok = f["count"][roof] >= 5
    assert ok.mean() > 0.9
    a = f["anchored"][roof][ok]
    assert np.all((a >= 0) & (a <= 1))
    # the face's points: a majority of the others on one plane through the point, nearly always
    assert np.mean(a >= 0.5) > 0.9, np.mean(a >= 0.5)
    # ... where the least-squares plane (90 % inliers, curvature < 0.02) is found less often
    ls = (f["inliers"][roof][ok] >= 0.9) & (f["curvature"][roof][ok] < 0.02)
    assert np.mean(ls) < np.mean(a >= 0.5) - 0.1, (np.mean(ls), np.mean(a >= 0.5))
    # away from the ridge and the eaves (a face's points only), every other neighbour is on the plane
    inner = (np.abs(u - 10) > 4.5) & (np.abs(u - 10) < 5.5) & (v > 5) & (v < 55) & (f["count"][roof] >= 5)
    assert inner.sum() > 5 and np.all(f["anchored"][roof][inner] == 1.0)
    c = f["anchored"][crown][f["count"][crown] >= 5]
    assert len(c) > 50 and np.median(c) < 0.35, np.median(c)
    assert np.all(np.isnan(f["anchored"][f["count"] < 5]))


def test_synthetic_city_classified_from_geometry(city):
    scene, pts, hag = city
    truth = pts["classification"]
    ch = chunk_of(pts["x"], pts["y"], pts["z"], np.ones(len(truth)), pts["return_number"], pts["number_of_returns"],
                  (500040.0, 5700000.0), 120.0)
    p = MorphologyParams(use_classes=False)
    new = classify_objects(ch, hag, p)
    elev = (hag >= 2.0) & (truth != 7)
    b, pb = truth == 6, new == 6
    iou = (b & pb & elev).sum() / ((b | pb) & elev).sum()
    assert iou > 0.95, iou
    veg = elev & np.isin(truth, (3, 4, 5))
    assert (new[veg] == 5).mean() > 0.95  # trees: high vegetation
    assert (new[elev & b] == 6).mean() > 0.97
    assert np.all(new[~elev & (truth != 7)] == 1)  # low points: left as the file had them
    out = with_object_classes(ch, hag, p)
    np.testing.assert_array_equal(out.classification, new)
    assert out.x is ch.x and np.all(ch.classification == 1)
    # vegetation classes by height
    p2 = MorphologyParams(use_classes=False, height_threshold=1.0, low_veg_max=1.5, medium_veg_max=3.0)
    new2 = classify_objects(ch, hag, p2)
    v2 = np.isin(new2, (3, 4, 5))
    assert np.all(new2[v2 & (hag < 1.5)] == 3) and np.all(new2[v2 & (hag >= 3.0)] == 5)
    assert np.all(new2[v2 & (hag >= 1.5) & (hag < 3.0)] == 4)


def test_file_classes_trusted_or_ignored(city):
    _, pts, hag = city
    truth = pts["classification"].copy()
    n = len(truth)
    rng = np.random.default_rng(1)
    cls = truth.copy()
    cls[cls == 7] = 1
    unknown = rng.random(n) < 0.3  # a third of the points lost their class
    cls[unknown & (cls != 2)] = 1
    wrong = (truth == 5) & (rng.random(n) < 0.05)
    cls[wrong] = 6  # a few vendor mistakes: trusted as they are
    shrubs = np.nonzero((cls == 2) & (rng.random(n) < 0.02))[0]
    cls[shrubs] = 3  # the vendor's low vegetation (on the ground here)
    ch = chunk_of(pts["x"], pts["y"], pts["z"], cls, pts["return_number"], pts["number_of_returns"],
                  (500040.0, 5700000.0), 120.0)
    new = classify_objects(ch, hag, MorphologyParams(use_classes=True))
    kept = np.isin(cls, (3, 4, 5, 6)) & (hag >= 2.0)
    np.testing.assert_array_equal(new[kept], cls[kept])
    np.testing.assert_array_equal(new[cls == 2], 2)
    todo = unknown & (hag >= 2.0) & np.isin(truth, (5, 6))
    assert (new[todo] == np.where(truth[todo] == 6, 6, 5)).mean() > 0.95
    low_veg = (cls == 3) & (hag < 2.0)
    assert low_veg.any() and np.all(new[low_veg] == 3)
    # without use_classes: the vendor's mistakes are undone and its low vegetation is dropped
    new = classify_objects(ch, hag, MorphologyParams(use_classes=False))
    assert (new[wrong] == 5).mean() > 0.9
    assert np.all(new[low_veg] == 1)


def _assert_four_chunks_equal_whole(pts, hag, args, p, whole, th=None):
    """Four 60 m chunks, each buffered by what the classes can depend on (no more), classify
    every point of their tiles as the whole scene does."""
    buf = p.classify_radius()
    tile = 60.0
    done = np.zeros(len(hag), bool)
    for ox in (500040.0, 500100.0):
        for oy in (5700000.0, 5700060.0):
            sel = ((pts["x"] >= ox - buf) & (pts["x"] < ox + tile + buf) & (pts["y"] >= oy - buf)
                   & (pts["y"] < oy + tile + buf))
            ch = chunk_of(pts["x"][sel], pts["y"][sel], pts["z"][sel], *(a[sel] for a in args), (ox, oy), tile, buf)
            got = classify_objects(ch, hag[sel], p, th) if th is not None else classify_objects(ch, hag[sel], p)
            mine = ch.in_tile()
            np.testing.assert_array_equal(got[mine], whole[np.nonzero(sel)[0][mine]])
            done[np.nonzero(sel)[0][mine]] = True
    assert done.all()


def test_classification_is_seam_free(city):
    _, pts, hag = city
    p = MorphologyParams(use_classes=False)
    args = (np.ones(len(hag)), pts["return_number"], pts["number_of_returns"])
    whole = classify_objects(chunk_of(pts["x"], pts["y"], pts["z"], *args, (500040.0, 5700000.0), 120.0), hag, p)
    _assert_four_chunks_equal_whole(pts, hag, args, p, whole)
    assert (whole == 6).sum() > 10000


def test_sparse_survey_classification_is_seam_free():
    """At 0.3 pts/m² (the grown feature radius, the anchored planes) one chunk equals four."""
    bounds = (500040.0, 5700000.0, 500160.0, 5700120.0)
    scene = make_scene(seed=5, bounds=bounds, kind="urban")
    pts = sample_points(scene, density=0.3, seed=5)
    hag = pts["z"] - scene.terrain(pts["x"], pts["y"])
    p = MorphologyParams(use_classes=False, feature_radius_max=4.0)
    th = {"sparse_anchored_share": 0.5}
    args = (np.ones(len(hag)), pts["return_number"], pts["number_of_returns"])
    whole = classify_objects(chunk_of(pts["x"], pts["y"], pts["z"], *args, bounds[:2], 120.0), hag, p, th)
    one = chunk_of(pts["x"], pts["y"], pts["z"], *args, bounds[:2], 120.0)
    plain = classify_objects(one, hag, p, {"sparse_anchored_share": np.inf})
    small = classify_objects(one, hag, MorphologyParams(use_classes=False, feature_radius_max=2.5),
                             {"sparse_anchored_share": np.inf})
    truth = pts["classification"] == 6
    # at 4 m, one least-squares plane often spans both faces of a gable: the anchored planes
    # find the roofs again, and more of them than within 2.5 m (0.869, 0.660, 0.848)
    recall = [(c[truth] == 6).mean() for c in (whole, plain, small)]
    assert recall[0] > recall[1] + 0.15 and recall[0] > recall[2] + 0.01, recall
    _assert_four_chunks_equal_whole(pts, hag, args, p, whole, th)
    assert (whole == 6).sum() > 300


def test_grid_kernels_match_scipy():
    """The numba box sum, disc opening and bilinear sampling against scipy's."""
    from scipy import ndimage

    from pointmill.workers.buildings import THRESHOLDS, _box_sum, _opening_zone
    from pointmill.workers.raster import sample_bilinear

    rng = np.random.default_rng(4)
    for r in (1, 2, 4):
        a = rng.integers(0, 6, (41, 57)).astype(float)
        np.testing.assert_array_equal(_box_sum(a, r), ndimage.convolve(a, np.ones((2 * r + 1,) * 2), mode="constant"))
    for rc in (0.5, 1.0, 2.5, 3.7):
        n = int(rc)
        yy, xx = np.mgrid[-n:n + 1, -n:n + 1]
        disc = (xx * xx + yy * yy <= rc * rc + 1e-9)
        n_cand = rng.integers(0, 4, (60, 70)) * (rng.random((60, 70)) < 0.4)
        n_all = n_cand + rng.integers(0, 3, (60, 70))
        dsum = lambda g: ndimage.convolve(g.astype(float), disc.astype(float), mode="constant")  # noqa: E731
        core_share = THRESHOLDS["core_share"]
        core = (n_cand > 0) & (dsum(n_cand) >= core_share * dsum(n_all))
        want = ndimage.binary_dilation(core, structure=disc) & (n_cand > 0)
        np.testing.assert_array_equal(_opening_zone(n_cand, n_all, rc, core_share), want)
    win = RasterWindow(tile=20.0, cell=0.5, buffer=2.0)
    g = rng.normal(100.0, 5.0, win.shape)
    g[7, 9] = np.nan
    x, y = rng.uniform(-4, 24, 20000), rng.uniform(-4, 24, 20000)  # beyond the window too: edges held
    ref = ndimage.map_coordinates(g, [(win.y1 - y) / win.cell - 0.5, (x - win.x0) / win.cell - 0.5], order=1,
                                  mode="nearest")
    got = sample_bilinear(win, g, x, y)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9, equal_nan=True)


def test_object_rasters():
    win = RasterWindow(tile=10.0, cell=1.0, buffer=0.0)
    # row 0 (y = 9.5): cell (0, 0) centre x = 0.5: roof points at 0.2 (8 m) and 0.55 (9 m, the nearest),
    # a tree at 0.9; cell (0, 1): trees at 1.2 (6 m) and 1.5 (7 m, nearest), a 4 m roof point at 1.8;
    # cell (0, 2): ground; cell (0, 3): nothing of its own, ground on both sides; cell (0, 4): ground
    x = np.array([0.2, 0.55, 0.9, 1.2, 1.5, 1.8, 2.5, 4.5])
    y = np.full(len(x), 9.5)
    hag = np.array([8.0, 9.0, 12.0, 6.0, 7.0, 4.0, 0.0, 0.0])
    cls = np.array([6, 6, 5, 5, 5, 6, 2, 2], np.uint8)
    bh, vh = object_rasters(win, x, y, hag, cls, MorphologyParams(), fill_passes=1)
    assert bh[0, 0] == 9.0 and vh[0, 0] == 0.0  # the nearest point's class and height
    assert bh[0, 1] == 0.0 and vh[0, 1] == 7.0  # vegetation: the cell's highest vegetation point
    assert bh[0, 2] == 0.0 and vh[0, 2] == 0.0
    assert bh[0, 3] == 0.0 and vh[0, 3] == 0.0  # from the points of its 3 x 3 block
    assert bh[1, 0] == 9.0  # the block of (1, 0) holds (0, 0)'s points
    assert bh[2, 0] == 0.0  # no point in its block: filled (one pass); 1 roof and 1 open neighbour: open
    assert np.isnan(bh[3, 0]) and np.isnan(bh[5, 5])  # no data
    # only first returns count when return numbers are given: the 9 m roof point is a second return,
    # then the 8 m one too (the tree's first return is next)
    rn = np.array([1, 2, 1, 1, 1, 1, 1, 1])
    bh2, vh2 = object_rasters(win, x, y, hag, cls, MorphologyParams(), rn, fill_passes=1)
    assert bh2[0, 0] == 8.0
    rn[0] = 2
    bh3, vh3 = object_rasters(win, x, y, hag, cls, MorphologyParams(), rn, fill_passes=1)
    assert bh3[0, 0] == 0.0 and vh3[0, 0] == 12.0
    # a one-cell hole in a roof takes the roof's height (its block has points)
    xs, ys = np.meshgrid(np.arange(10) + 0.5, np.arange(10) + 0.5)
    keep = ~((xs == 4.5) & (ys == 4.5))
    bh, _ = object_rasters(win, xs[keep], ys[keep], np.full(keep.sum(), 10.0), np.full(keep.sum(), 6, np.uint8),
                           MorphologyParams())
    assert bh[5, 4] == 10.0 and np.all(bh == 10.0)


def test_object_rasters_place_walls_between_cell_centres():
    """Voronoi cells at the cell centres: a wall 0.3 cells past a row of centres, sampled sparsely
    (about one point per cell), is not widened or narrowed on average, and the offset raster
    puts it at its true sub-cell position."""
    from pointmill.workers.walls import edge_offsets, wall_edges

    rng = np.random.default_rng(3)
    win = RasterWindow(tile=40.0, cell=1.0, buffer=0.0)
    widths, walls = [], []
    for k in range(40):
        wall = 20.0 + rng.uniform(-0.5, 0.5)  # roof for x < wall, ground beyond
        x, y = rng.uniform(0, 40, 1600), rng.uniform(0, 40, 1600)
        roof = x < wall
        bh, _, off = object_rasters(win, x, y, np.where(roof, 10.0, 0.0), np.where(roof, 6, 2).astype(np.uint8),
                                    MorphologyParams(), with_offset=True)
        widths.append((bh[5:35] > 0).sum(axis=1).mean() - wall)  # building cells per row minus the true width
        e = wall_edges(bh, 1.0)
        east = (e["nx"] > 0) & (e["orow"] >= 5) & (e["orow"] < 35)
        pos = e["e"][east] / 2.0 + edge_offsets(e, off)[east]  # sub-cell wall position (cells from x = 0)
        walls.append(np.median(pos) - wall)
    assert abs(np.mean(widths)) < 0.05, np.mean(widths)  # unbiased (a per-cell majority is not)
    assert abs(np.mean(walls)) < 0.05 and np.std(walls) < 0.15, (np.mean(walls), np.std(walls))


@pytest.mark.realdata
@pytest.mark.skipif(not IGN, reason="IGN sample tiles (../shared/data/ign) absent")
def test_ign_building_mask_matches_vendor_class_6():
    import laspy
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    arrs = {k: [] for k in ("x", "y", "z", "c", "rn", "nr")}
    for f in IGN:
        las = laspy.read(f)
        for k, v in (("x", las.x), ("y", las.y), ("z", las.z), ("c", las.classification),
                     ("rn", las.return_number), ("nr", las.number_of_returns)):
            arrs[k].append(np.asarray(v))
    x, y, z, c, rn, nr = (np.concatenate(arrs[k]) for k in ("x", "y", "z", "c", "rn", "nr"))
    assert len(IGN) == 6 and len(x) > 300_000
    # height above the vendor's ground (a stand-in DTM)
    g = c == 2
    dtm = LinearNDInterpolator(np.column_stack([x[g], y[g]]), z[g])(x, y)
    miss = np.isnan(dtm)
    dtm[miss] = NearestNDInterpolator(np.column_stack([x[g], y[g]]), z[g])(x[miss], y[miss])
    hag = z - dtm
    origin = (770500.0, 6277500.0)  # the six 50 m tiles cover 150 × 100 m
    ch = chunk_of(x, y, z, c, rn, nr, origin, 150.0)
    p = MorphologyParams(use_classes=False)
    ours = classify_objects(ch, hag, p)
    assert np.all(ours[c == 2] == 2)
    win = RasterWindow(tile=150.0, cell=0.5, buffer=0.0)
    mine, _ = object_rasters(win, ch.x, ch.y, hag, ours, p, rn)
    vend, _ = object_rasters(win, ch.x, ch.y, hag, c, p, rn)
    area = (slice(100, 300), slice(0, 300))  # rows of y in [0, 100)
    mine, vend = mine[area], vend[area]
    ok = np.isfinite(mine) & np.isfinite(vend)
    assert ok.mean() > 0.97
    bm, bv = (mine > 0) & ok, (vend > 0) & ok
    iou = (bm & bv).sum() / (bm | bv).sum()
    assert iou >= 0.85, iou
    lp_m = bm.reshape(4, 50, 6, 50).mean(axis=(1, 3))  # 25 m cells
    lp_v = bv.reshape(4, 50, 6, 50).mean(axis=(1, 3))
    assert np.median(np.abs(lp_m - lp_v)) <= 0.05
    assert 0.15 < lp_v.mean() < 0.5  # a real urban scene


@pytest.mark.realdata
@pytest.mark.slow
@pytest.mark.skipif(not (DATA / "ign").exists(), reason="../shared/data absent")
def test_classifier_on_other_surveys():
    """Raw clouds (classes stripped) from three other surveys than the IGN urban tiles (figures of
    bench/bench_buildings.py; the default thresholds are also those chosen with St Barthélemy or
    sample_c held out, and with the laspy sample held out they give 0.899)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("bench_buildings", Path(__file__).resolve().parents[1] / "bench"
                                                  / "bench_buildings.py")
    bb = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_buildings", bb)
    spec.loader.exec_module(bb)
    p = MorphologyParams(use_classes=False)
    for name, floor in (("St Barthélemy", 0.88), ("laspy EPSG:6880", 0.88), ("PDAL sample_c", 0.98)):
        site = bb.load_site(name, bb.SITES[name], DATA)
        (row,) = bb.scores(site, bb.our_masks(site, p)["v1"], bb.vendor_mask(site, p))
        assert row["iou"] >= floor, (name, row)
        assert row["precision"] >= 0.93 and row["recall"] >= 0.9, (name, row)
