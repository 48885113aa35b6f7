"""The mosaic opens in the tools people use: GDAL 3.6 (Debian's gdal-bin), the rasterio wheel's GDAL,
xarray and rioxarray, with the right CRS, geotransform, nodata and values, morphology grid included."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest
import rasterio
import xarray as xr
import zarr

from pointmill.catalog.db import Catalog
from pointmill.catalog.errors import PointmillError
from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.catalog.scan import scan
from pointmill.service.job import run_serial
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles
from pointmill.workers.mosaic import Mosaic
from pointmill.workers.store import open_store
from pointmill.workers.writer import MosaicWriter, create_mosaic, mosaic_arrays

BOUNDS = (499800.0, 5699850.0, 500000.0, 5700000.0)  # the data: 4 × 3 tiles of 50 m
AREA = (499800.0, 5699850.0, 500150.0, 5700000.0)  # 7 × 3 tiles: the eastern column meets no file
EPSG = 25832


def _spec(root, **kw):
    return JobSpec.parse({"catalog": str(root / "c.sqlite"), "output": str(root / "m.zarr"), "crs": f"EPSG:{EPSG}",
                          "area": list(AREA), "tile": 50.0, "cell": 1.0, "noise": {"enabled": False},
                          "products": ["dsm", "dtm", "chm", "morphology"], "ground": {"preset": "urban"},
                          "morphology": {"cell": 25.0, "directions": 8, "use_classes": False}, **kw})


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    """A real pipeline mosaic with morphology (the synthetic city, 12 tiles)."""
    root = tmp_path_factory.mktemp("fmt")
    scene = make_scene(seed=21, bounds=BOUNDS, kind="urban")
    pts = sample_points(scene, density=4.0, seed=21)
    write_tiles(scene, pts, root / "tiles", tile=100.0, classes="none")
    with Catalog(root / "c.sqlite") as cat:
        scan(cat, [root / "tiles"])
    run_serial(_spec(root))
    return root / "m.zarr"


def _gdal36():
    exe = shutil.which("gdalinfo")
    if exe is None:
        pytest.skip("gdalinfo (Debian's gdal-bin) is not installed: apt-get install gdal-bin")
    version = subprocess.check_output([exe, "--version"], text=True).strip()
    return exe, version


def _expected(path, layer):
    """What xarray reads, and the grid the mosaic says it is on."""
    group = "morphology" if layer.startswith("lambda") else None
    ds = xr.open_zarr(str(path), group=group)
    values = ds[layer].values
    a, b, c, d, e, f = ds.attrs["spatial:transform"]
    return values, (c, a, b, f, d, e)


@pytest.mark.slow  # the module's pipeline mosaic takes ~15 s once
@pytest.mark.cluster  # runs gdalinfo in a process
@pytest.mark.parametrize("layer, array", [("dtm", "/dtm"), ("lambda_p", "/morphology/lambda_p")])
def test_gdal36_gdalinfo_and_values(mosaic, tmp_path, layer, array):
    exe, version = _gdal36()
    name = f'ZARR:"{mosaic}":{array}'
    info = json.loads(subprocess.check_output([exe, "-json", name], text=True))
    values, gt = _expected(mosaic, layer)
    assert info["size"] == [values.shape[1], values.shape[0]], version
    np.testing.assert_allclose(info["geoTransform"], gt, rtol=0, atol=1e-9, err_msg=version)
    assert re.search(r'ID\["EPSG",%d\]\]$' % EPSG, info["coordinateSystem"]["wkt"]), version
    assert info["bands"][0]["noDataValue"] == "NaN" and info["bands"][0]["type"] == "Float32"
    # every value as GDAL 3.6 decodes it equals xarray's (copied out through GDAL 3.6 itself)
    tif = tmp_path / f"{layer}.tif"
    subprocess.run([shutil.which("gdal_translate") or "gdal_translate", "-q", name, str(tif)], check=True)
    with rasterio.open(tif) as ds:
        got = ds.read(1)
    assert 0.5 < np.isfinite(values).mean() < 1
    np.testing.assert_array_equal(got, values)


@pytest.mark.slow  # the module's pipeline mosaic takes ~15 s once
@pytest.mark.cluster  # runs gdalinfo in a process
def test_gdal36_reads_flags_overviews_and_directions(mosaic):
    exe, version = _gdal36()
    info = json.loads(subprocess.check_output([exe, "-json", f'ZARR:"{mosaic}":/dtm_filled'], text=True))
    assert info["bands"][0]["noDataValue"] == 255 and info["bands"][0]["type"] == "Byte", version
    info = json.loads(subprocess.check_output([exe, "-json", f'ZARR:"{mosaic}":/overviews/1/dsm'], text=True))
    assert info["size"] == [175, 75] and info["geoTransform"] == [499800.0, 2.0, 0.0, 5700000.0, 0.0, -2.0]
    info = json.loads(subprocess.check_output(
        [exe, "-json", f'ZARR:"{mosaic}":/morphology/lambda_f:3'], text=True))  # the 4th wind direction
    assert info["size"] == [14, 6] and info["geoTransform"][1] == 25.0


@pytest.mark.slow  # the module's pipeline mosaic takes ~15 s once
@pytest.mark.parametrize("layer", ["dtm", "lambda_p"])
def test_rasterio_wheel_gdal(mosaic, layer):
    m = Mosaic.open(mosaic)
    values, gt = _expected(mosaic, layer)
    with rasterio.open(m.gdal_name(layer)) as ds:
        assert ds.crs.to_epsg() == EPSG, rasterio.__gdal_version__
        assert tuple(ds.transform)[:6] == (gt[1], gt[2], gt[0], gt[4], gt[5], gt[3])
        assert np.isnan(ds.nodata)
        np.testing.assert_array_equal(ds.read(1), values)
    with rasterio.open(m.gdal_name("lambda_f", direction=2)) as ds:
        np.testing.assert_array_equal(ds.read(1), m.read("lambda_f", direction=2).data)


@pytest.mark.slow  # the module's pipeline mosaic takes ~15 s once
def test_rioxarray_on_a_mosaic_with_morphology(mosaic, tmp_path):
    import rioxarray  # noqa: F401

    ds = xr.open_zarr(str(mosaic))
    assert ds.rio.crs.to_epsg() == EPSG  # one grid mapping in the root group
    assert np.isnan(ds.dtm.rio.nodata) and ds.dtm_filled.rio.encoded_nodata == 255
    assert tuple(ds.rio.transform())[:6] == tuple(ds.attrs["spatial:transform"])
    ds.dtm_filled.rio.to_raster(tmp_path / "filled.tif")
    raw = np.asarray(zarr.open_group(str(mosaic), mode="r")["dtm_filled"][:])
    with rasterio.open(tmp_path / "filled.tif") as r:
        assert r.nodata == 255 and r.dtypes[0] == "uint8" and r.crs.to_epsg() == EPSG
        np.testing.assert_array_equal(r.read(1), raw)  # 255 stays no data, 0/1 stay flags
    assert (raw == 255).any() and (raw == 0).any()
    morph = xr.open_zarr(str(mosaic), group="morphology")
    assert morph.rio.crs.to_epsg() == EPSG and np.isnan(morph.lambda_p.rio.nodata)
    assert morph.rio.resolution() == (25.0, -25.0) and morph.lambda_f.dims == ("direction", "y", "x")
    morph.lambda_f.rio.to_raster(tmp_path / "lf.tif")
    with rasterio.open(tmp_path / "lf.tif") as r:
        assert r.count == 8 and r.res == (25.0, 25.0)
        np.testing.assert_array_equal(r.read(), morph.lambda_f.values)


@pytest.mark.slow  # the module's pipeline mosaic takes ~15 s once
def test_geozarr_attributes_and_multiscales(mosaic):
    g = zarr.open_group(str(mosaic), mode="r")
    assert g.metadata.zarr_format == 2
    for grp, cell in ((g, 1.0), (g["morphology"], 25.0), (g["overviews/2"], 4.0)):
        assert grp.attrs["proj:code"] == f"EPSG:{EPSG}" and grp.attrs["spatial:transform"][0] == cell
        assert grp.attrs["spatial:dimensions"] == ["y", "x"]
    layout = g.attrs["multiscales"]["layout"]
    assert [e["asset"] for e in layout] == [".", "overviews/1", "overviews/2", "overviews/3"]  # 350 → 175 → 88 → 44
    assert layout[2]["derived_from"] == "overviews/1" and layout[2]["transform"]["scale"] == [2.0, 2.0]
    assert g["overviews/1/dsm"].attrs["resampling_method"] == "max"
    assert g["morphology/overviews/1/zh_mean"].attrs["resampling_method"] == "weighted_mean:lambda_p"
    assert g["dtm"].chunks == (50, 50) and g["morphology/lambda_f"].chunks == (8, 2, 2)  # one chunk per tile


def _layout():
    return MosaicLayout(TileGrid(10.0, 1.0), 0, 0, 1, 0)  # 2 tiles of 10 × 10 cells


def test_zarr_v3_option_keeps_xarray_nodata(tmp_path):
    import rioxarray  # noqa: F401

    layout = _layout()
    create_mosaic(tmp_path / "v3.zarr", layout, f"EPSG:{EPSG}", mosaic_arrays(layout, ["dsm", "dtm"]), zarr_format=3)
    w = MosaicWriter(tmp_path / "v3.zarr", layout)
    z = np.arange(100, dtype=np.float32).reshape(10, 10)
    w.write_tile(0, 0, {"dtm": z, "dtm_filled": np.zeros((10, 10), np.uint8)})
    g = zarr.open_group(str(tmp_path / "v3.zarr"), mode="r")
    assert g.metadata.zarr_format == 3
    ds = xr.open_zarr(str(tmp_path / "v3.zarr"))
    assert ds.rio.crs.to_epsg() == EPSG and np.isnan(ds.dtm.rio.nodata) and ds.dtm_filled.rio.encoded_nodata == 255
    np.testing.assert_array_equal(ds.dtm.values[:, :10], z)
    assert np.isnan(ds.dtm.values[:, 10:]).all()


def test_store_names_local_and_object_store_mosaics(tmp_path):
    s = open_store(tmp_path / "a.zarr")
    assert s.is_local and s.gdal("morphology/lambda_p") == f'ZARR:"{tmp_path}/a.zarr":/morphology/lambda_p'
    assert open_store("s3://bucket/city.zarr").gdal("dtm") == 'ZARR:"/vsis3/bucket/city.zarr":/dtm'
    assert open_store("https://h/x.zarr").gdal("dtm") == 'ZARR:"/vsicurl/https://h/x.zarr":/dtm'
    # an fsspec URL works end to end (memory:// here; s3:// the same way)
    layout = _layout()
    url = "memory://pointmill-test/m.zarr"
    mid = create_mosaic(url, layout, f"EPSG:{EPSG}", mosaic_arrays(layout, ["dsm"]))
    MosaicWriter(url, layout, mid).write_tile(1, 0, {"dsm": np.full((10, 10), 7.0, np.float32)})
    r = Mosaic.open(url).read("dsm")
    assert np.isnan(r.data[:, :10]).all() and (r.data[:, 10:] == 7.0).all()
    open_store(url).remove()
    assert not open_store(url).exists()


def test_writer_cache_follows_a_recreated_mosaic(tmp_path):
    """A long-lived worker keeps writers per process: a mosaic re-created at the same path with
    another layout gets a new writer, and the old context can no longer write into it."""
    from pointmill.workers import pipeline

    out = tmp_path / "m.zarr"
    a = _layout()
    id_a = create_mosaic(out, a, f"EPSG:{EPSG}", mosaic_arrays(a, ["dsm"]))
    ctx_a = SimpleNamespace(output=str(out), layout=a, mosaic_id=id_a)
    pipeline._writer(ctx_a).write_tile(0, 0, {"dsm": np.ones((10, 10), np.float32)})
    b = MosaicLayout(TileGrid(5.0, 1.0), 0, 0, 3, 1)  # 4 × 2 tiles of 5 × 5 cells
    id_b = create_mosaic(out, b, f"EPSG:{EPSG}", mosaic_arrays(b, ["dsm"]), overwrite=True)
    assert id_b != id_a
    ctx_b = SimpleNamespace(output=str(out), layout=b, mosaic_id=id_b)
    wb = pipeline._writer(ctx_b)
    assert wb is not pipeline._writer(ctx_a)
    wb.write_tile(3, 0, {"dsm": np.full((5, 5), 2.0, np.float32)})
    d = Mosaic.open(out).read("dsm").data
    assert d.shape == (10, 20) and (d[5:, 15:] == 2.0).all() and np.isnan(d[:5]).all()
    with pytest.raises(PointmillError, match="re-created"):
        MosaicWriter(out, a, id_a).write_tile(0, 0, {"dsm": np.ones((10, 10), np.float32)})


@pytest.mark.slow  # the module's pipeline mosaic takes ~15 s once
def test_reader_windows_beyond_the_mosaic(mosaic):
    m = Mosaic.open(mosaic)
    full = m.read("dsm").data
    r = m.read("dsm", bbox=(499790.0, 5699990.0, 499810.0, 5700010.0))  # sticks out north-west
    assert r.data.shape == (20, 20) and r.transform == (1.0, 0.0, 499790.0, 0.0, -1.0, 5700010.0)
    assert np.isnan(r.data[:10]).all() and np.isnan(r.data[:, :10]).all()
    np.testing.assert_array_equal(r.data[10:, 10:], full[:10, :10])
    assert m.level_for("dsm", 3.0) == 1 and m.level_for("dsm", 100.0) == 3 and m.level_for("dsm", 0.5) == 0
    f = m.read("dtm_filled", window=(0, 5, 0, 5), masked=False)
    assert f.data.dtype == np.uint8 and f.nodata == 255
    assert sorted(m.grids) == ["base", "morphology"] and list(m.directions[:2]) == [0.0, 45.0]


_QGIS_SCRIPT = r"""
import json, os, sys
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
from qgis.core import Qgis, QgsApplication, QgsPointXY, QgsProviderRegistry, QgsRasterLayer
app = QgsApplication([], False)
app.initQgis()
out = {"version": Qgis.QGIS_VERSION, "sublayers": len(QgsProviderRegistry.instance().querySublayers(sys.argv[1]))}
for name, x, y in json.loads(sys.argv[2]):
    lyr = QgsRasterLayer(f'ZARR:"{sys.argv[1]}":{name}', name, "gdal")
    e = lyr.extent()
    value, ok = lyr.dataProvider().sample(QgsPointXY(x, y), 1)
    out[name] = {"valid": lyr.isValid(), "crs": lyr.crs().authid(), "size": [lyr.width(), lyr.height()],
                 "extent": [e.xMinimum(), e.yMinimum(), e.xMaximum(), e.yMaximum()], "value": value if ok else None}
