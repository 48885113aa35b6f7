"""The morphology stage inside the pipeline: seam-free mosaics, and the layers hold real values."""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.job import run_serial
from pointmill.service.spec import JobSpec, SpecError
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

BOUNDS = (499800.0, 5699700.0, 500100.0, 5700000.0)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("morph")
    scene = make_scene(seed=21, bounds=BOUNDS, kind="urban")
    pts = sample_points(scene, density=8.0, seed=21)
    write_tiles(scene, pts, root / "tiles", tile=100.0, classes="none")
    with Catalog(root / "c.sqlite") as cat:
        scan(cat, [root / "tiles"])
    out = {}
    for tile in (300.0, 100.0):
        spec = JobSpec.parse({"catalog": str(root / "c.sqlite"), "output": str(root / f"m{int(tile)}.zarr"),
                              "crs": "EPSG:25832", "area": list(BOUNDS), "tile": tile, "cell": 1.0,
                              "products": ["dsm", "dtm", "chm", "morphology"],
                              "ground": {"preset": "urban"},
                              "morphology": {"cell": 50.0, "directions": 8, "use_classes": False}})
        run_serial(spec)
        out[tile] = zarr.open_group(spec.output, mode="r")
    return scene, out


def _layer(g, name):
    """A layer of the mosaic: base-grid layers at the root, coarse ones in the morphology group."""
    return g[name] if name in g else g["morphology"][name]


@pytest.mark.slow
def test_morphology_layers_seam_free_one_vs_nine_chunks(runs):
    _, out = runs
    a, b = out[300.0], out[100.0]
    for name in ("lambda_p", "lambda_f", "zh_mean", "zh_max", "zh_std", "wall_area_index", "z0_kanda",
                 "zd_macdonald", "building_mask", "vegetation_mask"):
        x, y = np.asarray(_layer(a, name)[:]), np.asarray(_layer(b, name)[:])
        assert x.shape == y.shape
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert _layer(a, "lambda_f").shape == (8, 6, 6)


@pytest.mark.slow
def test_morphology_matches_the_scene(runs):
    scene, out = runs
    g = out[100.0]
    lp = np.asarray(_layer(g, "lambda_p")[:], np.float64)
    xm, ym = np.asarray(g["morphology"]["x"][:]), np.asarray(g["morphology"]["y"][:])
    # true λp per 50 m cell from the scene's footprints on a 0.25 m lattice
    off = (np.arange(200) + 0.5) * 0.25 - 25.0
    true = np.zeros_like(lp)
    for i, yc in enumerate(ym):
        for j, xc in enumerate(xm):
            gx, gy = np.meshgrid(xc + off, yc + off)
            true[i, j] = (scene.building_index(gx, gy) >= 0).mean()
    assert true.mean() > 0.1
    assert np.median(np.abs(lp - true)) <= 0.03, np.abs(lp - true)
    mask = np.asarray(g["building_mask"][:])
    gx, gy = np.meshgrid(np.asarray(g["x"][:]), np.asarray(g["y"][:]))
    tb = scene.building_index(gx, gy) >= 0
    iou = (tb & (mask == 1)).sum() / (tb | (mask == 1)).sum()
    assert iou >= 0.85, iou
    assert g.attrs["pointmill:morphology"]["wind_direction_convention"]
    import xarray as xr

    ds = xr.open_zarr(g.store.root if hasattr(g.store, "root") else str(g.store), group="morphology")
    assert ds.lambda_f.dims == ("direction", "y", "x") and list(ds.direction.values[:2]) == [0.0, 45.0]


def test_morphology_cell_must_divide_the_tile():
    with pytest.raises(SpecError, match="morphology"):
        JobSpec.parse({"catalog": "c", "output": "o", "crs": "EPSG:25832", "tile": 250.0, "cell": 1.0,
                       "products": ["dsm", "dtm", "morphology"], "morphology": {"cell": 100.0}})


@pytest.mark.slow
def test_exports_from_the_mosaic(runs, tmp_path):
    """COG + STAC item, footprints (GeoParquet) and UMEP tables from the morphology mosaic."""
    import json

    import rasterio

    from pointmill.service.cli import main
    from pointmill.workers.footprints import read_geoparquet

    _, out = runs
    g = out[100.0]
    path = str(g.store.root) if hasattr(g.store, "root") else str(g.store)
    assert main(["export", "cog", path, "--layer", "dtm", "--out", str(tmp_path / "dtm.tif")]) == 0
    with rasterio.open(tmp_path / "dtm.tif") as ds:
        assert ds.crs.to_epsg() == 25832 and ds.res == (1.0, 1.0)
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        np.testing.assert_array_equal(ds.read(1), np.asarray(g["dtm"][:]))
    item = json.loads((tmp_path / "dtm.json").read_text())
    assert item["properties"]["proj:code"] == "EPSG:25832" or item["properties"].get("proj:epsg") == 25832
    assert main(["export", "footprints", path, "--out", str(tmp_path / "f.parquet")]) == 0
    table, geoms, meta = read_geoparquet(tmp_path / "f.parquet")
    assert table.num_rows > 10 and "geometry" in meta["columns"]
    assert main(["export", "umep", path, "--out", str(tmp_path / "umep")]) == 0
    iso = (tmp_path / "umep" / "pointmill_IMPGrid_isotropic.txt").read_text().splitlines()
    assert len(iso) == 1 + 36 and iso[0].split()[:3] == ["id", "pai", "fai"]
    aniso = (tmp_path / "umep" / "pointmill_IMPGrid_anisotropic_1.txt").read_text().splitlines()
    assert aniso[0].split() == ["Wd", "pai", "fai", "zH", "zHmax", "zHstd", "zd", "z0", "noOfPixels"]  # UMEP 2023
    assert len(aniso) == 9 and iso[0].split()[-1] == "wai"
