"""``method = "auto"``: SMRF whose parameter set follows the terrain, cell by cell; its rule in
closed form, its limits (one set everywhere), its accuracy and its seam-free chunking."""
from __future__ import annotations

import numpy as np
import pytest

from pointmill.catalog.errors import OptionError
from pointmill.workers.ground import classify_ground, resolve
from pointmill.workers.ground.auto import AutoParams, smrf_pass, steep_cells
from pointmill.workers.ground.evaluate import score
from pointmill.workers.ground.smrf import candidates
from pointmill.workers.noise import NoiseParams, classify_noise
from tests.test_ground import ORIGIN, _classify, _scene


OFF = NoiseParams(enabled=False)


def _clean(pts):
    """The scene without the noise stage's noise (the auto rule is then read on the same points)."""
    noise = classify_noise(pts["x"] - ORIGIN[0], pts["y"] - ORIGIN[1], pts["z"])
    return {k: v[~noise] for k, v in pts.items()}


@pytest.fixture(scope="module")
def steep():
    return _clean(_scene("steep", density=3.0))


@pytest.fixture(scope="module")
def urban_scene():
    return _clean(_scene("urban"))


def _steep_mask(pts, params, origin=ORIGIN):
    """Per point: whether the auto rule takes the steep pass's verdict there."""
    x, y, z = pts["x"] - origin[0], pts["y"] - origin[1], pts["z"]
    cand = candidates(len(x), pts["return_number"], pts["number_of_returns"])
    grid, _, dem, slope = smrf_pass(x, y, z, params.smrf_params("steep"), cand, origin)
    return steep_cells(dem, slope, params.terrain_slope, params.radius_cells(), grid.row, grid.col)


def test_terrain_rule_in_closed_form():
    """A cell is steep when at least half of the DEM cells of its (2r+1)² square slope more than
    the threshold: with the east part of a grid steep (from column 40), that is every column
    ≥ 40 away from the edges; cells without DEM do not count, and a square with no DEM is flat."""
    nr, nc, r = 50, 90, 5
    dem = np.zeros((nr, nc))
    slope = np.zeros((nr, nc))
    slope[:, 40:] = 0.3
    rows, cols = (a.ravel() for a in np.mgrid[0:nr, 0:nc])
    st = steep_cells(dem, slope, 0.25, r, rows, cols).reshape(nr, nc)
    assert st[:, 40:].all()
    assert not st[:, :40].any()
    # the per-cell form (broadcast indices, as auto uses on dense data) is the same integers
    assert np.array_equal(steep_cells(dem, slope, 0.25, r, np.arange(nr)[:, None], np.arange(nc)[None, :]), st)
    assert not steep_cells(dem, slope, 0.3, r, rows, cols).any()  # "more than" the threshold
    # without DEM west of column 38, only DEM cells count: column 36's square holds 4 DEM
    # cells a row (38..41), 2 of them steep (40, 41), so it is steep; column 35's holds 3, 1 steep
    dem[:, :38] = np.nan
    st = steep_cells(dem, slope, 0.25, r, rows, cols).reshape(nr, nc)
    assert st[:, 36:].all() and not st[:, :36].any()
    # a mixed square, counted by hand: 3 of 5 columns steep in a 1-cell-high strip
    s1 = np.array([[0.0, 0.0, 0.3, 0.3, 0.3]])
    assert steep_cells(np.zeros((1, 5)), s1, 0.25, 2, np.array([0]), np.array([2])).tolist() == [True]
    s1[0, 2] = 0.0
    assert steep_cells(np.zeros((1, 5)), s1, 0.25, 2, np.array([0]), np.array([2])).tolist() == [False]


def test_one_set_everywhere_is_plain_smrf(steep):
    """Where the rule never (or always) calls the terrain steep, auto is SMRF with the flat (or
    the steep) set, point for point."""
    base = resolve("auto")
    never = base.model_copy(update={"terrain_slope": 10.0})
    always = base.model_copy(update={"terrain_slope": 1e-9, "terrain_radius": 0.0})
    g_never, _ = _classify(steep, "auto", never, noise=OFF)
    g_always, _ = _classify(steep, "auto", always, noise=OFF)
    g_flat, _ = _classify(steep, "smrf", base.smrf_params("flat"), noise=OFF)
    g_steep, _ = _classify(steep, "smrf", base.smrf_params("steep"), noise=OFF)
    assert np.array_equal(g_never, g_flat)
    st = _steep_mask(steep, always)  # every cell whose DEM slopes at all (not the data's edge)
    assert st.mean() > 0.95
    assert np.array_equal(g_always, np.where(st, g_steep, g_flat))
    assert np.count_nonzero(g_flat != g_steep) > 100  # the two sets differ on this scene


def test_auto_follows_the_terrain(steep, urban_scene):
    """On steep synthetic terrain part of the scene is steep by the rule; there auto takes the
    steeper slope threshold, so it rejects no more true ground than the urban preset (its flat
    set) and meets the steep-forest bounds of the other filters (on this scene urban loses
    almost no ground: 4.49 % total, auto 4.58 %). On the rolling urban scene (≤ 10°) it is the
    urban preset, point for point."""
    p = resolve("auto")
    st = _steep_mask(steep, p)
    assert 0.1 < st.mean() < 0.9, st.mean()
    g_auto, _ = _classify(steep, "auto", p, noise=OFF)
    g_urban, _ = _classify(steep, "smrf", resolve("smrf", "urban"), noise=OFF)
    s_auto, s_urban = score(g_auto, steep["ground"]), score(g_urban, steep["ground"])
    assert s_auto.type1 <= s_urban.type1, (s_auto, s_urban)
    assert s_auto.total <= 0.05 and s_auto.kappa >= 0.88, s_auto
    assert not _steep_mask(urban_scene, p).any()
    g_auto, _ = _classify(urban_scene, "auto", p, noise=OFF)
    g_urban, _ = _classify(urban_scene, "smrf", resolve("smrf", "urban"), noise=OFF)
    assert np.array_equal(g_auto, g_urban)