print(json.dumps(out), flush=True)
os._exit(0)  # PyQGIS 3.22 may crash while tearing down offscreen
"""


@pytest.mark.cluster  # runs PyQGIS in a process
@pytest.mark.slow  # the module's pipeline mosaic takes ~15 s once
def test_qgis_opens_the_mosaic(mosaic, tmp_path):
    """Headless PyQGIS (Debian's python3-qgis, QGIS 3.22) lists the mosaic's layers and opens the DTM
    and λp with their CRS, extent and values."""
    if not shutil.which("/usr/bin/python3") or subprocess.run(
            ["/usr/bin/python3", "-c", "import qgis.core"], capture_output=True).returncode != 0:
        pytest.skip("PyQGIS is not installed (apt-get install python3-qgis)")
    ds, morph = xr.open_zarr(str(mosaic)), xr.open_zarr(str(mosaic), group="morphology")
    probes = [("/dtm", float(ds.x[37]), float(ds.y[81])), ("/morphology/lambda_p", float(morph.x[2]), float(morph.y[3]))]
    script = tmp_path / "q.py"
    script.write_text(_QGIS_SCRIPT)
    r = subprocess.run(["/usr/bin/python3", str(script), str(mosaic), json.dumps(probes)], capture_output=True,
                       text=True, timeout=300, env={"QT_QPA_PLATFORM": "offscreen", "HOME": str(tmp_path),
                                                    "PATH": "/usr/bin:/bin"})
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["sublayers"] > 10, out
    for (name, _, _), want, (w, h) in zip(probes, (float(ds.dtm[81, 37]), float(morph.lambda_p[3, 2])),
                                          ((350, 150), (14, 6))):
        got = out[name]
        assert got["valid"] and got["crs"] == f"EPSG:{EPSG}" and got["size"] == [w, h], (out["version"], got)
        np.testing.assert_allclose(got["extent"], AREA)
        assert got["value"] == pytest.approx(want, rel=1e-6)
