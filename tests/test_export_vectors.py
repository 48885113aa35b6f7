"""Vectors and tables for the tools people use: footprints and the morphology grid as GeoPackage,
FlatGeobuf and GeoParquet (read back by GDAL 3.6's ogrinfo), UMEP tables in the layout current
UMEP reads, joined to a grid layer numbered like QGIS' Create grid, and .vpc files QGIS accepts."""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.service.export import export
from pointmill.workers.morphology import MorphologyParams
from pointmill.workers.morphology_stage import MORPH_LAYERS, PER_DIRECTION, morphology_arrays
from pointmill.workers.mosaic import Mosaic
from pointmill.workers.writer import MosaicWriter, create_mosaic, mosaic_arrays

EPSG = 25832
BUILDINGS = [(10, 30, 10, 40, 12.0), (50, 60, 20, 90, 7.5), (70, 95, 130, 180, 20.0), (5, 7, 150, 151, 3.0)]  # rows, cols


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    """2 tiles of 100 m (1 m cells) with four box buildings; a 25 m morphology grid, 8 directions,
    whose eastern column has no data."""
    path = tmp_path_factory.mktemp("vec") / "city.zarr"
    layout = MosaicLayout(TileGrid(100.0, 1.0), 5000, 57000, 5001, 57000)
    params = MorphologyParams(cell=25.0, directions=8)
    extra, grid, attrs = morphology_arrays(layout, params)
    mid = create_mosaic(path, layout, f"EPSG:{EPSG}", mosaic_arrays(layout, ["dsm", "dtm"], extra), grids=[grid],
                        attrs=attrs)
    bh = np.zeros((100, 200), np.float32)
    for r0, r1, c0, c1, h in BUILDINGS:
        bh[r0:r1, c0:c1] = h
    rng = np.random.default_rng(3)
    morph = {}
    for name in MORPH_LAYERS:
        shape = (8, 4, 8) if name in PER_DIRECTION else (4, 8)
        morph[name] = rng.uniform(0.01, 1.0, shape).astype(np.float32)
        morph[name][..., :, 7] = np.nan  # no data in the eastern column
    morph["nodata_fraction"][:, :7] = 0.0
    w = MosaicWriter(path, layout, mid)
    for k, ti in enumerate((5000, 5001)):
        sl = slice(100 * k, 100 * (k + 1))
        w.write_tile(ti, 57000, {"building_height": bh[:, sl],
                                 **{n: a[..., 4 * k:4 * (k + 1)] for n, a in morph.items()}})
    return Mosaic.open(path), bh, morph


def _ogrinfo(path):
    exe = shutil.which("ogrinfo")
    if exe is None:
        pytest.skip("ogrinfo (Debian's gdal-bin) is not installed: apt-get install gdal-bin")
    r = subprocess.run([exe, "-ro", "-so", "-al", str(path)], capture_output=True, text=True, check=True)
    assert "only be partially supported" not in r.stderr, r.stderr  # a GeoPackage version GDAL 3.6 knows
    out = r.stdout
    count = int(re.search(r"Feature Count: (\d+)", out).group(1))
    assert re.search(r'ID\["EPSG",%d\]\]' % EPSG, out), out  # the layer's CRS, as GDAL 3.6 reads it
    return count, out


@pytest.mark.parametrize("suffix", [pytest.param(".gpkg", marks=pytest.mark.cluster),
                                    pytest.param(".fgb", marks=pytest.mark.cluster), ".parquet"])
def test_footprints_in_every_format(mosaic, tmp_path, suffix):
    import pyogrio.raw

    m, bh, _ = mosaic
    paths = export(m, "footprints", tmp_path / f"b{suffix}", min_area=4.0)
    assert paths[1].suffix == ".json" and json.loads(paths[1].read_text())["properties"]["pointmill:features"] == 3
    if suffix == ".parquet":
        from pointmill.workers.footprints import read_geoparquet

        table, geoms, meta = read_geoparquet(paths[0])
        assert meta["version"] == "1.0.0" and meta["columns"]["geometry"]["crs"]["id"]["code"] == EPSG
        areas = sorted(g.area for g in geoms)
    else:
        count, info = _ogrinfo(paths[0])
        assert count == 3  # the 2 × 1 m building is under min_area
        assert "height_max: Real" in info and "mbr_orientation_deg: Real" in info
        _, _, wkb, fields = pyogrio.raw.read(str(paths[0]))
        import shapely

        areas = sorted(shapely.area(shapely.from_wkb(wkb)))
    assert areas == sorted(float((r1 - r0) * (c1 - c0)) for r0, r1, c0, c1, _ in BUILDINGS[:3])


