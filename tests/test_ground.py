"""Ground filters on seeded synthetic scenes with known ground, chunking, options, scoring."""
from __future__ import annotations

import numpy as np
import pytest

from pointmill.catalog.errors import OptionError
from pointmill.workers.ground import METHODS, classify_ground, resolve
from pointmill.workers.ground.evaluate import score
from pointmill.workers.noise import NoiseParams, classify_noise
from pointmill.testing.synthetic import make_scene, sample_points

FILTERS = ("smrf", "pmf", "csf", "ptin")
ORIGIN = (500000.0, 5700000.0)


def _scene(kind, size=200.0, density=4.0, seed=3):
    b = (ORIGIN[0], ORIGIN[1], ORIGIN[0] + size, ORIGIN[1] + size)
    pts = sample_points(make_scene(seed, b, kind=kind), density=density)
    return pts


def _classify(pts, method, params, mask=None, origin=ORIGIN, noise=None):
    m = np.ones(len(pts["x"]), bool) if mask is None else mask
    x, y, z = pts["x"][m] - origin[0], pts["y"][m] - origin[1], pts["z"][m]
    noise = classify_noise(x, y, z, NoiseParams() if noise is None else noise, origin=origin)
    keep = ~noise
    g = np.zeros(len(x), bool)
    g[keep] = classify_ground(x[keep], y[keep], z[keep], method, params, origin=origin,
                              return_number=pts["return_number"][m][keep],
                              number_of_returns=pts["number_of_returns"][m][keep],
                              classification=pts["classification"][m][keep])
    return g, noise


@pytest.fixture(scope="module")
def urban():
    return _scene("urban")


@pytest.fixture(scope="module")
def steep():
    return _scene("steep", density=3.0)


# -- accuracy against the synthetic truth ------------------------------------------------

# (total error bound, kappa bound) per method and scene, with the shipped defaults
URBAN_BOUNDS = {"smrf": (0.01, 0.97), "pmf": (0.04, 0.90), "csf": (0.01, 0.97), "ptin": (0.01, 0.97)}
STEEP_BOUNDS = {"smrf": (0.08, 0.82), "pmf": (0.10, 0.75), "csf": (0.08, 0.82), "ptin": (0.08, 0.82)}


@pytest.mark.parametrize("method", FILTERS)
def test_total_error_urban(urban, method):
    g, _ = _classify(urban, method, resolve(method))
    s = score(g, urban["ground"])
    bound, kbound = URBAN_BOUNDS[method]
    assert s.total <= bound, s
    assert s.kappa >= kbound, s
    assert not np.any(g & (urban["classification"] == 7)), "an outlier was classified as ground"


@pytest.mark.parametrize("method", FILTERS)
def test_total_error_steep_forest(steep, method):
    g, _ = _classify(steep, method, resolve(method, "steep"))
    s = score(g, steep["ground"])
    bound, kbound = STEEP_BOUNDS[method]
    assert s.total <= bound, s
    assert s.kappa >= kbound, s
    # ground under the canopy is found: most truth-ground points are kept
    assert s.type1 <= 0.05, s


# -- seam-free --------------------------------------------------------------------------

# CSF's 173 m neighbourhood makes each of the nine chunks the whole 300 m scene, and its cost is per
# cloth cell, not per point: 10 cloth simulations, 13 s on the 2-core machine
@pytest.mark.parametrize("method,preset", [pytest.param(m, None, marks=[pytest.mark.slow] if m == "csf" else [])
                                           for m in FILTERS] + [("smrf", "urban")])
