"""Synthetic scenes: geometry within spec, survey statistics, exact truth, LAS/LAZ round trip."""
from __future__ import annotations

import math

import laspy
import numpy as np
import pyproj
import pytest
import shapely
from shapely.geometry import Point, Polygon

from pointmill.testing import synthetic as syn
from pointmill.testing.synthetic import Building, Scene, Tree, make_scene, sample_points, write_scene, write_tiles

SMALL = (500000.0, 5700000.0, 500200.0, 5700200.0)
WIDE = (500000.0, 5700000.0, 500400.0, 5700400.0)


@pytest.fixture(scope="module")
def urban():
    return make_scene(seed=3, bounds=WIDE, kind="urban")


@pytest.fixture(scope="module")
def forest():
    return make_scene(seed=5, bounds=SMALL, kind="forest")


@pytest.fixture(scope="module")
def forest_pts(forest):
    return sample_points(forest, density=12.0)


@pytest.fixture(scope="module")
def flat():
    return make_scene(seed=1, bounds=SMALL, kind="flat")


@pytest.fixture(scope="module")
def flat_pts(flat):
    return sample_points(flat, density=12.0)


@pytest.fixture(scope="module")
def urban_pts(urban):
    return sample_points(urban, density=10.0)


def _grid(scene, step):
    x0, y0, x1, y1 = scene.bounds
    return np.meshgrid(np.arange(x0, x1 + step / 2, step), np.arange(y0, y1 + step / 2, step))


def _fd_slope_deg(scene, step=1.0):
    """Max slope by central differences of scene.terrain (independent of the analytic gradient)."""
    X, Y = _grid(scene, step)
    h = 0.05
    dx = (scene.terrain(X + h, Y) - scene.terrain(X - h, Y)) / (2 * h)
    dy = (scene.terrain(X, Y + h) - scene.terrain(X, Y - h)) / (2 * h)
    return np.degrees(np.arctan(np.hypot(dx, dy)))


# ---------------------------------------------------------------- determinism
def test_same_seed_same_scene_and_points():
    a = make_scene(seed=7, bounds=SMALL, kind="urban")
    b = make_scene(seed=7, bounds=SMALL, kind="urban")
    assert a.buildings == b.buildings and a.trees == b.trees
    assert len(a.buildings) > 5 and len(a.trees) > 5
    pa, pb = sample_points(a, density=8.0), sample_points(b, density=8.0)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert pa[k].dtype == pb[k].dtype
        assert np.array_equal(pa[k], pb[k]), k
    c = make_scene(seed=8, bounds=SMALL, kind="urban")
    assert c.buildings != a.buildings
    pc = sample_points(a, density=8.0, seed=123)
    assert len(pc["x"]) != len(pa["x"]) or not np.array_equal(pc["z"], pa["z"])


def test_dtypes(flat_pts):
    p = flat_pts
    for k in ("x", "y", "z", "gps_time"):
        assert p[k].dtype == np.float64
    for k in ("classification", "return_number", "number_of_returns"):
        assert p[k].dtype == np.uint8
    assert p["intensity"].dtype == np.uint16 and p["ground"].dtype == bool
    n = len(p["x"])
    assert all(len(v) == n for v in p.values())


