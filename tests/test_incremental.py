"""Incremental updates: a rescan's changes → exactly the affected chunks → a mosaic equal to a full rebuild.

Scenes are small (50 m tiles, an explicit 15 m buffer) so that each test runs a full job, an
incremental job and a full rebuild in seconds; an incremental job equals a full rebuild for any
buffer, because every chunk depends only on the points in its buffered box.
"""
from __future__ import annotations

import json
import shutil
import time

import laspy
import numpy as np
import pytest
import zarr

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.cli import main
from pointmill.service.job import prepare_job, run_serial
from pointmill.service.spec import JobSpec, SpecError
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

TILE, BUFFER = 50.0, 15.0
LAYERS = ("dsm", "dtm", "chm", "dtm_filled")


def _spec(db, out, area, **kw) -> JobSpec:
    return JobSpec.parse({"catalog": str(db), "output": str(out), "crs": "EPSG:25832", "area": list(area),
                          "tile": TILE, "cell": 1.0, "buffer": BUFFER,
                          "allow_seams": True, **kw})


def _subset(pts: dict, m: np.ndarray) -> dict:
    return {k: v[m] for k, v in pts.items()}


def _write_one(scene, pts, dest, tmp):
    """Write ``pts`` (all inside one 75 m file tile) as the file ``dest``, replacing it if it exists."""
    (path,) = write_tiles(scene, pts, tmp, tile=75.0)
    time.sleep(0.01)  # a new mtime even on coarse clocks
    shutil.move(str(path), str(dest))
    return dest


def _extent(path) -> tuple[float, float, float, float]:
    """Where the file's points really are (read from the points, not from the catalogue)."""
    las = laspy.read(str(path))
    x, y = np.asarray(las.x), np.asarray(las.y)
    return float(x.min()), float(y.min()), float(x.max()), float(y.max())