def test_one_chunk_equals_nine(method, preset):
    """Seam-free: 1 chunk and 9 chunks (each buffered by the filter's neighbourhood) agree
    point by point; also for ``urban``, the README's city recommendation (window 30 m)."""
    tile = 100.0
    # PTIN's buffer (110 m) makes every chunk nearly the whole scene: a sparser cloud keeps it fast
    pts = _scene("urban", size=3 * tile, density=1.0 if method == "ptin" else 2.0, seed=5)
    # the noise stage's own 1-vs-9 test is in test_noise.py: drop its noise once here
    noise = classify_noise(pts["x"] - ORIGIN[0], pts["y"] - ORIGIN[1], pts["z"])
    pts = {k: v[~noise] for k, v in pts.items()}
    off = NoiseParams(enabled=False)
    params = resolve(method, preset)
    buf = params.neighbourhood()
    g1, _ = _classify(pts, method, params, noise=off)
    g9 = np.zeros_like(g1)
    seen = np.zeros(len(g1), int)
    X, Y = pts["x"], pts["y"]
    for i in range(3):
        for j in range(3):
            ox, oy = ORIGIN[0] + i * tile, ORIGIN[1] + j * tile
            m = (X >= ox - buf) & (X < ox + tile + buf) & (Y >= oy - buf) & (Y < oy + tile + buf)
            g, _ = _classify(pts, method, params, mask=m, origin=(ox, oy), noise=off)
            idx = np.nonzero(m)[0]
            inside = (X[idx] >= ox) & (X[idx] < ox + tile) & (Y[idx] >= oy) & (Y[idx] < oy + tile)
            g9[idx[inside]] = g[inside]
            seen[idx[inside]] += 1
    assert (seen == 1).all()
    diff = np.count_nonzero(g1 != g9)
    assert diff == 0, f"{method}: {diff} of {len(g1)} points change class between 1 and 9 chunks"


# -- options ----------------------------------------------------------------------------

def test_registry_and_published_defaults():
    resolve("smrf")  # loads the built-in methods
    assert set(FILTERS) | {"existing"} <= set(METHODS)
    s = resolve("smrf")
    assert (s.cell, s.slope, s.window, s.threshold, s.scalar) == (1.0, 0.15, 18.0, 0.5, 1.25)
    p = resolve("pmf")
    assert (p.cell, p.slope, p.initial_distance, p.max_distance, p.max_window_size) == (1.0, 1.0, 0.15, 2.5, 33.0)
    assert p.windows() == [3, 5, 9, 17, 33]
    c = resolve("csf")
    assert (c.cloth_resolution, c.rigidness, c.time_step, c.class_threshold) == (1.0, 3, 0.65, 0.5)
    for m in FILTERS:
        assert resolve(m).neighbourhood() > 0


@pytest.mark.parametrize("method", FILTERS)
def test_presets_and_single_override(method):
    m = METHODS[method]
    assert {"urban", "rural", "forest", "steep"} <= set(m.presets)
    for name, values in m.presets.items():
        p = resolve(method, name)
        for k, v in values.items():
            assert getattr(p, k) == v
    key, val = next(iter(m.presets["forest"].items()))
    if isinstance(val, bool):
        other = not val
    elif isinstance(val, int):
        other = val + 1 if val < 2 else val - 1
    else:
        other = val * 1.5
    p = resolve(method, "forest", {key: other})
    assert getattr(p, key) == other


def test_bad_options_name_the_field():
    with pytest.raises(OptionError) as e:
        resolve("smrf", None, {"slope": -1})
    assert e.value.field == "ground.slope"
    with pytest.raises(OptionError) as e:
        resolve("pmf", None, {"windw": 3})
    assert e.value.field == "ground.windw"
    with pytest.raises(OptionError) as e:
        resolve("csf", "desert")
    assert e.value.field == "ground.preset"
    with pytest.raises(OptionError) as e:
        resolve("kriging")
    assert e.value.field == "ground.method"


def test_existing_trusts_class_2():
    x = np.arange(5.0)
    cls = np.array([2, 1, 2, 6, 2], np.uint8)
    g = classify_ground(x, x, x, "existing", resolve("existing"), classification=cls)
    assert g.tolist() == [True, False, True, False, True]
    with pytest.raises(ValueError):
        classify_ground(x, x, x, "existing", resolve("existing"))


def test_non_last_returns_are_never_ground(urban):
    g, _ = _classify(urban, "smrf", resolve("smrf"))
    first_of_many = urban["return_number"] < urban["number_of_returns"]
    assert first_of_many.any()
    assert not np.any(g & first_of_many)


# -- scoring ----------------------------------------------------------------------------

