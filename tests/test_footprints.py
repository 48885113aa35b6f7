"""Footprint polygons, their heights and minimum-area rectangles, GeoParquet export."""
from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
from shapely.geometry import box

from pointmill.workers.footprints import footprints, min_area_rectangle, read_geoparquet, write_geoparquet

CELL = 0.5


def raster(polys, heights, x0, y1, shape):
    h, w = shape
    xs = x0 + (np.arange(w) + 0.5) * CELL
    ys = y1 - (np.arange(h) + 0.5) * CELL
    gx, gy = np.meshgrid(xs, ys)
    out = np.zeros(shape)
    for p, z in zip(polys, heights):
        out[shapely.contains_xy(p, gx, gy)] = z
    return out


def scene():
    rect = shapely.affinity.rotate(box(10, 10, 40, 22), 30.0, origin=(25, 16))  # 30 × 12 m, long axis 30° from east
    court = box(50, 5, 80, 35).difference(box(60, 15, 70, 25))  # 30 × 30 m with a 10 × 10 m courtyard
    ell = shapely.union(box(10, 40, 40, 48), box(10, 40, 18, 70))  # L-shaped
    return [rect, court, ell]


def test_polygons_heights_and_rectangles():
    polys = scene()
    h = raster(polys, [12.0, 20.0, 6.0], 0.0, 80.0, (160, 180))
    h[100:102, 102:104] = 26.0  # a 1 m² tower on the courtyard block: max, mean and std see it
    h[5, 5] = np.nan  # no data is no building
    t = footprints(h, CELL, 1000.0, 2080.0)  # absolute coordinates: shifted by (1000, 2000)
    assert t.num_rows == 3
    geoms = shapely.from_wkb(np.asarray(t.column("geometry").to_pylist(), dtype=object))
    rows = t.to_pydict()
    # order: by first pixel (north first): the L (y up to 70), then the courtyard block (y 35), then the rectangle
    ell, court, rect = geoms
    # exact pixel-edge outlines: the polygon's area is the pixel area, the courtyard is a hole
    for g, a, p in zip(geoms, rows["area"], rows["pixels"]):
        assert g.is_valid and g.area == pytest.approx(a) and a == pytest.approx(p * CELL * CELL)
        assert g.exterior.is_ccw
    assert len(court.interiors) == 1 and court.area == pytest.approx(800.0)
    assert ell.area == pytest.approx(30 * 8 + 8 * 22) and len(ell.interiors) == 0
    shifted = [shapely.affinity.translate(p, 1000.0, 2000.0) for p in scene()]
    assert rect.symmetric_difference(shifted[0]).area < 0.06 * shifted[0].area
    assert court.bounds == pytest.approx(shifted[1].bounds)
    # heights
    assert rows["height_mean"][2] == pytest.approx(12.0) and rows["height_std"][2] == pytest.approx(0.0)
    n = rows["pixels"][1]
    assert rows["height_max"][1] == 26.0 and rows["height_min"][1] == 20.0 and rows["height_median"][1] == 20.0
    assert rows["height_mean"][1] == pytest.approx((20.0 * (n - 4) + 26.0 * 4) / n)
    assert rows["height_std"][1] == pytest.approx(math.sqrt(4 * (n - 4)) * 6.0 / n)
    # minimum-area rectangle of the convex hull: size and orientation of the rotated block
    assert rows["mbr_length"][2] == pytest.approx(30.0, abs=0.75)
    assert rows["mbr_width"][2] == pytest.approx(12.0, abs=0.75)
    assert rows["mbr_orientation_deg"][2] == pytest.approx(60.0, abs=2.0)  # 30° from east = 60° from north
    assert rows["mbr_length"][1] == pytest.approx(30.0) and rows["mbr_orientation_deg"][1] in (0.0, 90.0)
    assert rows["mbr_length"][0] == pytest.approx(30.0) and rows["mbr_width"][0] == pytest.approx(30.0)
    assert all(rows["complete"])
    # simplified outlines stay close and keep the hole
    ts = footprints(h, CELL, 1000.0, 2080.0, simplify=0.5)
    gs = shapely.from_wkb(np.asarray(ts.column("geometry").to_pylist(), dtype=object))
    assert len(shapely.get_coordinates(gs[2])) < len(shapely.get_coordinates(rect)) / 3
    assert gs[2].area == pytest.approx(rect.area, rel=0.02) and len(gs[1].interiors) == 1
    # min_area drops small regions
    assert footprints(h, CELL, 0.0, 80.0, min_area=500.0).num_rows == 1


