"""Catalogue: header-only scans, quarantine, rescans, R*Tree queries, planning."""
from __future__ import annotations

import os
import time

import laspy
import numpy as np
import pytest
from pyproj import CRS

from pointmill.catalog.db import Catalog
from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.catalog.errors import GridError
from pointmill.catalog.plan import file_boxes_in, plan_chunks
from pointmill.catalog.scan import scan


def write_las(path, x, y, z, crs="EPSG:25832", point_format=6, version="1.4"):
    hdr = laspy.LasHeader(point_format=point_format, version=version)
    hdr.offsets = [np.floor(x.min()), np.floor(y.min()), 0.0]
    hdr.scales = [0.001, 0.001, 0.001]
    if crs:
        hdr.add_crs(CRS.from_user_input(crs))
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = x, y, z
    las.write(str(path))
    return path


def block(x0, y0, size=100.0, n=500, seed=0):
    rng = np.random.default_rng(seed)
    return x0 + rng.uniform(0, size, n), y0 + rng.uniform(0, size, n), rng.uniform(10, 20, n)


def test_grid_rejects_cell_not_dividing_tile():
    with pytest.raises(GridError, match="not a whole multiple"):
        TileGrid(500.0, 0.7)
    g = TileGrid(500.0, 0.5)
    lay = MosaicLayout.covering(g, (499990.0, 5699990.0, 500010.0, 5700010.0))
    assert (lay.ti0, lay.tj0, lay.ti1, lay.tj1) == (999, 11399, 1000, 11400)
    assert lay.shape == (2000, 2000)
    assert lay.transform == (0.5, 0.0, 499500.0, 0.0, -0.5, 5700500.0)
    rs, cs = lay.tile_slices(1000, 11400)  # north-east tile: top rows, right columns
    assert (rs.start, cs.start) == (0, 1000)


