"""CRS assignment in the catalogue, STAC export and PDAL .vpc input."""
import json
from pathlib import Path

import laspy
import numpy as np
import pyproj
import pystac
import pytest

from pointmill.catalog.assign import assign_crs, canonical_crs_text
from pointmill.catalog.db import Catalog
from pointmill.catalog.errors import CatalogError, CRSError
from pointmill.catalog.scan import scan
from pointmill.catalog.stac import export_stac, export_vpc
from pointmill.catalog.vpc import read_vpc

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _write(path, crs, x0, y0, n=500, seed=0, size=100.0):
    rng = np.random.default_rng(seed)
    h = laspy.LasHeader(point_format=6, version="1.4")
    if crs is not None:
        h.add_crs(pyproj.CRS.from_user_input(crs))
    h.offsets = np.array([x0, y0, 0.0])
    h.scales = np.array([0.01, 0.01, 0.01])
    las = laspy.LasData(h)
    las.x = x0 + rng.uniform(0, size, n)
    las.y = y0 + rng.uniform(0, size, n)
    las.z = rng.uniform(100, 120, n)
    las.classification = np.full(n, 2, np.uint8)
    las.write(str(path))
    return path


@pytest.fixture
def mixed(tmp_path):
    d = tmp_path / "data"
    (d / "good").mkdir(parents=True)
    (d / "nocrs").mkdir()
    _write(d / "good" / "a.laz", "EPSG:25832", 500000, 5600000, seed=1)
    _write(d / "good" / "b.laz", "EPSG:25832", 500100, 5600000, seed=2)
    _write(d / "nocrs" / "c.laz", None, 500200, 5600000, seed=3)
    _write(d / "nocrs" / "d.laz", None, 500300, 5600000, seed=4)
    # wrong tag: geographic CRS on UTM metres
    _write(d / "good" / "wrong.laz", "EPSG:4326", 500400, 5600000, seed=5)
    cat = Catalog(tmp_path / "cat.sqlite")
    scan(cat, [d], threads=1)
    yield cat, d
    cat.close()


def _status(cat, path):
    return cat.by_path(str(Path(path).resolve()))


def test_quarantine_then_assign_glob_releases(mixed):
    cat, d = mixed
    assert _status(cat, d / "nocrs/c.laz").status == "quarantined"
    assert "no CRS" in _status(cat, d / "nocrs/c.laz").reason
    wrong = _status(cat, d / "good/wrong.laz")
    assert wrong.status == "quarantined" and "geographic" in wrong.reason
    before = cat.latest_scan()
    res = assign_crs(cat, str(d / "nocrs" / "*.laz"), "EPSG:25832")
    assert sorted(Path(p).name for p in res.assigned) == ["c.laz", "d.laz"]
    assert sorted(Path(p).name for p in res.released) == ["c.laz", "d.laz"]
    rec = _status(cat, d / "nocrs/c.laz")
    assert rec.status == "ok" and rec.assigned_crs == "EPSG:25832" and rec.effective_crs == "EPSG:25832"
    # the assignment is a change that --changed-since sees
    assert {Path(r.path).name for r in cat.changed_since(before)} == {"c.laz", "d.laz"}
    # and the R*Tree now finds the file
    lon, lat = pyproj.Transformer.from_crs(25832, 4326, always_xy=True).transform(500250, 5600050)
    assert rec.id in cat.query_lonlat((lon - 1e-4, lat - 1e-4, lon + 1e-4, lat + 1e-4))


def test_assignment_survives_rescan_and_can_be_cleared(mixed):
    cat, d = mixed
    assign_crs(cat, str(d / "good/wrong.laz"), "EPSG:25832")
    assert _status(cat, d / "good/wrong.laz").status == "ok"
    f = d / "good/wrong.laz"
    _write(f, "EPSG:4326", 500400, 5600000, seed=9)  # file rewritten: the rescan re-reads it
    scan(cat, [d], threads=1)
    rec = _status(cat, f)
    assert rec.status == "ok" and rec.assigned_crs == "EPSG:25832"
    res = assign_crs(cat, str(f), None)
    assert res.assigned == [rec.path]
    rec = _status(cat, f)
    assert rec.assigned_crs is None and rec.status == "quarantined" and "geographic" in rec.reason


def test_assignment_that_contradicts_coordinates_is_refused(mixed):
    cat, d = mixed
    res = assign_crs(cat, str(d / "nocrs/*.laz"), "EPSG:4326")
    assert res.assigned == [] and len(res.refused) == 2 and "geographic" in res.refused[0][1]
    assert _status(cat, d / "nocrs/c.laz").status == "quarantined"
    with pytest.raises(CatalogError, match="no catalogued file"):
        assign_crs(cat, str(d / "nowhere/*.laz"), "EPSG:25832")
    with pytest.raises(CRSError):
        assign_crs(cat, str(d / "nocrs/*.laz"), "EPSG:not-a-code")


