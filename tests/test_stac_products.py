"""STAC for the products: acquisition dates from the LAS headers (recorded at scan time, migration-safe),
items for mosaics and exports with the raster and projection extensions, a collection linked to the
catalogue's STAC."""
from __future__ import annotations

import datetime as dt
import json
import sqlite3

import laspy
import numpy as np
import pystac
import pytest

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import acquisition_dates, gps_to_unix, scan
from pointmill.catalog.stac import export_stac, export_vpc
from pointmill.service.export import export
from pointmill.service.job import run_serial
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

from .test_catalog import block, write_las

AREA = (499900.0, 5699900.0, 500000.0, 5700000.0)


def _utc(t):
    return dt.datetime.fromtimestamp(t, tz=dt.timezone.utc)


def test_adjusted_gps_time_to_utc():
    # adjusted standard GPS time 0 is GPS second 1e9: 2011-09-14T01:46:40 GPS, 15 leap seconds ahead of UTC
    assert _utc(gps_to_unix(0.0)) == dt.datetime(2011, 9, 14, 1, 46, 25, tzinfo=dt.timezone.utc)
    # after 2017-01-01 GPS is 18 s ahead
    t = dt.datetime(2023, 6, 1, tzinfo=dt.timezone.utc).timestamp()
    assert gps_to_unix(t - 315964800.0 - 1e9 + 18.0) == pytest.approx(t)


def _dated(path, day: dt.date):
    las = laspy.read(str(path))
    las.header.creation_date = day
    las.write(str(path))
    return path