def test_scan_records_headers_and_quarantines_bad_files(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    write_las(d / "a.las", *block(500000, 5700000))
    write_las(d / "b.laz", *block(500100, 5700000, seed=1))
    write_las(d / "nocrs.las", *block(500200, 5700000, seed=2), crs=None)
    (d / "broken.laz").write_bytes(b"LASF" + np.random.default_rng(5).bytes(300))  # seeded: a test is deterministic
    (d / "empty.las").write_bytes(b"")
    with Catalog(tmp_path / "c.sqlite") as cat:
        res = scan(cat, [d])
        assert len(res.added) == 5
        q = dict(res.quarantined)
        assert set(q) == {str(d / "broken.laz"), str(d / "empty.las"), str(d / "nocrs.las")}
        assert "unreadable" in q[str(d / "broken.laz")]
        assert "CRS" in q[str(d / "nocrs.las")] or "crs" in q[str(d / "nocrs.las")].lower()
        a = cat.by_path(str(d / "a.las"))
        assert a.status == "ok" and a.point_count == 500 and a.point_format == 6 and a.version == "1.4"
        assert a.crs_epsg == 25832 and "UTM zone 32N" in a.crs_wkt
        assert a.scale == (0.001, 0.001, 0.001)
        assert 500000 <= a.bounds[0] < a.bounds[3] <= 500100
        # R*Tree query in lon/lat finds a and b but not the quarantined file
        ids = cat.query_lonlat((8.9, 51.0, 9.1, 52.0))
        assert {cat.get(i).path for i in ids} == {str(d / "a.las"), str(d / "b.laz")}


def test_a_header_counting_more_vlrs_than_the_file_holds_is_quarantined_before_laspy_reads_them(tmp_path):
    """laspy reads as many VLRs as the header counts, past the end of the file: 1.5e9 of them in
    a 304-byte file of random bytes took minutes and 14 GB before failing (it crashed a test
    process). The scan checks the counts against the file size first."""
    import struct

    for name, field, count in (("vlrs.las", 100, 1_500_000_000), ("evlrs.las", 243, 2_000_000_000)):
        p = write_las(tmp_path / name, *block(500000, 5700000))
        raw = bytearray(p.read_bytes())
        struct.pack_into("<I", raw, field, count)
        p.write_bytes(bytes(raw))
    with Catalog(tmp_path / "c.sqlite") as cat:
        q = dict(scan(cat, [tmp_path]).quarantined)
    size = (tmp_path / "vlrs.las").stat().st_size
    assert q[str(tmp_path / "vlrs.las")].startswith(
        f"unreadable header: ValueError: the header counts 1500000000 VLRs, but the {size}-byte file has room for ")
    assert "the header counts 2000000000 EVLRs from byte" in q[str(tmp_path / "evlrs.las")]


def test_assume_crs_fills_in_missing_crs(tmp_path):
    write_las(tmp_path / "nocrs.las", *block(500200, 5700000), crs=None)
    with Catalog(tmp_path / "c.sqlite") as cat:
        res = scan(cat, [tmp_path / "nocrs.las"], assume_crs="EPSG:25832")
        assert not res.quarantined
        r = cat.by_path(str(tmp_path / "nocrs.las"))
        assert r.status == "ok" and r.crs_source == "assumed" and r.crs_epsg == 25832


def test_rescan_reads_only_new_or_changed_files(tmp_path, monkeypatch):
    d = tmp_path / "in"
    d.mkdir()
    for i in range(3):
        write_las(d / f"t{i}.las", *block(500000 + 100 * i, 5700000, seed=i))
    with Catalog(tmp_path / "c.sqlite") as cat:
        scan(cat, [d])
        import pointmill.catalog.scan as cs

        reads = []
        real = cs.read_header_record
        monkeypatch.setattr(cs, "read_header_record", lambda p, *a, **k: reads.append(p.name) or real(p, *a, **k))
        res = scan(cat, [d])
        assert reads == [] and res.unchanged == 3
        time.sleep(0.01)
        write_las(d / "t1.las", *block(500100, 5700000, n=800, seed=9))
        write_las(d / "t3.las", *block(500300, 5700000, seed=3))
        (d / "t0.las").unlink()
        res = scan(cat, [d])
        assert sorted(reads) == ["t1.las", "t3.las"]
        assert [os.path.basename(p) for p in res.changed] == ["t1.las"]
        assert [os.path.basename(p) for p in res.added] == ["t3.las"]
        assert [os.path.basename(p) for p in res.removed] == ["t0.las"]
        assert cat.by_path(str(d / "t1.las")).point_count == 800
        assert cat.by_path(str(d / "t0.las")).status == "removed"
        changed = {os.path.basename(r.path) for r in cat.changed_since(res.scan_id - 1)}
        assert changed == {"t0.las", "t1.las", "t3.las"}


def test_plan_lists_files_per_buffered_tile(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    # four 100 m files on a 2 × 2 grid
    for i in range(2):
        for j in range(2):
            write_las(d / f"f{i}{j}.las", *block(500000 + 100 * i, 5700000 + 100 * j, seed=i * 2 + j))
    with Catalog(tmp_path / "c.sqlite") as cat:
        scan(cat, [d])
        lay = MosaicLayout.covering(TileGrid(100.0, 1.0), (500000, 5700000, 500200, 5700200))
        plan = plan_chunks(cat, lay, "EPSG:25832", buffer=10.0)
        tasks = list(plan.tasks())
        assert plan.total == len(tasks) == 4
        for t in tasks:  # a 10 m buffer reaches every neighbour of a 2 × 2 block
            assert len(t.files) == 4
            assert t.bounds == (t.tile_bounds[0] - 10, t.tile_bounds[1] - 10, t.tile_bounds[2] + 10,
                                t.tile_bounds[3] + 10)
        plan0 = plan_chunks(cat, MosaicLayout.covering(TileGrid(50.0, 1.0), (500000, 5700000, 500200, 5700200)),
                            "EPSG:25832", buffer=0.0)
        t = {x.key: x for x in plan0.tasks()}
        # without a buffer, tile (10000, 114000) (x 500000-500050) sees f00 only
        assert [os.path.basename(f.path) for f in t["t_10000_114000"].files] == ["f00.las"]


def test_plan_densifies_edges_across_crs():
    """A box's edges bow when reprojected: corners alone would miss part of the footprint."""
    from pointmill.catalog.db import FileRecord

    wkt = CRS.from_epsg(4326).to_wkt()
    rec = FileRecord(1, "x", 0, 0, None, 1, 6, "1.4", (1, 1, 1), (0, 0, 0), (5.0, 50.0, 0, 11.0, 54.0, 0), False,
                     wkt, 4326, "wkt-vlr", None, "ok", None, (), 1, 1, None)
    box = file_boxes_in([rec], "EPSG:25832")[0]
    from pyproj import Transformer

    tr = Transformer.from_crs(4326, 25832, always_xy=True)
    cx, cy = tr.transform([5, 11, 11, 5], [50, 50, 54, 54])
    # parallels sag towards the central meridian in UTM: the southern edge's middle lies
    # south of both its corners, so a corners-only box would cut it off
    mid_x, mid_y = tr.transform(9.0, 50.0)
    assert min(cy) - mid_y > 1000.0      # corners alone miss more than a kilometre
    assert box[1] <= mid_y + 10.0        # 21 samples per edge get within metres
    assert box[0] <= min(cx) and box[2] >= max(cx)
