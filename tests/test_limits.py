"""Job limits (area, cells, tile and cell size, points per chunk), checked before any work, in
the library (generous) and the service (tighter); planning that streams: a national polygon
never costs one object per tile of its bounding box."""
from __future__ import annotations

import tracemalloc

import pytest
from fastapi.testclient import TestClient

from pointmill.catalog.db import Catalog
from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.catalog.scan import scan
from pointmill.service.api import create_app
from pointmill.service.config import ServiceLimits, load_settings
from pointmill.service.job import prepare_job
from pointmill.service.server import Service
from pointmill.service.spec import LIBRARY_LIMITS, JobSpec, Limits, SpecError
from pointmill.service.store import MemoryStore
from pointmill.testing.synthetic import DEFAULT_BOUNDS, write_scene

X0, Y0 = DEFAULT_BOUNDS[:2]


@pytest.fixture(scope="module")
def cat(tmp_path_factory):
    d = tmp_path_factory.mktemp("limits")
    _, paths = write_scene(d / "laz", seed=7, bounds=(X0, Y0, X0 + 100, Y0 + 100), density=4, tile=50)
    with Catalog(d / "cat.sqlite") as c:
        scan(c, [d / "laz"])
    return d


def spec(cat, **kw) -> JobSpec:
    d = {"catalog": str(cat / "cat.sqlite"), "output": str(cat / "o.zarr"), "crs": "EPSG:25832",
         "area": [X0, Y0, X0 + 100, Y0 + 100], "tile": 50.0, "cell": 1.0}
    d.update(kw)
    return JobSpec.parse(d)


def _fields(exc) -> set[str]:
    return {f for f, _ in exc.value.errors}


@pytest.mark.parametrize("kw, field", [
    ({"area": [0, 0, 1e7, 1e7]}, "area"),                       # 10^14 m²
    ({"cell": 0.001, "tile": 1.0}, "cell"),                     # under min_cell
    ({"tile": 20_000.0}, "tile"),                               # over max_tile
    ({"tile": 1000.0, "cell": 0.05}, "tile"),                   # 20,000 cells along a tile's side
    ({"area": [0, 0, 1e6, 1e6], "cell": 0.4, "tile": 100.0}, "cell"),  # area at the limit, too many cells
])
def test_service_limits_name_the_field(cat, kw, field):
    with pytest.raises(SpecError) as e:
        spec(cat, **kw).check_limits(ServiceLimits())
    assert field in _fields(e)


def test_library_limits_are_generous_but_real(cat):
    spec(cat, area=[0, 0, 1e6, 1e6], cell=0.5, tile=1000.0).check_limits(LIBRARY_LIMITS)  # a national job
    with pytest.raises(SpecError, match="100,000,000 km²"):
        spec(cat, area=[0, 0, 1e7, 1e7]).check_limits(LIBRARY_LIMITS)
    with pytest.raises(SpecError, match="under the limit of 0.01 m"):
        spec(cat, cell=0.001, tile=1.0).check_limits(LIBRARY_LIMITS)
    with pytest.raises(SpecError):  # the library path checks too
        prepare_job(spec(cat, cell=0.001, tile=1.0), create_output=False)
    prepare_job(spec(cat, cell=0.001, tile=1.0), create_output=False, limits=Limits(min_cell=0.001))  # raised


def test_catalogue_extent_is_checked_when_the_area_is_omitted(cat):
    with pytest.raises(SpecError) as e:
        prepare_job(spec(cat, area=None), create_output=False, limits=Limits(max_area=5000.0))
    assert _fields(e) == {"catalog"} and "over the limit of" in e.value.errors[0][1]


def test_points_per_chunk_are_estimated_from_the_catalogue(cat):
    p = prepare_job(spec(cat, tile=50.0, buffer=0.0, allow_seams=True), create_output=False)
    est, key = p.plan.max_points()
    # every file lies inside one 50 m tile (files are 50 m tiles too), so the estimate is exact
    per_tile = {}
    with Catalog(cat / "cat.sqlite", readonly=True) as c:
        for r in c.files("ok"):
            k = f"t_{int(r.bounds[0] // 50)}_{int(r.bounds[1] // 50)}"
            per_tile[k] = per_tile.get(k, 0) + r.point_count
    assert est == pytest.approx(max(per_tile.values()), rel=1e-9) and per_tile[key] == max(per_tile.values())
    with pytest.raises(SpecError, match="points fall in one chunk") as e:
        prepare_job(spec(cat), create_output=False, limits=Limits(max_points_per_chunk=1000))
    assert _fields(e) == {"tile"}