def _tiles_meeting(extents, area) -> set[tuple[int, int]]:
    """Tiles of the job whose buffered box meets any extent: the expectation, derived independently."""
    out = set()
    for ti in range(int(area[0] // TILE), int(np.ceil(area[2] / TILE))):
        for tj in range(int(area[1] // TILE), int(np.ceil(area[3] / TILE))):
            bx0, by0 = ti * TILE - BUFFER, tj * TILE - BUFFER
            bx1, by1 = (ti + 1) * TILE + BUFFER, (tj + 1) * TILE + BUFFER
            if any(x0 < bx1 and x1 > bx0 and y0 < by1 and y1 > by0 for x0, y0, x1, y1 in extents):
                out.add((ti, tj))
    return out


def _mosaic(path) -> dict[str, np.ndarray]:
    """Every layer at every level: an incremental job must leave the overviews equal to a full rebuild."""
    from pointmill.workers.mosaic import Mosaic

    g = zarr.open_group(str(path), mode="r")
    out = {k: np.asarray(g[k][...]) for k in LAYERS}
    m = Mosaic.open(path)
    for k in LAYERS:
        for lv in m.levels(k)[1:]:
            out[f"{k}@{lv.level}"] = m.read(k, lv.level, masked=False).data
    return out


def _assert_equal(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k], equal_nan=True), \
            f"{k}: {int((~((a[k] == b[k]) | (np.isnan(a[k]) & np.isnan(b[k])))).sum())} cells differ"


def _plan_keys(capsys, job_toml, since) -> list[str]:
    capsys.readouterr()
    assert main(["plan", str(job_toml), "--changed-since", str(since)]) == 0
    out = capsys.readouterr()
    return [line.split()[0] for line in out.out.splitlines() if line.strip()]


def _job_toml(path, spec: JobSpec):
    d = spec.model_dump(mode="json", exclude_none=True)
    keep = ("catalog", "output", "crs", "area", "tile", "cell", "buffer", "allow_seams")
    path.write_text("".join(f"{k} = {json.dumps(d[k])}\n" for k in keep))
    return path


def test_two_changed_one_added_recomputes_exactly_the_affected_chunks(tmp_path, capsys):
    area = (499800.0, 5699850.0, 500000.0, 5700000.0)  # 4 × 3 tiles of 50 m
    scene = make_scene(seed=21, bounds=area, kind="urban")
    pts = sample_points(scene, density=8.0, seed=21)
    tiles = tmp_path / "tiles"
    write_tiles(scene, pts, tiles, tile=75.0)  # 6 files of 75 m: their edges are not the chunks'
    db = tmp_path / "cat.sqlite"
    with Catalog(db) as cat:
        first = scan(cat, [tiles])
    assert len(first.added) == 6 and not first.quarantined
    out = tmp_path / "mosaic.zarr"
    full = run_serial(_spec(db, out, area))
    assert len(full) == 12
    before = _mosaic(out)

    # A: the south-west file is delivered again with fewer points (its eastern 45 m cut away)
    a = tiles / "urban_6664_75998.laz"
    # B: the north-east file is re-flown (another sampling) over a new 4 m high 10 m x 10 m block
    b = tiles / "urban_6666_75999.laz"
    # C: a new file, a small patch of a second flight inside tile (9998, 113997)
    c = tiles / "a_patch.laz"  # sorts first: file order in the catalogue must not matter
    old = {a: _extent(a), b: _extent(b)}
    x, y = pts["x"], pts["y"]
    in_a = (np.floor(x / 75) == 6664) & (np.floor(y / 75) == 75998)
    _write_one(scene, _subset(pts, in_a & (x < 499830.0)), a, tmp_path / "w1")
    pts2 = sample_points(scene, density=8.0, seed=99)
    x2, y2 = pts2["x"], pts2["y"]
    in_b = (np.floor(x2 / 75) == 6666) & (np.floor(y2 / 75) == 75999)
    pb = _subset(pts2, in_b)
    block = (pb["x"] > 499975) & (pb["x"] < 499985) & (pb["y"] > 5699960) & (pb["y"] < 5699970)
    pb["z"] = pb["z"] + 4.0 * block
    assert block.sum() > 500
    _write_one(scene, pb, b, tmp_path / "w2")
    in_c = (x2 > 499920) & (x2 < 499930) & (y2 > 5699868) & (y2 < 5699882)
    _write_one(scene, _subset(pts2, in_c), c, tmp_path / "w3")

    with Catalog(db) as cat:
        res = scan(cat, [tiles])
        assert sorted(p.split("/")[-1] for p in res.changed) == [a.name, b.name]
        assert [p.split("/")[-1] for p in res.added] == [c.name] and res.unchanged == 4
        assert {cat.by_path(str(a)).point_count, cat.by_path(str(b)).point_count} == {int((in_a & (x < 499830)).sum()),
                                                                                   int(in_b.sum())}
    new = {a: _extent(a), b: _extent(b), c: _extent(c)}
    expected = _tiles_meeting(list(old.values()) + list(new.values()), area)
    only_old = expected - _tiles_meeting(list(new.values()), area)
    # the scenario is discriminating: tiles that only the cut-away part fed, and tiles never affected
    assert only_old == {(9997, 113997), (9997, 113998)}
    assert len(expected) == 9 and {(9999, 113997), (9996, 113999), (9997, 113999)} == \
        {(i, j) for i in range(9996, 10000) for j in range(113997, 114000)} - expected
    expected_keys = sorted(f"t_{i}_{j}" for i, j in expected)

    job = _job_toml(tmp_path / "job.toml", _spec(db, out, area))
    assert sorted(_plan_keys(capsys, job, first.scan_id)) == expected_keys
    # the scan before the latest is the default
    inc = _spec(db, out, area, mode="incremental")
    results = run_serial(inc)
    assert sorted(r.key for r in results) == expected_keys
    got = _mosaic(out)
    assert not np.array_equal(got["dsm"], before["dsm"], equal_nan=True)  # the update did change cells
    assert "dsm@2" in got and not np.array_equal(got["dsm@2"], before["dsm@2"], equal_nan=True)  # and overviews

    # a full rebuild from scratch on the new files: a new catalogue, a new mosaic
    db2 = tmp_path / "fresh.sqlite"
    with Catalog(db2) as cat:
        scan(cat, [tiles])
    run_serial(_spec(db2, tmp_path / "rebuilt.zarr", area))
    _assert_equal(got, _mosaic(tmp_path / "rebuilt.zarr"))
    # and nothing is affected since the latest scan
    with Catalog(db) as cat:
        latest = cat.latest_scan()
    assert _plan_keys(capsys, job, latest) == []


def test_removed_files_leave_no_stale_cells(tmp_path, capsys):
    area = (499800.0, 5699950.0, 500000.0, 5700000.0)  # a row of 4 tiles of 50 m
    scene = make_scene(seed=4, bounds=area, kind="flat")
    pts = sample_points(scene, density=8.0, seed=4)
    tiles = tmp_path / "tiles"
    paths = write_tiles(scene, pts, tiles, tile=50.0)
    assert [p.name for p in paths] == [f"flat_{i}_113999.laz" for i in range(9996, 10000)]
    db = tmp_path / "cat.sqlite"
    with Catalog(db) as cat:
        first = scan(cat, [tiles])
    out = tmp_path / "m.zarr"
    run_serial(_spec(db, out, area))
    gone = paths[2:]
    expected = _tiles_meeting([_extent(p) for p in gone], area)
    assert expected == {(9997, 113999), (9998, 113999), (9999, 113999)}
    for p in gone:
        p.unlink()
    with Catalog(db) as cat:
        res = scan(cat, [tiles])
        assert sorted(res.removed) == sorted(str(p) for p in gone)
        assert {f.path for f in cat.footprints_since(first.scan_id)} == {str(p) for p in gone}

    job = _job_toml(tmp_path / "job.toml", _spec(db, out, area))
    assert sorted(_plan_keys(capsys, job, first.scan_id)) == sorted(f"t_{i}_{j}" for i, j in expected)
    prepared = prepare_job(_spec(db, out, area, mode="incremental"), create_output=False)
    files = {t.key: len(t.files) for t in prepared.tasks()}
    assert files == {"t_9997_113999": 2, "t_9998_113999": 1, "t_9999_113999": 0}
    assert prepared.report_extras["incremental"] == {"changed_since": first.scan_id, "affected_tiles": 3}
    results = run_serial(_spec(db, out, area, mode="incremental"))
    assert {r.key: r.status for r in results}["t_9999_113999"] == "empty"
    got = _mosaic(out)
    assert np.isnan(got["dsm"][:, 150:]).all() and (got["dtm_filled"][:, 150:] == 255).all()
    assert np.isfinite(got["dsm"][:, :100]).mean() > 0.99

    db2 = tmp_path / "fresh.sqlite"
    with Catalog(db2) as cat:
        scan(cat, [tiles])
    run_serial(_spec(db2, tmp_path / "rebuilt.zarr", area))
    _assert_equal(got, _mosaic(tmp_path / "rebuilt.zarr"))


def test_incremental_keeps_the_mosaic_layout_and_options(tmp_path):
    area = (499800.0, 5699950.0, 499900.0, 5700000.0)
    scene = make_scene(seed=5, bounds=area, kind="flat")
    pts = sample_points(scene, density=2.0, seed=5)
    write_tiles(scene, pts, tmp_path / "tiles", tile=50.0)
    db = tmp_path / "cat.sqlite"
    with Catalog(db) as cat:
        scan(cat, [tmp_path / "tiles"])
    out = tmp_path / "m.zarr"
    with pytest.raises(SpecError, match="does not exist; run the job with mode = 'full' first"):
        prepare_job(_spec(db, out, area, mode="incremental"))
    prepare_job(_spec(db, out, area))  # creates the (empty) mosaic
    with pytest.raises(SpecError) as e:
        prepare_job(_spec(db, out, (499750.0, 5699950.0, 499900.0, 5700000.0), mode="incremental"))
    assert e.value.errors[0][0] == "area" and "keeps the mosaic's layout" in e.value.errors[0][1]
    assert "[9996, 113999, 9997, 113999]" in e.value.errors[0][1]
    with pytest.raises(SpecError) as e:
        prepare_job(_spec(db, out, area, mode="incremental", dtm={"max_edge": 5.0}))
    assert [f for f, _ in e.value.errors] == ["dtm"]
    with pytest.raises(SpecError) as e:
        prepare_job(_spec(db, out, area, mode="incremental", buffer=20.0))
    assert [f for f, _ in e.value.errors] == ["buffer"]
    # without an explicit area the catalogue's extent may have grown: the mosaic's layout is kept
    spec = JobSpec.parse({"catalog": str(db), "output": str(out), "crs": "EPSG:25832", "tile": TILE, "cell": 1.0,
                          "buffer": BUFFER, "allow_seams": True,
                          "mode": "incremental", "changed_since": 0})
    p = prepare_job(spec, create_output=False)
    assert (p.layout.ti0, p.layout.tj0, p.layout.ti1, p.layout.tj1) == (9996, 113999, 9997, 113999)
    assert {t.key for t in p.tasks()} == {"t_9996_113999", "t_9997_113999"}


def test_history_keeps_the_footprint_a_rescan_or_crs_assignment_replaced(tmp_path):
    from pointmill.catalog.assign import assign_crs
    from pointmill.catalog.plan import file_boxes_in

    from .test_catalog import block, write_las

    d = tmp_path / "in"
    d.mkdir()
    write_las(d / "f1.las", *block(500000, 5700000, size=50.0, n=200))
    write_las(d / "f2.las", *block(500100, 5700000, size=50.0, n=200, seed=1), crs="EPSG:25833")  # wrong tag
    write_las(d / "f3.las", *block(500200, 5700000, size=50.0, n=200, seed=2), crs=None)  # quarantined
    with Catalog(tmp_path / "c.sqlite") as cat:
        s1 = scan(cat, [d]).scan_id
        assert cat.footprints_since(s1) == []
        assign_crs(cat, str(d / "f2.las"), "EPSG:25832")
        assign_crs(cat, str(d / "f3.las"), "EPSG:25832")
        time.sleep(0.01)
        write_las(d / "f1.las", *block(500000, 5700060, size=30.0, n=100, seed=3))  # moved 60 m north
        s4 = scan(cat, [d]).scan_id
        fp = cat.footprints_since(s1)
        by = {(f.path.rsplit("/", 1)[-1], f.current): f for f in fp}
        # f1: new and old bounds; f2: its box under the new and under the replaced CRS; f3 had
        # never been usable, so only its current footprint counts
        assert sorted(by) == [("f1.las", False), ("f1.las", True), ("f2.las", False), ("f2.las", True),
                              ("f3.las", True)]
        assert by["f1.las", False].bounds2d[1] < 5700001 and by["f1.las", True].bounds2d[1] >= 5700060
        assert by["f1.las", False].scan_id == s4
        assert "UTM zone 33N" in by["f2.las", False].effective_crs
        boxes = file_boxes_in([by["f2.las", False], by["f2.las", True]], "EPSG:25832")
        assert abs(boxes[0, 0] - boxes[1, 0]) > 1e5  # the old tag put it in another place altogether
        # since the assignments, only f1's move is left
        assert {f.path.rsplit("/", 1)[-1] for f in cat.footprints_since(s4 - 1)} == {"f1.las"}
        assert cat.footprints_since(s4) == []