def _chunked(pts, params, tile, n):
    """Ground mask from one chunk, and from n × n chunks buffered by the neighbourhood."""
    buf = params.neighbourhood()
    g1, _ = _classify(pts, "auto", params, noise=OFF)
    gn = np.zeros_like(g1)
    seen = np.zeros(len(g1), int)
    X, Y = pts["x"], pts["y"]
    for i in range(n):
        for j in range(n):
            ox, oy = ORIGIN[0] + i * tile, ORIGIN[1] + j * tile
            m = (X >= ox - buf) & (X < ox + tile + buf) & (Y >= oy - buf) & (Y < oy + tile + buf)
            g, _ = _classify(pts, "auto", params, mask=m, origin=(ox, oy), noise=OFF)
            idx = np.nonzero(m)[0]
            inside = (X[idx] >= ox) & (X[idx] < ox + tile) & (Y[idx] >= oy) & (Y[idx] < oy + tile)
            gn[idx[inside]] = g[inside]
            seen[idx[inside]] += 1
    assert (seen == 1).all()
    return g1, gn


@pytest.mark.parametrize("params,tile,n", [
    pytest.param({}, 100.0, 4, marks=pytest.mark.slow),  # the defaults (115 m neighbourhood): 1 chunk vs 16
    # 63 m, 1 vs 16 chunks: without the rule's 40 m in the buffer 15 points change class
    ({"flat_window": 8.0, "steep_window": 6.0, "terrain_radius": 40.0}, 75.0, 4),
])
def test_one_chunk_equals_many_on_steep_terrain(params, tile, n):
    """Seam-free: on steep terrain where the rule switches sets, one chunk and n × n chunks
    (each buffered by auto's neighbourhood) give every point the same class."""
    pts = _clean(_scene("steep", size=n * tile, density=1.0 if not params else 2.0, seed=5))
    p = resolve("auto", None, params)
    st = _steep_mask(pts, p)
    assert 0.05 < st.mean() < 0.95, st.mean()  # both sets are in use
    g1, gn = _chunked(pts, p, tile, n)
    assert g1.sum() > 0.3 * len(g1)
    diff = np.count_nonzero(g1 != gn)
    assert diff == 0, f"{diff} of {len(g1)} points change class between 1 and {n * n} chunks"


def test_options_and_neighbourhood():
    p = resolve("auto")
    assert isinstance(p, AutoParams)
    f, s = p.smrf_params("flat"), p.smrf_params("steep")
    assert (f.slope, f.window, f.threshold, f.scalar) == (p.flat_slope, p.flat_window, p.flat_threshold,
                                                          p.flat_scalar)
    assert (s.slope, s.window, s.threshold, s.scalar) == (p.steep_slope, p.steep_window, p.steep_threshold,
                                                          p.steep_scalar)
    # the steep pass's reach plus the rule's square, or the flat pass's reach
    assert p.neighbourhood() == max(f.neighbourhood(), s.neighbourhood() + np.ceil(p.terrain_radius / p.cell))
    q = resolve("auto", None, {"flat_window": 5.0, "terrain_radius": 40.0})
    assert q.neighbourhood() == q.smrf_params("steep").neighbourhood() + 40.0
    with pytest.raises(OptionError) as e:
        resolve("auto", None, {"terrain_slope": -0.1})
    assert e.value.field == "ground.terrain_slope"
    with pytest.raises(OptionError) as e:
        resolve("auto", "urban")
    assert e.value.field == "ground.preset"


def test_stage_and_job_spec_accept_auto(tmp_path):
    from pointmill.service.spec import JobSpec, SpecError
    from pointmill.workers.stages.ground import GroundStage

    base = {"catalog": str(tmp_path / "c.sqlite"), "output": str(tmp_path / "m.zarr"), "crs": "EPSG:2154"}
    spec = JobSpec.parse({**base, "ground": {"method": "auto", "terrain_radius": 15}})
    (g,) = [st for st in spec.stages if st.type == "ground"]
    assert g.method == "auto" and g.params.terrain_radius == 15.0
    with pytest.raises(SpecError) as e:
        JobSpec.parse({**base, "ground": {"method": "auto", "terrain_slop": 0.1}})
    assert "ground.terrain_slop" in str(e.value) and "did you mean 'terrain_slope'" in str(e.value)
    with pytest.raises(SpecError) as e:
        JobSpec.parse({**base, "ground": {"method": "autp"}})
    assert "did you mean 'auto'" in str(e.value)

    st = GroundStage.model_validate({"method": "auto", "terrain_radius": 15.0})
    assert st.params.terrain_radius == 15.0
    assert st.neighbourhood() == st.params.neighbourhood()
    assert st.binning_cells() == (1.0,)
    assert st.canonical()["method"] == "auto"
    with pytest.raises(Exception) as e:
        GroundStage.model_validate({"method": "auto", "terrain_slop": 0.2})
    assert "terrain_slop" in str(e.value)


def test_empty_and_first_returns():
    e = np.zeros(0)
    assert classify_ground(e, e, e, "auto", resolve("auto")).shape == (0,)
    x = np.arange(10.0)
    g = classify_ground(x, x, x, "auto", resolve("auto"), return_number=np.ones(10, int),
                        number_of_returns=np.full(10, 2))
    assert not g.any()
