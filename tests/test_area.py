"""The job area, parsed in one place (service/area.py) for submission and planning."""
from __future__ import annotations

import pytest
from pyproj import Transformer

from pointmill.catalog.grid import TileGrid
from pointmill.service.area import job_area
from pointmill.service.spec import JobSpec, SpecError

BASE = {"catalog": "c.sqlite", "output": "o.zarr", "crs": "EPSG:25832"}


def test_no_area_means_the_catalogue_extent():
    assert job_area(JobSpec.parse(BASE)) is None


def test_box_is_in_the_mosaic_crs_and_meets_every_covering_tile():
    a = job_area(JobSpec.parse({**BASE, "area": [500000, 5700000, 500250, 5700100]}))
    assert a.bbox == (500000.0, 5700000.0, 500250.0, 5700100.0) and a.crs == "EPSG:25832"
    assert a.in_crs("EPSG:25832").bbox == a.bbox
    assert a.tiles(TileGrid(100.0, 1.0)) is None  # a plain box: the whole covering layout
    w, s, e, n = a.lonlat_bounds()
    lon, lat = Transformer.from_crs("EPSG:25832", "EPSG:4326", always_xy=True).transform(500125.0, 5700050.0)
    assert w < lon < e and s < lat < n and 0 < e - w < 0.01 and 0 < n - s < 0.01


def test_polygon_in_another_crs_is_carried_into_the_mosaic_crs_and_selects_the_tiles_it_meets():
    to_ll = Transformer.from_crs("EPSG:25832", "EPSG:4326", always_xy=True)
    # a triangle over 3 x 3 tiles of 100 m: x + y <= 250 m from the lower-left corner
    corners = [(500005.0, 5700005.0), (500245.0, 5700005.0), (500005.0, 5700245.0)]
    ring = [list(to_ll.transform(x, y)) for x, y in corners]
    poly = {"type": "Polygon", "coordinates": [ring + [ring[0]]], "crs": "EPSG:4326"}
    a = job_area(JobSpec.parse({**BASE, "area": poly}))
    assert a.crs == "EPSG:4326"
    m = a.in_crs("EPSG:25832")
    assert m.bbox == pytest.approx((500005.0, 5700005.0, 500245.0, 5700245.0), abs=1e-6)
    # tiles whose lower-left corner is past the hypotenuse are left out: 6 of the 9
    tiles = m.tiles(TileGrid(100.0, 1.0))
    assert tiles == {(5000 + i, 57000 + j) for i in range(3) for j in range(3) if i + j <= 2}


def test_unreadable_geojson_is_refused_naming_the_area():
    with pytest.raises(SpecError) as e:  # refused when the spec is parsed, before any area is built
        JobSpec.parse({**BASE, "area": {"type": "Polygon", "coordinates": [[[0, 0], [1]]]}})
    assert [f for f, _ in e.value.errors] == ["area"]