def test_keep_meeting_equals_the_per_tile_rule(cat):
    from shapely.geometry import Polygon, box

    from pointmill.catalog.plan import plan_chunks

    layout = MosaicLayout.covering(TileGrid(10.0, 1.0), (X0, Y0, X0 + 100, Y0 + 100))
    geom = Polygon([(X0 + 5, Y0 + 5), (X0 + 95, Y0 + 5), (X0 + 95, Y0 + 30), (X0 + 30, Y0 + 30), (X0 + 30, Y0 + 95),
                    (X0 + 5, Y0 + 95)])
    with Catalog(cat / "cat.sqlite", readonly=True) as c:
        plan = plan_chunks(c, layout, "EPSG:25832", 5.0)
    before = set(plan.tile_keys())
    plan.keep_meeting(geom)
    want = {t for t in before if box(*layout.grid.tile_bounds(*t)).intersects(geom)}
    assert set(plan.tile_keys()) == want and 0 < len(want) < len(before)
    assert [(t.ti, t.tj) for t in plan.tasks()] == sorted(want, key=lambda t: (t[1], t[0]))


def test_a_national_polygon_job_plans_in_bounded_memory(cat):
    """1000 km x 1000 km at 0.5 m (4·10^12 cells, 10^6 tiles of 1 km): the plan holds the tiles with
    data, not one object per tile of the bounding box (which took 145 s and 750 MB)."""
    x0, y0 = 0.0, 5.0e6
    poly = {"type": "Polygon", "coordinates": [[[x0, y0], [x0 + 1e6, y0], [x0 + 1e6, y0 + 1e6], [x0, y0 + 1e6],
                                                [x0, y0]]]}
    s = spec(cat, area=poly, tile=1000.0, cell=0.5)
    s.check_limits(ServiceLimits())
    tracemalloc.start()
    try:
        p = prepare_job(s, create_output=False, limits=ServiceLimits())
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert p.layout.shape == (2_000_000, 2_000_000) and p.total == 4  # the data sit on a corner of 4 tiles
    assert peak < 64 * 2**20, f"{peak / 2**20:.0f} MiB"


# -- the service -----------------------------------------------------------------------------------------
@pytest.fixture
def http(cat):
    svc = Service(load_settings(None, store=":memory:", auth=False, input_roots=[str(cat)],
                                output_roots=[str(cat)]), store=MemoryStore())
    with TestClient(create_app(svc, manage=False)) as c:
        yield svc, c


@pytest.mark.parametrize("kw, field", [({"area": [0, 0, 1e7, 1e7]}, "area"), ({"cell": 0.001, "tile": 1.0}, "cell")])
def test_service_refuses_oversized_jobs_at_submission(cat, http, kw, field):
    svc, c = http
    r = c.post("/jobs", json={**spec(cat).model_dump(mode="json"), **kw})
    assert r.status_code == 422 and field in {e["field"] for e in r.json()["errors"]}, r.text
    assert svc.store.list_jobs() == []


def test_service_estimates_points_per_chunk_at_submission(cat):
    svc = Service(load_settings(None, store=":memory:", auth=False, input_roots=[str(cat)], output_roots=[str(cat)],
                                limits={"max_points_per_chunk": 500}), store=MemoryStore())
    with pytest.raises(SpecError, match="points fall in one chunk") as e:
        svc.validate(spec(cat).model_dump(mode="json"))
    assert _fields(e) == {"tile"}
    svc.validate(spec(cat, tile=5.0, cell=1.0, buffer=0.0, allow_seams=True).model_dump(mode="json"))  # small chunks pass


def test_service_limits_from_the_config_file(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('store = ":memory:"\n[limits]\nmax_area = 2e12\n')
    s = load_settings(cfg)
    assert s.limits.max_area == 2e12 and s.limits.min_cell == ServiceLimits().min_cell  # the rest: service defaults
    assert ServiceLimits().max_area < LIBRARY_LIMITS.max_area