@pytest.mark.parametrize("suffix", [".gpkg", ".fgb"])
@pytest.mark.cluster  # runs GDAL's own tools in a process
def test_morphology_grid_polygons_carry_every_layer(mosaic, tmp_path, suffix):
    import pyogrio.raw
    import shapely

    m, _, morph = mosaic
    (path, _) = export(m, "morphology", tmp_path / f"g{suffix}")
    count, info = _ogrinfo(path)
    assert count == 4 * 7  # one polygon per cell with data
    meta, _, wkb, fields = pyogrio.raw.read(str(path))
    cols = dict(zip(meta["fields"], fields))
    assert {"lambda_p", "zh_mean", "z0_kanda", "lambda_f_000", "lambda_f_315", "z0_kanda_dir_090"} <= set(cols)
    for g, r, c, k in zip(shapely.from_wkb(wkb), cols["row"], cols["col"], range(count)):
        assert g.area == pytest.approx(625.0)
        x, y = g.centroid.x, g.centroid.y
        assert (x, y) == (500000.0 + 25 * c + 12.5, 5700100.0 - 25 * r - 12.5)
        assert cols["lambda_p"][k] == pytest.approx(morph["lambda_p"][r, c])
        assert cols["lambda_f_090"][k] == pytest.approx(morph["lambda_f"][2, r, c])


def _qgis_create_grid(xmin, ymin, xmax, ymax, spacing):
    """QGIS' native:creategrid, rectangles (qgsalgorithmgrid.cpp createRectangleGrid): for each column from
    the west, for each row from the north, id += 1; fields id, left, top, right, bottom."""
    cols = int(np.ceil((xmax - xmin) / spacing))
    rows = int(np.ceil((ymax - ymin) / spacing))
    out, fid = [], 1
    for col in range(cols):
        x1 = xmin + col * spacing
        for row in range(rows):
            y1 = ymax - row * spacing
            out.append((fid, x1, y1, x1 + spacing, y1 - spacing))
            fid += 1
    return out


@pytest.mark.cluster  # runs GDAL's own tools in a process
def test_umep_tables_in_current_umeps_layout_join_the_grid(mosaic, tmp_path):
    """The layout UMEP writes and its readers expect: UMEP-dev/UMEP-processing,
    preprocessor/imagemorphparms_algorithm.py (commit a17d3e0), processAlgorithm:
        header = ' Wd pai   fai   zH  zHmax   zHstd zd z0  noOfPixels'
        numformat = '%3d %4.3f %4.3f %5.3f %5.3f %5.3f %5.3f %5.3f %5.0f'
        header2 = ' id  pai   fai   zH  zHmax   zHstd  zd  z0  wai'
        numformat2 = '%3d %4.3f %4.3f %5.3f %5.3f %5.3f %5.3f %5.3f %5.3f'
    files {pre}_IMPGrid_anisotropic_{id}.txt and {pre}_IMPGrid_isotropic.txt, ids from the grid layer's
    ID field."""
    import pyogrio.raw

    m, _, morph = mosaic
    paths = export(m, "umep", tmp_path / "umep", method="kanda")
    iso = (tmp_path / "umep" / "pointmill_IMPGrid_isotropic.txt").read_text().splitlines()
    assert iso[0] == " id  pai   fai   zH  zHmax   zHstd  zd  z0  wai"
    rows = np.loadtxt(iso[1:], ndmin=2)
    assert rows.shape == (28, 9)  # 9 columns: UMEP reads wai at index 8 (an IndexError with 8)
    assert re.fullmatch(r"\s*\d+ \d\.\d{3} \d\.\d{3}( \d+\.\d{3}){6}", iso[1])
    ids = rows[:, 0].astype(int)
    # the grid layer QGIS' Create grid would make over the morphology grid: same ids, same cells
    grid = tmp_path / "umep" / "pointmill_grid.gpkg"
    assert paths[1] == grid
    count, info = _ogrinfo(grid)
    assert count == 32 and all(f"{f}: " in info for f in ("id", "left", "top", "right", "bottom"))
    meta, _, wkb, fields = pyogrio.raw.read(str(grid))
    got = list(zip(*[fields[meta["fields"].tolist().index(f)] for f in ("id", "left", "top", "right", "bottom")]))
    qgis = _qgis_create_grid(500000.0, 5700000.0, 500200.0, 5700100.0, 25.0)
    assert [tuple(float(v) for v in g) for g in got] == [tuple(float(v) for v in q) for q in qgis]
    by_id = {q[0]: q for q in qgis}
    for row in rows:  # every table row joins a grid cell, and holds that cell's values
        left, top = by_id[int(row[0])][1], by_id[int(row[0])][2]
        r, c = int(round((5700100.0 - top) / 25.0)), int(round((left - 500000.0) / 25.0))
        assert row[1] == pytest.approx(morph["lambda_p"][r, c], abs=5e-4)
        assert row[8] == pytest.approx(morph["wall_area_index"][r, c], abs=5e-4)
        assert row[7] == pytest.approx(morph["z0_kanda"][r, c], abs=5e-4)
    assert set(ids) <= set(by_id) and len(set(ids)) == len(ids) and sorted(ids) == list(ids)
    # anisotropic: one file per id, one row per direction, noOfPixels = base cells with data
    an = (tmp_path / "umep" / f"pointmill_IMPGrid_anisotropic_{ids[0]}.txt").read_text().splitlines()
    assert an[0] == " Wd pai   fai   zH  zHmax   zHstd zd z0  noOfPixels"
    a = np.loadtxt(an[1:])
    assert a.shape == (8, 9) and list(a[:, 0]) == [0, 45, 90, 135, 180, 225, 270, 315] and (a[:, 8] == 625).all()
    r, c = int(round((5700100.0 - by_id[ids[0]][2]) / 25.0)), int(round((by_id[ids[0]][1] - 500000.0) / 25.0))
    np.testing.assert_allclose(a[:, 2], morph["lambda_f"][:, r, c], atol=5e-4)
    np.testing.assert_allclose(a[:, 7], morph["z0_kanda_dir"][:, r, c], atol=5e-4)
    assert len(list((tmp_path / "umep").glob("pointmill_IMPGrid_anisotropic_*.txt"))) == 28