def test_canonical_crs_text():
    assert canonical_crs_text("epsg:2154") == "EPSG:2154"
    assert canonical_crs_text("EPSG:2991+6360") == "EPSG:2991+6360"
    assert canonical_crs_text("+proj=utm +zone=32 +ellps=GRS80 +units=m").startswith("PROJCRS[")


def test_stac_export_round_trip(mixed, tmp_path):
    cat, d = mixed
    assign_crs(cat, str(d / "nocrs/*.laz"), "EPSG:25832")
    coll = export_stac(cat, tmp_path / "stac")
    back = pystac.read_file(str(tmp_path / "stac" / "collection.json"))
    items = {Path(it.assets["data"].href).name: it for it in back.get_items()}
    assert set(items) == {"a.laz", "b.laz", "c.laz", "d.laz"}  # wrong.laz stays quarantined
    it = items["c.laz"]
    assert it.properties["pc:count"] == 500 and it.properties["pc:type"] == "lidar"
    assert it.properties["pc:encoding"] == "application/vnd.laszip"
    assert {"X", "Y", "Z", "classification"} <= {s["name"] for s in it.properties["pc:schemas"]}
    assert it.properties["proj:code"] == "EPSG:25832"
    assert pyproj.CRS.from_wkt(it.properties["proj:wkt2"]).to_epsg() == 25832
    assert it.properties["pointmill:crs_source"] == "assigned"
    # footprint: lon/lat polygon containing the transformed native centre
    rec = _status(cat, d / "nocrs/c.laz")
    b = rec.bounds2d
    lon, lat = pyproj.Transformer.from_crs(25832, 4326, always_xy=True).transform((b[0] + b[2]) / 2, (b[1] + b[3]) / 2)
    assert it.bbox[0] < lon < it.bbox[2] and it.bbox[1] < lat < it.bbox[3]
    assert it.properties["proj:bbox"] == pytest.approx(list(rec.bounds))
    assert set(coll.stac_extensions) >= {"https://stac-extensions.github.io/pointcloud/v1.0.0/schema.json"}


def test_vpc_export_then_scan_it(mixed, tmp_path):
    cat, d = mixed
    n = export_vpc(cat, d / "all.vpc")
    assert n == 2
    entries = read_vpc(d / "all.vpc")
    assert sorted(Path(e.path).name for e in entries) == ["a.laz", "b.laz"]
    assert all(pyproj.CRS.from_user_input(e.crs).to_epsg() == 25832 for e in entries)
    with Catalog(tmp_path / "from_vpc.sqlite") as c2:
        res = scan(c2, [d / "all.vpc"], threads=1)
        assert len(res.added) == 2 and not res.quarantined


@pytest.mark.realdata
def test_read_pdal_vpc_and_scan_it(tmp_path):
    vpc = DATA / "lasr" / "bcts.vpc"
    if not vpc.exists():
        pytest.skip("sample data absent")
    entries = read_vpc(vpc)
    assert [Path(e.path).name for e in entries] == [f"bcts_{i}.laz" for i in range(1, 5)]
    assert [e.count for e in entries] == [531662, 823945, 887254, 591489]
    assert pyproj.CRS.from_user_input(entries[0].crs).sub_crs_list[0].to_epsg() == 3005
    with Catalog(tmp_path / "c.sqlite") as cat:
        res = scan(cat, [vpc], threads=2)
        assert len(res.added) == 4 and not res.quarantined
        recs = list(cat.files("ok"))
        assert sum(r.point_count for r in recs) == sum(e.count for e in entries)
        for r, e in zip(recs, entries):
            assert r.bounds == pytest.approx(e.bounds, abs=0.01)


def test_bad_vpc(tmp_path):
    p = tmp_path / "x.vpc"
    p.write_text(json.dumps({"type": "Feature"}))
    with pytest.raises(CatalogError, match="FeatureCollection"):
        read_vpc(p)
    p.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"id": "a", "properties": {}, "assets": {"data": {"href": "./missing.laz"}}}]}))
    with Catalog(tmp_path / "c.sqlite") as cat, pytest.raises(CatalogError, match="does not exist"):
        scan(cat, [p])


def test_cli_assign_crs_and_listing(mixed, capsys):
    from pointmill.service.cli import main

    cat, d = mixed
    cat.close()
    db = str(Path(cat.path))
    assert main(["catalog", "assign-crs", str(d / "nocrs" / "c.laz"), "EPSG:25832", "--db", db]) == 0
    assert main(["catalog", "list", "--db", db]) == 0
    out = capsys.readouterr().out
    line = next(l for l in out.splitlines() if l.endswith("c.laz"))
    assert line.startswith("ok") and "EPSG:25832 (assigned" in line
    assert main(["catalog", "assign-crs", str(d / "nocrs" / "d.laz"), "EPSG:4326", "--db", db]) == 1