def test_scan_records_the_header_dates_and_stac_uses_them(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    _dated(write_las(d / "a.las", *block(500000, 5700000, size=50.0, n=100)), dt.date(2021, 5, 3))
    _dated(write_las(d / "b.las", *block(500100, 5700000, size=50.0, n=100, seed=1)), dt.date(2021, 5, 9))
    with Catalog(tmp_path / "c.sqlite") as cat:
        scan(cat, [d])
        acq = {cat.get(i).path.rsplit("/", 1)[-1]: v for i, v in cat.acquisition().items()}
        assert _utc(acq["a.las"][0]).date() == dt.date(2021, 5, 3) and acq["a.las"][2] == "LAS header creation date"
        coll = export_stac(cat, tmp_path / "stac")
        export_vpc(cat, tmp_path / "all.vpc")
    days = sorted(it.datetime.date() for it in coll.get_items())
    assert days == [dt.date(2021, 5, 3), dt.date(2021, 5, 9)]
    assert coll.extent.temporal.intervals[0][0].date() == dt.date(2021, 5, 3)
    vpc = json.loads((tmp_path / "all.vpc").read_text())
    assert sorted(f["properties"]["datetime"][:10] for f in vpc["features"]) == ["2021-05-03", "2021-05-09"]


def test_old_catalogues_migrate_and_backfill_without_marking_files_changed(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    _dated(write_las(d / "a.las", *block(500000, 5700000, size=50.0, n=100)), dt.date(2020, 2, 29))
    db = tmp_path / "c.sqlite"
    with Catalog(db) as cat:
        first = scan(cat, [d]).scan_id
    con = sqlite3.connect(db)  # as an older pointmill left it: no acquisition columns
    for c in ("acquired_start", "acquired_end", "acquired_source"):
        con.execute(f"ALTER TABLE files DROP COLUMN {c}")
    con.commit()
    con.close()
    with Catalog(db, readonly=True) as cat:  # read-only: works, knows no dates
        assert cat.acquisition() == {} and len(list(cat.files())) == 1
    with Catalog(db) as cat:  # writable: the columns come back empty ...
        assert cat.acquisition() == {}
        second = scan(cat, [d])  # ... and a rescan reads the dates of unchanged files once
        assert second.unchanged == 1 and not second.changed
        (v,) = cat.acquisition().values()
        assert _utc(v[0]).date() == dt.date(2020, 2, 29)
        assert cat.footprints_since(first) == []  # no incremental job recomputes anything for it


def test_copc_gps_range_is_the_acquisition_period():
    from laspy.copc import CopcInfoVlr

    info = CopcInfoVlr()  # a COPC info VLR as laspy parses it: adjusted standard GPS times
    info.gps_min, info.gps_max = 3.0e8, 3.0e8 + 7200.0
    hdr = laspy.LasHeader(point_format=6, version="1.4")
    hdr.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    hdr.vlrs.append(info)
    start, end, source = acquisition_dates(hdr)
    assert source == "GPS time (COPC info)" and end - start == pytest.approx(7200.0)
    # GPS second 1.3e9 (2021), 18 leap seconds
    gps_epoch = dt.datetime(1980, 1, 6, tzinfo=dt.timezone.utc)
    assert _utc(start) == gps_epoch + dt.timedelta(seconds=1.3e9 - 18)


@pytest.fixture(scope="module")
def dated_mosaic(tmp_path_factory):
    root = tmp_path_factory.mktemp("stacp")
    scene = make_scene(seed=3, bounds=AREA, kind="flat")
    pts = sample_points(scene, density=2.0, seed=3)
    paths = write_tiles(scene, pts, root / "tiles", tile=50.0)
    for p, day in zip(sorted(paths), (dt.date(2022, 4, 1), dt.date(2022, 4, 2), dt.date(2022, 4, 2),
                                      dt.date(2022, 4, 7))):
        _dated(p, day)
    with Catalog(root / "c.sqlite") as cat:
        scan(cat, [root / "tiles"])
        export_stac(cat, root / "catalog_stac")
    spec = JobSpec.parse({"catalog": str(root / "c.sqlite"), "output": str(root / "m.zarr"), "crs": "EPSG:25832",
                          "area": list(AREA), "tile": 50.0, "cell": 1.0, "noise": {"enabled": False}})
    run_serial(spec)
    return root


def test_mosaic_and_export_items_carry_the_acquisition_period(dated_mosaic, tmp_path):
    import zarr

    root = dated_mosaic
    acq = zarr.open_group(str(root / "m.zarr"), mode="r").attrs["pointmill:acquisition"]
    assert acq["start"].startswith("2022-04-01") and acq["end"].startswith("2022-04-07T23:59:59")
    assert acq["files_dated"] == acq["files"] == 4
    (_, item) = export(str(root / "m.zarr"), "cog", tmp_path / "dsm.tif", layer="dsm")
    d = json.loads(item.read_text())
    assert d["properties"]["datetime"] is None
    assert d["properties"]["start_datetime"].startswith("2022-04-01")
    assert d["properties"]["end_datetime"].startswith("2022-04-07")


def test_products_collection_links_mosaic_exports_and_the_catalogue(dated_mosaic, tmp_path):
    from pystac.extensions.raster import RasterExtension

    root = dated_mosaic
    (_, dtm_item) = export(str(root / "m.zarr"), "cog", tmp_path / "dtm.tif", layer="dtm")
    paths = export(str(root / "m.zarr"), "stac", tmp_path / "stac", exports=[dtm_item],
                   catalog_stac=root / "catalog_stac" / "collection.json")
    coll = pystac.Collection.from_file(str(paths[0]))
    coll.validate_all()
    items = {it.id: it for it in coll.get_items()}
    assert set(items) == {"m", "m-dtm"}
    mosaic = items["m"]
    assert mosaic.properties["proj:code"] == "EPSG:25832"
    assert mosaic.assets["dtm"].extra_fields["gdal:name"].endswith(':/dtm')
    band = RasterExtension.ext(mosaic.assets["dsm"]).bands[0]
    assert band.nodata == "nan" and band.unit == "m" and band.spatial_resolution == 1.0
    assert RasterExtension.get_schema_uri() in mosaic.stac_extensions
    assert items["m-dtm"].assets["data"].get_absolute_href() == str((tmp_path / "dtm.tif").resolve())
    link = next(lk for lk in coll.links if lk.rel == "derived_from")
    derived = pystac.Collection.from_file(link.get_absolute_href())
    assert len(list(derived.get_items())) == 4
    lo, hi = coll.extent.temporal.intervals[0]
    assert lo.date() == dt.date(2022, 4, 1) and hi.date() == dt.date(2022, 4, 7)
    assert np.isclose(coll.extent.spatial.bboxes[0][0], mosaic.bbox[0])