def test_min_area_rectangle_orientation_convention():
    for az in (0.0, 20.0, 45.0, 90.0, 135.0, 170.0):
        # a 20 × 4 m bar whose long axis points az degrees clockwise from north
        bar = shapely.affinity.rotate(box(-2, -10, 2, 10), -az, origin=(0, 0))
        _, length, width, orient = min_area_rectangle([bar])
        assert length[0] == pytest.approx(20.0) and width[0] == pytest.approx(4.0)
        assert min(abs(orient[0] - az), 180 - abs(orient[0] - az)) < 1e-6


def test_tiles_export_each_building_once():
    tile, buf = 50.0, 20  # 100 px tiles, 20 px buffers
    polys = [box(42, 42, 58, 55), box(5, 5, 15, 15), box(70, 20, 90, 45)]
    big = raster(polys, [10.0, 5.0, 8.0], -buf * CELL, 2 * tile + buf * CELL, (200 + 2 * buf, 200 + 2 * buf))
    n = int(tile / CELL)
    seen = []
    for ti in range(2):
        for tj in range(2):
            r0, c0 = (1 - tj) * n, ti * n
            sub = big[r0:r0 + n + 2 * buf, c0:c0 + n + 2 * buf]
            x0, y1 = ti * tile - buf * CELL, (tj + 1) * tile + buf * CELL
            t = footprints(sub, CELL, x0, y1, tile=(slice(buf, buf + n), slice(buf, buf + n)))
            seen += shapely.from_wkb(np.asarray(t.column("geometry").to_pylist(), dtype=object)).tolist()
            assert all(t.column("complete").to_pylist())
    assert len(seen) == 3
    for p in polys:
        assert any(s.equals(p) for s in seen)


def test_geoparquet_round_trip(tmp_path):
    h = raster(scene(), [12.0, 20.0, 6.0], 0.0, 80.0, (160, 180))
    t = footprints(h, CELL, 770000.0, 6280080.0)
    path = write_geoparquet(t, tmp_path / "fp.parquet", crs="EPSG:2154")
    raw = pq.read_metadata(path).metadata[b"geo"]
    geo = json.loads(raw)
    assert geo["version"] == "1.0.0" and geo["primary_column"] == "geometry"
    col = geo["columns"]["geometry"]
    assert col["encoding"] == "WKB" and col["geometry_types"] == ["Polygon"]
    assert col["crs"]["id"] == {"authority": "EPSG", "code": 2154}
    expect = shapely.total_bounds([shapely.affinity.translate(p, 770000.0, 6280000.0) for p in scene()])
    assert col["bbox"] == pytest.approx(list(expect), abs=0.75)  # pixel outlines: within a pixel and a half
    t2, geoms, meta = read_geoparquet(path)
    assert meta == geo and t2.num_rows == 3
    assert t2.column("height_mean").to_pylist() == t.column("height_mean").to_pylist()
    orig = shapely.from_wkb(np.asarray(t.column("geometry").to_pylist(), dtype=object))
    assert all(a.equals(b) for a, b in zip(orig, geoms))
    empty = footprints(np.zeros((10, 10)), CELL, 0.0, 5.0)
    assert empty.num_rows == 0
    write_geoparquet(empty, tmp_path / "empty.parquet", crs="EPSG:2154")
    assert read_geoparquet(tmp_path / "empty.parquet")[0].num_rows == 0