# ---------------------------------------------------------------- survey statistics
@pytest.mark.parametrize("density", [8.0, 12.0, 20.0])
def test_pulse_density_uniform_and_exact(flat, density):
    p = sample_points(flat, density=density, outlier_fraction=0.0)
    first = p["return_number"] == 1
    assert abs(first.sum() / flat.area / density - 1) < 0.01
    # uniform: every 20 m cell within 10 % of the requested density
    x0, y0 = flat.bounds[:2]
    i = ((p["x"][first] - x0) // 20).astype(int)
    j = ((p["y"][first] - y0) // 20).astype(int)
    counts = np.bincount(j * 10 + i, minlength=100) / 400.0
    assert counts.min() > 0.9 * density and counts.max() < 1.1 * density
    assert p["x"].min() >= flat.bounds[0] and p["x"].max() < flat.bounds[2]
    assert p["y"].min() >= flat.bounds[1] and p["y"].max() < flat.bounds[3]


def test_outlier_fraction_high_and_low(urban, urban_pts):
    p = urban_pts
    out = p["classification"] == 7
    assert abs(out.mean() - 0.01) < 0.001
    dz_surf = p["z"][out] - urban.surface(p["x"][out], p["y"][out])
    dz_ground = p["z"][out] - urban.terrain(p["x"][out], p["y"][out])
    high = dz_surf > 0
    assert 0.45 < high.mean() < 0.55
    assert dz_surf[high].min() > 9.8 and dz_surf[high].max() < 100.2
    assert dz_ground[~high].max() < -4.8 and dz_ground[~high].min() > -50.2
    assert not p["ground"][out].any()
    assert (p["number_of_returns"][out] == 1).all()


def test_noise_sd_on_open_flat_ground(flat, flat_pts):
    p = flat_pts
    g = p["classification"] == 2
    r = p["z"][g] - flat.terrain(p["x"][g], p["y"][g])
    assert abs(r.mean()) < 0.002
    assert abs(r.std() - 0.03) < 0.0015
    # and zero noise gives the exact surface
    q = sample_points(flat, density=8.0, noise_sd=0.0, outlier_fraction=0.0)
    first = q["return_number"] == 1
    assert np.allclose(q["z"][first], flat.surface(q["x"][first], q["y"][first]), atol=1e-9)


def test_ground_flag_matches_terrain(urban, urban_pts):
    p = urban_pts
    d = np.abs(p["z"] - urban.terrain(p["x"], p["y"]))
    out = p["classification"] == 7
    assert np.array_equal(p["ground"], (d <= 0.15) & ~out)
    # class 2 points are (within 5 noise sd) on the terrain, and nearly all of them are flagged ground
    c2 = p["classification"] == 2
    assert d[c2].max() < 0.2 and p["ground"][c2].mean() > 0.999
    assert 0.3 < c2.mean() < 0.8


def test_truth_classes_are_consistent(urban, urban_pts):
    p = urban_pts
    cls = p["classification"]
    assert set(np.unique(cls)) <= {2, 3, 4, 5, 6, 7}
    roof = cls == 6
    assert roof.mean() > 0.15
    assert (urban.building_index(p["x"][roof], p["y"][roof]) >= 0).all()
    assert np.abs(p["z"][roof] - urban.roof(p["x"][roof], p["y"][roof])).max() < 0.2
    veg = np.isin(cls, [3, 4, 5])
    assert (urban.tree_index(p["x"][veg], p["y"][veg]) >= 0).all()
    hag = p["z"] - urban.terrain(p["x"], p["y"])
    high = cls == 5
    assert hag[high].min() > 2.0 - 0.2
    assert (urban.building_index(p["x"][veg], p["y"][veg]) < 0).all()


def test_first_returns_hit_the_top_surface(urban, urban_pts):
    p = urban_pts
    first = (p["return_number"] == 1) & (p["classification"] != 7)
    r = p["z"][first] - urban.surface(p["x"][first], p["y"][first])
    assert np.abs(r).max() < 0.2 and abs(r.std() - 0.03) < 0.003


def test_tree_returns(forest, forest_pts):
    p = forest_pts
    first = (p["return_number"] == 1) & (p["classification"] != 7)
    veg_first = first & np.isin(p["classification"], [3, 4, 5])
    assert veg_first.sum() / first.sum() > 0.6
    multi = p["number_of_returns"][veg_first] > 1
    assert multi.mean() > 0.6
    assert p["number_of_returns"].max() == 4
    # returns of a pulse are consecutive and numbered 1..n, z non-increasing (to noise)
    rn, nr = p["return_number"], p["number_of_returns"]
    ok = rn[1:] != 1
    assert np.array_equal(rn[1:][ok], rn[:-1][ok] + 1)
    assert np.array_equal(nr[1:][ok], nr[:-1][ok])
    assert (p["z"][1:][ok] <= p["z"][:-1][ok] + 0.2).all()
    assert np.array_equal(p["gps_time"][1:][ok], p["gps_time"][:-1][ok])
    assert (np.diff(p["gps_time"]) >= 0).all()
    # a good share of last returns under crowns reach the ground
    last = (rn == nr) & (nr > 1)
    assert 0.4 < p["ground"][last].mean() < 0.95
    # and every intermediate return lies inside a crown, above the ground
    mid = (rn > 1) & ~p["ground"]
    assert (forest.tree_index(p["x"][mid], p["y"][mid]) >= 0).all()


# ---------------------------------------------------------------- terrain
def test_steep_slopes_reach_30_but_not_more():
    s = make_scene(seed=2, bounds=WIDE, kind="steep")
    sl = _fd_slope_deg(s, step=1.0)
    assert 25.0 <= sl.max() <= 31.0
    assert (sl > 20).mean() > 0.05  # steep over a real part of the scene, not one spot
    X, Y = _grid(s, 5.0)
    assert np.allclose(s.terrain_slope_deg(X, Y), _fd_slope_deg(s, 5.0), atol=0.01)


@pytest.mark.parametrize("kind,lo,hi", [("urban", 8.0, 12.0), ("forest", 10.0, 20.0), ("flat", 0.5, 1.5)])
def test_slopes_of_other_kinds(kind, lo, hi):
    s = make_scene(seed=4, bounds=SMALL, kind=kind)
    sl = _fd_slope_deg(s, 2.0)
    assert lo <= sl.max() <= hi


def test_max_slope_override_and_flat_plane():
    s = make_scene(seed=4, bounds=SMALL, kind="urban", max_slope_deg=20.0)
    assert 19.0 <= _fd_slope_deg(s, 1.0).max() <= 20.3
    f = make_scene(seed=4, bounds=SMALL, kind="flat", max_slope_deg=0.0)
    X, Y = _grid(f, 10.0)
    z = f.terrain(X, Y)
    assert np.ptp(z) == 0.0


# ---------------------------------------------------------------- objects
def _polygons(scene):
    return [Polygon(b.corners()) for b in scene.buildings]


def test_buildings_within_spec_and_disjoint(urban):
    bs = urban.buildings
    assert len(bs) >= 40
    kinds = {b.kind for b in bs}
    assert kinds == {"flat", "gabled"}
    for b in bs:
        assert 8.0 - 1e-9 <= b.width <= b.length <= 60.0 + 1e-9
        assert 3.0 - 1e-9 <= b.height and b.height + b.ridge <= 40.0 + 1e-9
        assert (b.ridge > 0) == (b.kind == "gabled")
    assert max(b.length for b in bs) > 35 and max(b.height + b.ridge for b in bs) > 25
    assert min(b.width for b in bs) < 12 and min(b.height for b in bs) < 5
    assert any(0.05 < (b.angle % (np.pi / 2)) < np.pi / 2 - 0.05 for b in bs)  # some not axis-aligned
    polys = _polygons(urban)
    tree = shapely.STRtree(polys)
    i, j = tree.query(polys, predicate="intersects")
    assert np.all(i == j), "buildings overlap"
    inner = shapely.box(*urban.bounds)
    assert all(inner.contains(p) for p in polys)
    # crowns keep clear of footprints
    crowns = [Point(t.x, t.y).buffer(t.crown_radius) for t in urban.trees]
    assert len(crowns) > 30
    hit = tree.query(crowns, predicate="intersects")
    assert hit.size == 0


def test_building_index_and_roof_are_exact(urban):
    rng = np.random.default_rng(0)
    for k in rng.choice(len(urban.buildings), 10, replace=False):
        b = urban.buildings[k]
        # points well inside the footprint, in the building frame
        a = rng.uniform(-0.49, 0.49, (200, 2)) * [b.length, b.width]
        c, s = math.cos(b.angle), math.sin(b.angle)
        x = b.cx + a[:, 0] * c - a[:, 1] * s
        y = b.cy + a[:, 0] * s + a[:, 1] * c
        assert (urban.building_index(x, y) == k).all()
        roof = urban.roof(x, y)
        expect = b.base + b.height + b.ridge * (1 - np.abs(a[:, 1]) / (b.width / 2))
        assert np.allclose(roof, expect, atol=1e-9)
        assert (roof - urban.terrain(x, y) >= b.height - 1e-6).all()
        # just outside the long side: not this building
        xo = b.cx - (b.width / 2 + 0.05) * s
        yo = b.cy + (b.width / 2 + 0.05) * c
        assert urban.building_index(np.array([xo]), np.array([yo]))[0] != k
    X, Y = _grid(urban, 7.0)
    idx = urban.building_index(X, Y)
    polys = _polygons(urban)
    inside = shapely.contains_xy(shapely.union_all(polys), X, Y)
    assert np.array_equal(idx >= 0, inside)
    assert np.isnan(urban.roof(X, Y)[~inside]).all()


def test_trees_within_spec_and_tops_are_maxima(forest, urban):
    for sc in (forest, urban):
        h = np.array([t.height for t in sc.trees])
        assert h.min() >= 4.0 and h.max() <= 30.0
    hf = np.array([t.height for t in forest.trees])
    assert hf.max() > 24 and hf.min() < 8
    assert len(forest.trees) > 0.015 * forest.area  # dense: > 150 trees per ha
    x, y, z = forest.tree_tops()
    assert np.allclose(z, forest.terrain(x, y) + hf)
    assert np.allclose(forest.surface(x, y), z)
    assert np.array_equal(forest.tree_index(x, y), np.arange(len(x)))
    # each apex is a strict local maximum of the surface (no other crown within 0.5 m)
    for dx, dy in ((0.3, 0), (-0.3, 0), (0, 0.3), (0, -0.3)):
        assert (forest.surface(x + dx, y + dy) < z).all()
    # canopy cover is dense but with gaps
    X, Y = _grid(forest, 2.0)
    cover = ~np.isnan(forest.canopy(X, Y))
    assert 0.6 < cover.mean() < 0.97


def test_hand_built_scene():
    s = Scene((0.0, 0.0, 100.0, 100.0), "EPSG:25832", 0, "flat",
              [Building("gabled", 30.0, 30.0, 10.0, 20.0, 0.0, 6.0, 3.0)], [Tree(70.0, 70.0, 12.0, 4.0)])
    assert s.terrain(np.array([5.0]), np.array([5.0]))[0] == 0.0
    assert s.roof(np.array([30.0, 30.0, 30.0]), np.array([30.0, 34.0, 50.0])).tolist()[:2] == pytest.approx([9.0, 6.6])
    assert np.isnan(s.roof(np.array([30.0]), np.array([50.0])))[0]
    assert s.surface(np.array([70.0]), np.array([70.0]))[0] == pytest.approx(12.0)
    assert s.canopy(np.array([74.1]), np.array([70.0])).tolist() == [pytest.approx(np.nan, nan_ok=True)]


def test_truth_rasters_align_with_global_grid(flat):
    r = flat.truth_rasters(1.0)
    assert r["dtm"].shape == (200, 200)
    assert r["x"][0, 0] == flat.bounds[0] + 0.5 and r["y"][0, 0] == flat.bounds[3] - 0.5
    assert np.allclose(r["chm"], r["dsm"] - r["dtm"]) and (r["chm"] >= 0).all()
    assert r["open"].mean() > 0.5
    assert (r["chm"][r["open"]] == 0).all()


# ---------------------------------------------------------------- files
def _read(path):
    las = laspy.read(path)
    return las, las.header.parse_crs()


def test_write_tiles_round_trip_truth_classes(tmp_path, flat, flat_pts):
    p = flat_pts
    paths = write_tiles(flat, p, tmp_path, tile=100.0, classes="truth")
    assert sorted(x.name for x in paths) == sorted(f"flat_{i}_{j}.laz" for i in (5000, 5001) for j in (57000, 57001))
    total = 0
    for path in paths:
        ti, tj = (int(v) for v in path.stem.split("_")[1:])
        las, crs = _read(path)
        assert crs.to_epsg() == 25832
        assert las.header.version.major == 1 and las.header.version.minor == 4
        assert las.header.point_format.id == 6
        assert tuple(las.header.offsets[:2]) == (ti * 100.0, tj * 100.0)
        assert np.allclose(las.header.scales, 0.001)
        sel = (np.floor(p["x"] / 100) == ti) & (np.floor(p["y"] / 100) == tj)
        assert len(las.points) == sel.sum()
        for k in ("x", "y", "z"):  # rounded to the scale; x, y within the tile's half-open square
            tol = 0.0005 if k == "z" else 0.001  # a value that would round onto the east/north edge: one step in
            assert np.abs(np.asarray(las[k]) - p[k][sel]).max() <= tol + 1e-9
        assert np.asarray(las.x).max() < (ti + 1) * 100.0 and np.asarray(las.y).max() < (tj + 1) * 100.0
        for k in ("classification", "return_number", "number_of_returns", "intensity", "point_source_id"):
            assert np.array_equal(np.asarray(las[k]), p[k][sel]), k
        assert np.array_equal(np.asarray(las.gps_time), p["gps_time"][sel])
        total += len(las.points)
    assert total == len(p["x"])


def test_write_tiles_raw_and_mixed_crs(tmp_path, flat, flat_pts):
    p = flat_pts
    to33 = pyproj.Transformer.from_crs("EPSG:25832", "EPSG:25833", always_xy=True)
    back = pyproj.Transformer.from_crs("EPSG:25833", "EPSG:25832", always_xy=True)
    paths = write_tiles(flat, p, tmp_path, tile=100.0, classes="none", laz=False,
                        crs_of=lambda ti, tj: "EPSG:25833" if ti % 2 == 1 else None)
    assert all(x.suffix == ".las" for x in paths)
    seen = set()
    for path in paths:
        ti, tj = (int(v) for v in path.stem.split("_")[1:])
        las, crs = _read(path)
        assert (np.asarray(las.classification) == 1).all()
        sel = (np.floor(p["x"] / 100) == ti) & (np.floor(p["y"] / 100) == tj)
        x, y = np.asarray(las.x), np.asarray(las.y)
        if ti % 2 == 1:
            assert crs.to_epsg() == 25833
            ex, ey = to33.transform(p["x"][sel], p["y"][sel])
            assert np.abs(x - ex).max() <= 0.0005 + 1e-9 and np.abs(y - ey).max() <= 0.0005 + 1e-9
            assert las.header.offsets[0] == math.floor(ex.min()) and las.header.offsets[1] == math.floor(ey.min())
            x, y = back.transform(x, y)
            tol = 0.001
        else:
            assert crs.to_epsg() == 25832
            tol = 0.001 + 1e-9  # half a step, or one step in from the tile's east/north edge
            assert x.max() < (ti + 1) * 100.0 and y.max() < (tj + 1) * 100.0
        assert np.abs(x - p["x"][sel]).max() <= tol and np.abs(y - p["y"][sel]).max() <= tol
        assert np.abs(np.asarray(las.z) - p["z"][sel]).max() <= 0.0005 + 1e-9
        seen.add(crs.to_epsg())
    assert seen == {25832, 25833}


def test_write_scene_convenience(tmp_path):
    scene, paths = write_scene(tmp_path, seed=2, kind="forest", bounds=(500000.0, 5700000.0, 500100.0, 5700100.0),
                               density=8.0, tile=50.0, classes="truth")
    assert len(paths) == 4 and scene.kind == "forest"
    n = sum(laspy.open(x).header.point_count for x in paths)
    assert n > 100 * 100 * 8
    las = laspy.read(paths[0])
    assert set(np.unique(np.asarray(las.classification))) >= {2, 5, 7}


def test_bad_arguments(flat, flat_pts, tmp_path):
    with pytest.raises(ValueError, match="kind"):
        make_scene(kind="moon")
    with pytest.raises(ValueError, match="density"):
        sample_points(flat, density=0)
    with pytest.raises(ValueError, match="classes"):
        write_tiles(flat, flat_pts, tmp_path, classes="all")
    with pytest.raises(ValueError):
        Building("dome", 0, 0, 10, 10, 0, 5)


def test_windows_tile_the_survey(flat):
    whole = sample_points(flat, density=8.0, outlier_fraction=0.0)
    x0, y0, x1, y1 = flat.bounds
    parts = [sample_points(flat, density=8.0, outlier_fraction=0.0, window=(a, b, a + 50.0, b + 50.0))
             for a in np.arange(x0, x1, 50.0) for b in np.arange(y0, y1, 50.0)]
    for part, (a, b) in zip(parts, [(a, b) for a in np.arange(x0, x1, 50.0) for b in np.arange(y0, y1, 50.0)]):
        assert part["x"].min() >= a and part["x"].max() < a + 50 and part["y"].min() >= b and part["y"].max() < b + 50
    def pulses(p):
        f = p["return_number"] == 1
        return np.sort(p["x"][f] * 1e7 + p["y"][f] - y0), np.sort(p["gps_time"][f])
    wx, wt = pulses(whole)
    px, pt = pulses({k: np.concatenate([q[k] for q in parts]) for k in whole})
    assert np.array_equal(wx, px) and np.array_equal(wt, pt)


def test_write_scene_per_tile(tmp_path):
    b = (500000.0, 5700000.0, 500100.0, 5700100.0)
    scene, paths = write_scene(tmp_path, seed=4, kind="steep", bounds=b, density=10.0, tile=50.0, classes="truth",
                               per_tile=True)
    assert len(paths) == 4
    n_first = 0
    for path in paths:
        ti, tj = (int(v) for v in path.stem.split("_")[1:])
        las = laspy.read(path)
        x, y = np.asarray(las.x), np.asarray(las.y)
        assert x.min() >= ti * 50 and x.max() < ti * 50 + 50 + 1e-3
        assert y.min() >= tj * 50 and y.max() < tj * 50 + 50 + 1e-3
        n_first += int((np.asarray(las.return_number) == 1).sum())
        cls = np.asarray(las.classification)
        assert 0.005 < (cls == 7).mean() < 0.015
    assert abs(n_first / scene.area / 10.0 - 1.01) < 0.01  # pulses plus 1 % single-return outliers


def test_understory_in_forests(forest, forest_pts):
    r = forest.truth_rasters(1.0)
    cover = (r["lowveg"] > 0).mean()
    assert 0.15 < cover < 0.35 and r["lowveg"].max() <= syn.UNDERSTORY_MAX
    assert r["lowveg"][r["lowveg"] > 0].min() >= syn.UNDERSTORY_MIN
    p = forest_pts
    cls = p["classification"]
    assert (cls == 3).mean() > 0.01 and (cls == 4).mean() > 0.01
    low = np.isin(cls, [3, 4]) & (p["return_number"] == p["number_of_returns"])
    hv = forest.low_vegetation(p["x"][low], p["y"][low])
    dz = p["z"][low] - forest.terrain(p["x"][low], p["y"][low])
    on_shrub = np.abs(dz - hv) < 0.2
    assert on_shrub.mean() > 0.5
    assert make_scene(seed=1, bounds=SMALL, kind="urban").understory is None


def test_roof_edges_give_ground_returns(urban, urban_pts):
    p = urban_pts
    two = (p["return_number"] == 2) & (p["number_of_returns"] == 2)
    prev = np.flatnonzero(two) - 1
    roof_first = p["classification"][prev] == 6
    assert roof_first.sum() > 500
    k = np.flatnonzero(two)[roof_first]
    # the second return is on the ground, the pulse lies within 0.15 m of the footprint edge
    assert (p["classification"][k] == 2).all() and p["ground"][k].all()
    assert np.array_equal(p["x"][k], p["x"][k - 1])
    b = urban.building_index(p["x"][k], p["y"][k])
    assert (b >= 0).all()
    rings = np.array([Polygon(urban.buildings[i].corners()).exterior for i in b])
    d = shapely.distance(rings, shapely.points(p["x"][k], p["y"][k]))
    assert d.max() < 0.15 + 1e-9


def test_voids_have_no_returns():
    s = make_scene(seed=2, bounds=SMALL, kind="flat", voids=2)
    assert len(s.voids) == 2 and all(10 <= r <= 30 for _, _, r in s.voids)
    p = sample_points(s, density=8.0, outlier_fraction=0.0)
    assert not s.in_void(p["x"], p["y"]).any()
    r = s.truth_rasters(1.0)
    frac = r["void"].mean()
    assert frac > 0.005
    assert abs(len(p["x"][p["return_number"] == 1]) / (s.area * 8.0) - (1 - frac)) < 0.01


def test_write_tiles_keeps_points_rounded_onto_the_scene_edge_inside_it(tmp_path, flat, flat_pts):
    """A point sampled within 0.5 mm of the scene's east or north edge would round onto it, and a
    data extent is closed: it would add a row or a column of tiles to every job over the scene."""
    x0, y0, x1, y1 = flat.bounds
    p = {k: v[:3].copy() for k, v in flat_pts.items()}
    p["x"][:] = [x1 - 0.0002, x0 + 10.0, x1 - 0.0007]
    p["y"][:] = [y0 + 10.0, y1 - 0.0004, y1 - 0.0002]
    (path,) = write_tiles(flat, p, tmp_path, tile=x1 - x0)
    las = laspy.read(str(path))
    assert list(las.x) == pytest.approx([x1 - 0.001, x0 + 10.0, x1 - 0.001], abs=1e-9)
    assert list(las.y) == pytest.approx([y0 + 10.0, y1 - 0.001, y1 - 0.001], abs=1e-9)
    assert tuple(las.header.maxs[:2]) == pytest.approx((x1 - 0.001, y1 - 0.001), abs=1e-9)
