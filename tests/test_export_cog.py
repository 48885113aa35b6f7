"""COG export of any layer: valid COGs (GDAL's validator and rio-cogeo), values equal to the mosaic,
overviews that keep sparse data visible, nodata and units, the DTM's filled cells marked, STAC item."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import rasterio

from pointmill.catalog.errors import OptionError, PointmillError
from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.service.export import export
from pointmill.workers.morphology import MorphologyParams
from pointmill.workers.morphology_stage import morphology_arrays
from pointmill.workers.mosaic import Mosaic
from pointmill.workers.overviews import reduce2, update_overviews
from pointmill.workers.writer import MosaicWriter, create_mosaic, mosaic_arrays

GDAL_VALIDATOR = Path("/usr/lib/python3/dist-packages/osgeo_utils/samples/validate_cloud_optimized_geotiff.py")


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    """4 × 2 tiles of 512 cells (2048 × 1024): a smooth DTM with filled patches, a 6 %-valid DSM,
    and a morphology grid of 64 m cells (8 directions)."""
    path = tmp_path_factory.mktemp("cog") / "city.zarr"
    layout = MosaicLayout(TileGrid(512.0, 1.0), 976, 11131, 979, 11132)
    params = MorphologyParams(cell=64.0, directions=8)
    extra, grid, attrs = morphology_arrays(layout, params)
    mid = create_mosaic(path, layout, "EPSG:25832", mosaic_arrays(layout, ["dsm", "dtm", "chm"], extra), grids=[grid],
                        attrs=attrs)
    w = MosaicWriter(path, layout, mid)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:512, 0:512]
    for ti, tj in layout.tiles():
        dtm = (50 + 0.02 * (xx + 512 * ti) + 3 * np.sin((yy + 512 * tj) / 40)).astype(np.float32)
        filled = (rng.random((512, 512)) < 0.1).astype(np.uint8)
        if (ti, tj) == (979, 11131):
            dtm[:] = np.nan  # a tile without data
            filled[:] = 255
        dsm = (dtm + rng.gamma(2.0, 3.0, (512, 512))).astype(np.float32)
        dsm[rng.random((512, 512)) > 0.06] = np.nan
        morph = {k: rng.random((8, 8)).astype(np.float32) for k in
                 ("lambda_p", "zh_mean", "zh_std", "zh_max", "lambda_f_mean", "wall_area_index")}
        morph["lambda_f"] = rng.random((8, 8, 8)).astype(np.float32)
        w.write_tile(ti, tj, {"dtm": dtm, "dtm_filled": filled, "dsm": dsm, **morph})
    update_overviews(path)
    return Mosaic.open(path)


def _validate(path):
    from rio_cogeo.cogeo import cog_validate  # rio-cogeo, from PyPI

    ok, errors, warnings = cog_validate(str(path), strict=True)
    assert ok, (errors, warnings)
    if GDAL_VALIDATOR.exists() and shutil.which("python3"):  # GDAL 3.6's own validator (Debian's python3-gdal)
        r = subprocess.run(["/usr/bin/python3", str(GDAL_VALIDATOR), str(path)], capture_output=True, text=True)
        assert r.returncode == 0 and "is a valid cloud optimized GeoTIFF" in r.stdout, r.stdout + r.stderr
    else:  # pragma: no cover - rio-cogeo alone
        pytest.skip("GDAL's validator (python3-gdal) is not installed; rio-cogeo validated")


@pytest.mark.cluster  # runs GDAL's own tools in a process
def test_dsm_cog_is_valid_equal_to_the_mosaic_and_overviews_keep_sparse_data(mosaic, tmp_path):
    paths = export(mosaic, "cog", tmp_path / "dsm.tif", layer="dsm")
    assert [p.name for p in paths] == ["dsm.tif", "dsm.json"]
    _validate(paths[0])
    base = mosaic.read("dsm").data
    assert 0.04 < np.isfinite(base).mean() < 0.08
    with rasterio.open(paths[0]) as ds:
        assert ds.crs.to_epsg() == 25832 and np.isnan(ds.nodata) and ds.units == ("m",)
        assert tuple(ds.transform)[:6] == mosaic.levels("dsm")[0].transform
        np.testing.assert_array_equal(ds.read(1), base)
        assert ds.overviews(1) == [2, 4]
        child = base
        for k, f in enumerate(ds.overviews(1), start=1):
            ov = ds.read(1, out_shape=(1024 // f, 2048 // f))
            # each overview cell is the max of its valid children: as visible as the data under it
            np.testing.assert_array_equal(ov, reduce2(child, "max").astype(np.float32))
            np.testing.assert_array_equal(ov, mosaic.read("dsm", k).data)  # the mosaic's own overviews
            under = np.isfinite(base).reshape(1024 // f, f, 2048 // f, f).any(axis=(1, 3))
            np.testing.assert_array_equal(np.isfinite(ov), under)
            assert np.isfinite(ov).mean() > np.isfinite(base).mean()
            child = ov
        assert ds.tags()["pointmill_overviews"] == "max of the valid children"


@pytest.mark.cluster  # runs GDAL's own tools in a process
def test_dtm_filled_cells_are_masked_or_nodata(mosaic, tmp_path):
    dtm = mosaic.read("dtm").data
    fl = mosaic.read("dtm_filled", masked=False).data
    (p, _) = export(mosaic, "cog", tmp_path / "dtm.tif", layer="dtm")
    _validate(p)
    with rasterio.open(p) as ds:
        np.testing.assert_array_equal(ds.read(1), dtm)  # the filled values stay in the data ...
        mask = ds.read_masks(1)
        np.testing.assert_array_equal(mask == 255, (fl == 0) & np.isfinite(dtm))  # ... and are masked
        assert 0.05 < (mask == 0).mean() < 0.4
        # mask overviews: interpolated by the mode of the flags (ties: filled), where the data is valid
        f1, d1 = fl, dtm
        for shape in ((512, 1024), (256, 512)):
            f1, d1 = reduce2(f1, "mode", nodata=255), reduce2(d1, "mean")
            np.testing.assert_array_equal(ds.dataset_mask(out_shape=shape) == 255, (f1 == 0) & np.isfinite(d1))
    (q, _) = export(mosaic, "cog", tmp_path / "dtm_nodata.tif", layer="dtm", filled="nodata", stac=False) + [None]
    with rasterio.open(q) as ds:
        d = ds.read(1)
        assert np.isnan(d[fl == 1]).all() and np.array_equal(d[fl == 0], dtm[fl == 0])
        np.testing.assert_array_equal(ds.read(1, out_shape=(512, 1024)),
                                      reduce2(np.where(fl == 1, np.nan, dtm), "mean").astype(np.float32))


@pytest.mark.cluster  # runs GDAL's own tools in a process
def test_morphology_layers_any_level_any_bbox(mosaic, tmp_path):
    (p, item) = export(mosaic, "cog", tmp_path / "lp.tif", layer="lambda_p")
    _validate(p)
    with rasterio.open(p) as ds:
        assert ds.res == (64.0, 64.0) and ds.shape == (16, 32)
        np.testing.assert_array_equal(ds.read(1), mosaic.read("lambda_p").data)
    # every wind direction as a band, and one direction alone
    (p, _) = export(mosaic, "cog", tmp_path / "lf.tif", layer="lambda_f")
    with rasterio.open(p) as ds:
        assert ds.count == 8 and ds.descriptions[2] == "lambda_f 90 deg"
        np.testing.assert_array_equal(ds.read(), mosaic.read("lambda_f").data)
    (p, item) = export(mosaic, "cog", tmp_path / "lf90.tif", layer="lambda_f", direction=2)
    with rasterio.open(p) as ds:
        np.testing.assert_array_equal(ds.read(1), mosaic.read("lambda_f", direction=2).data)
    assert json.loads(item.read_text())["properties"]["pointmill:direction_deg"] == 90.0
    # a box, at an overview level
    bbox = (500001.0, 5699500.0, 500700.0, 5700000.0)  # inside the mosaic (x 499712-501760, y 5699072-5700096)
    (p, _) = export(mosaic, "cog", tmp_path / "box.tif", layer="dtm", level=1, bbox=bbox, stac=False) + [None]
    r = mosaic.read("dtm", 1, bbox=bbox)
    with rasterio.open(p) as ds:
        assert tuple(ds.transform)[:6] == r.transform and ds.res == (2.0, 2.0)
        np.testing.assert_array_equal(ds.read(1), r.data)


def test_stac_item_of_a_cog(mosaic, tmp_path):
    import pystac

    (_, j) = export(mosaic, "cog", tmp_path / "dtm.tif", layer="dtm")
    d = json.loads(j.read_text())
    item = pystac.Item.from_dict(d)
    item.validate()  # offline: pystac ships the core and extension schemas it needs? (network-free validator)
    assert d["properties"]["proj:code"] == "EPSG:25832" and d["properties"]["proj:shape"] == [1024, 2048]
    band = d["assets"]["data"]["raster:bands"][0]
    assert band["nodata"] == "nan" and band["unit"] == "m" and band["data_type"] == "float32"
    assert "mask band" in d["assets"]["data"]["description"]


def test_bad_options_are_named(mosaic, tmp_path):
    with pytest.raises(PointmillError, match="no layer 'nope'"):
        export(mosaic, "cog", tmp_path / "x.tif", layer="nope")
    with pytest.raises(OptionError) as e:
        export(mosaic, "cog", tmp_path / "x.tif", layer="dtm", level=9)
    assert e.value.field == "level"
    with pytest.raises(OptionError) as e:
        export(mosaic, "cog", tmp_path / "x.tif", layer="dtm", bbox=(0, 0, 1, 1))
    assert e.value.field == "bbox"
    with pytest.raises(OptionError) as e:
        export(mosaic, "cog", tmp_path / "x.tif", layer="dtm", colour="red")
    assert e.value.field == "colour"
    with pytest.raises(OptionError) as e:
        export(mosaic, "cog", tmp_path / "x.tif", layer="dsm", direction=1)
    assert e.value.field == "direction"


def test_cli_export_cog(mosaic, tmp_path, capsys):
    from pointmill.service.cli import main

    out = tmp_path / "z0.tif"
    assert main(["export", "cog", str(mosaic.store), "--layer", "zh_mean", "--level", "1", "--out", str(out)]) == 0
    assert capsys.readouterr().out.split() == [str(out), str(out.with_suffix(".json"))]
    with rasterio.open(out) as ds:
        np.testing.assert_allclose(ds.read(1), mosaic.read("zh_mean", 1).data, rtol=1e-6)