def test_score_by_hand():
    ref = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0], bool)
    pred = np.array([1, 1, 1, 0, 1, 0, 0, 0, 0, 0], bool)
    s = score(pred, ref)
    assert s.type1 == pytest.approx(1 / 4)
    assert s.type2 == pytest.approx(1 / 6)
    assert s.total == pytest.approx(2 / 10)
    # po = 0.8, pe = (4·4 + 6·6) / 100 = 0.52
    assert s.kappa == pytest.approx((0.8 - 0.52) / (1 - 0.52))
    assert score(ref, ref).kappa == pytest.approx(1.0)


def test_octagon_morphology_matches_scipy_footprints():
    from scipy import ndimage

    from pointmill.workers.ground._raster import dilate, erode, octagon_parts, progressive_openings

    rng = np.random.default_rng(0)
    a = rng.normal(size=(60, 70))
    for r in (1, 2, 3, 5, 9):
        sq, di = octagon_parts(r)
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        fp = np.zeros((2 * r + 1, 2 * r + 1), bool)
        for dy in range(-sq, sq + 1):
            for dx in range(-sq, sq + 1):
                fp |= (np.abs(yy - dy) + np.abs(xx - dx)) <= di
        # the octagon is within one cell of the disk of radius r
        assert fp[xx ** 2 + yy ** 2 <= r * r].all()
        assert not (fp & (xx ** 2 + yy ** 2 > (r + 1) ** 2)).any()
        assert np.array_equal(dilate(a, r), ndimage.grey_dilation(a, footprint=fp, mode="constant", cval=-np.inf))
        assert np.array_equal(erode(a, r), ndimage.grey_erosion(a, footprint=fp, mode="constant", cval=np.inf))
    # progressive opening: a 9×9 block 5 m high on a gentle slope is an object, the slope is not
    yy, xx = np.mgrid[0:60, 0:60].astype(float)
    s = 0.1 * xx
    s[20:29, 30:39] += 5.0
    s[5, 5] = np.nan  # empty cells are ignored
    obj = progressive_openings(s, range(1, 8), [0.15 * k for k in range(1, 8)])
    assert obj[20:29, 30:39].all()
    assert obj.sum() == 81


def test_smrf_acceptance_is_pingels_elevation_threshold():
    """SMRF's last step is Pingel's rule |z − DEM| ≤ et + es·slope(DEM) (defaults 0.5 m, 1.25):
    on flat ground, points 0.3 m above it (grass, kerbs, the foot of a wall) are ground and
    points 0.7 m above it are not. This pins the published behaviour: it is why SMRF with
    its defaults accepts the vendor's 0–0.5 m low vegetation on the IGN urban tiles."""
    from pointmill.workers.ground.smrf import smrf

    g = np.arange(0.25, 60.0, 0.5)
    gx, gy = (a.ravel() for a in np.meshgrid(g, g))
    gz = 0.01 * np.sin(gx) * np.cos(gy)  # flat, a few mm of relief
    sel = (gx > 20) & (gx < 40) & (gy > 20) & (gy < 40)
    vx, vy = gx[sel] + 0.1, gy[sel] + 0.1
    x = np.concatenate([gx, vx, vx + 0.2])
    y = np.concatenate([gy, vy, vy])
    z = np.concatenate([gz, np.full(len(vx), 0.3), np.full(len(vx), 0.7)])
    ground = smrf(x, y, z, resolve("smrf"))
    n, m = len(gx), len(vx)
    assert ground[:n].all()
    assert ground[n:n + m].all()
    assert not ground[n + m:].any()


@pytest.mark.parametrize("preset", [None, "steep"])
def test_ptin_retests_only_changed_facets_without_changing_the_result(urban, monkeypatch, preset):
    """PTIN re-tests, after each batch insertion, only the candidates whose facet changed
    (or that lie outside the TIN); re-testing every candidate in every iteration (every
    triangle taken as new) must classify exactly the same points."""
    import importlib

    mod = importlib.import_module("pointmill.workers.ground.ptin")
    params = resolve("ptin", preset)
    fast, _ = _classify(urban, "ptin", params)
    monkeypatch.setattr(mod, "_new_triangles", lambda tri, nv0: np.ascontiguousarray(tri))
    full, _ = _classify(urban, "ptin", params)
    assert fast.sum() > 0.5 * urban["ground"].sum()
    assert np.array_equal(fast, full), np.count_nonzero(fast != full)