def test_umep_tables_rules():
    from pointmill.catalog.errors import OptionError
    from pointmill.service.umep import umep_tables

    res = {k: np.array([[0.3, 0.0]]) for k in ("lambda_p", "zh_mean", "zh_max", "zh_std", "zd_kanda", "z0_kanda",
                                                "wall_area_index")}
    res["lambda_f_mean"] = np.zeros((1, 2))
    res["lambda_f"] = np.zeros((2, 1, 2))
    res["z0_kanda_dir"] = np.zeros((2, 1, 2))
    files = umep_tables(res, [22.5, 200.0], [(0, 0), (0, 1)], [4, 9], pixels=np.full((1, 2), 100.0))
    iso = files["pointmill_IMPGrid_isotropic.txt"].splitlines()
    assert iso[1].split()[:3] == ["4", "0.300", "0.001"]  # UMEP: fai >= 0.001 where there are buildings
    assert iso[2].split()[:3] == ["9", "0.000", "0.000"]
    assert files["pointmill_IMPGrid_anisotropic_4.txt"].splitlines()[1].startswith(" 22.5 ")
    with pytest.raises(OptionError):
        umep_tables(res, [0.0, 90.0], [(0, 0)], [1], pixels=np.ones((1, 2)), method="raupach")
    with pytest.raises(ValueError):
        umep_tables(res, [0.0], [(0, 0)], [1], pixels=np.ones((1, 2)))


def test_vpc_is_stac_1_0_0_with_epsg(tmp_path):
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.catalog.stac import export_vpc
    from pointmill.catalog.vpc import read_vpc

    from .test_catalog import block, write_las

    d = tmp_path / "in"
    d.mkdir()
    write_las(d / "a.las", *block(500000, 5700000, size=50.0, n=200))
    write_las(d / "b.las", *block(500100, 5700000, size=50.0, n=200, seed=1))
    # a CRS without an EPSG code: a custom transverse Mercator
    custom = ('+proj=tmerc +lat_0=0 +lon_0=9.1 +k=0.9996 +x_0=500000 +y_0=0 +ellps=GRS80 +units=m +no_defs')
    write_las(d / "c.las", *block(500200, 5700000, size=50.0, n=200, seed=2), crs=custom)
    with Catalog(tmp_path / "c.sqlite") as cat:
        scan(cat, [d])
        assert export_vpc(cat, d / "all.vpc") == 3
    doc = json.loads((d / "all.vpc").read_text())
    feats = {f["id"].split("-")[0]: f for f in doc["features"]}
    for f in doc["features"]:
        assert f["stac_version"] == "1.0.0"
        assert "https://stac-extensions.github.io/projection/v1.1.0/schema.json" in f["stac_extensions"]
        assert f["properties"]["proj:wkt2"] and "proj:code" not in f["properties"]
        assert len(f["bbox"]) == 6 and f["assets"]["data"]["href"].startswith("./")
    assert feats["a"]["properties"]["proj:epsg"] == EPSG and feats["b"]["properties"]["proj:epsg"] == EPSG
    assert feats["c"]["properties"]["proj:epsg"] is None and "9.1" in feats["c"]["properties"]["proj:wkt2"]
    entries = {e.item_id.split("-")[0]: e for e in read_vpc(d / "all.vpc")}
    assert f'ID["EPSG",{EPSG}]' in entries["a"].crs and "9.1" in entries["c"].crs  # read back
