"""Seam-free on real data: the IGN urban tiles and the lasR forest tiles give the same mosaic,
cell for cell, as one chunk and in tiles of 25, 50, 100 and 37.5 m.

37.5 m is the "shifted" layout: the grid is origin-aligned (tile corners on multiples of
the tile), so a grid cannot be moved, but 37.5 m tiles put their seams at 770587.5 and
6277537.5, half a 25 m tile away from every seam of the other layouts, and on neither
the 1 m grid of the ground filters nor the 10 m windows of the noise stage. With the
forest's 1 m cells 37.5 m is not a whole number of cells; 35 m tiles play its part there
(a seam at 885010, 10 m from the 25/50/100 m seam at 885000, off the noise windows).

Every run is serial and in-process (``run_serial``) over a small area (two chunks per
layout) of a real catalogue; every chunk reads its whole buffered box, so each run sees
the real data's ragged edges and gaps. To keep the file fast the tiles are cut to a
block around the area first (written as LAZ into the test's folder): the IGN tiles to
80 × 65 m, the lasR tiles to 90 × 80 m across the ragged west edge of the forest data.
"""
from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import shared

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

IGN_AREA = [770580.0, 6277555.0, 770610.0, 6277570.0]  # 2 chunks in tiles of 25, 50, 100, 37.5 m
LASR_AREA = [884990.0, 629380.0, 885040.0, 629395.0]  # across the ragged west edge of the data (x ≈ 885024)
IGN_CUT = (770555.0, 6277530.0, 770635.0, 6277595.0)
LASR_CUT = (884900.0, 629350.0, 885090.0, 629430.0)
LAYERS = ("dsm", "dtm", "chm", "dtm_filled")


def _catalog(tmp, files):
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan

    db = tmp / "c.sqlite"
    with Catalog(db) as cat:
        scan(cat, [str(f) for f in files])
    return db


def _cut(files, box, tmp):
    """The points of ``files`` inside ``box``, one LAZ per file that has some."""
    import laspy

    out = []
    for f in files:
        las = laspy.read(f)
        x, y = np.asarray(las.x), np.asarray(las.y)
        m = (x >= box[0]) & (x < box[2]) & (y >= box[1]) & (y < box[3])
        if m.any():
            sub = laspy.LasData(las.header)
            sub.points = las.points[m]
            sub.write(tmp / f.name)
            out.append(tmp / f.name)
    return out


@pytest.fixture(scope="module")
def ign(tmp_path_factory):
    files = sorted(shared("ign").glob("test_data_770*_IGN69.laz"))
    assert len(files) == 6
    tmp = tmp_path_factory.mktemp("ign")
    cut = _cut(files, IGN_CUT, tmp)
    assert len(cut) == 4
    # one 80 m tile (770560-770640, 6277520-6277600) holds the whole area: the single-chunk reference
    return _catalog(tmp, cut), "EPSG:2154", 0.5, IGN_AREA, 80.0, 37.5


@pytest.fixture(scope="module")
def lasr(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lasr")
    cut = _cut(sorted(shared("lasr").glob("bcts_*.laz")), LASR_CUT, tmp)
    assert len(cut) == 2  # the cut straddles bcts_1 and bcts_2
    # one 130 m tile (884910-885040, 629330-629460) holds the whole area
    return _catalog(tmp, cut), "EPSG:3005", 1.0, LASR_AREA, 130.0, 35.0


def run(cat, tmp, tile, **options):
    from pointmill.service.job import run_serial
    from pointmill.service.spec import JobSpec
    from pointmill.workers import reader

    db, crs, cell, area = cat[:4]
    out = tmp / f"t{tile:g}_{abs(hash(repr(sorted(options.items())))) % 10**8}.zarr"
    reader.CACHE.clear()
    spec = JobSpec.parse({"catalog": str(db), "output": str(out), "crs": crs, "tile": tile, "cell": cell,
                          "area": area, **options})
    res = run_serial(spec)
    return out, len(res)


def _open(path, name):
    """A layer of the mosaic as xarray decodes it: base-grid layers at the root, the coarse
    morphology layers in the ``morphology`` group."""
    import xarray as xr

    ds = xr.open_zarr(path)
    return ds if name in ds else xr.open_zarr(path, group="morphology")


def assert_same_mosaic(a, b, layers=LAYERS):
    import xarray as xr

    A, B = xr.align(xr.open_zarr(a), xr.open_zarr(b), join="inner")
    assert A.sizes["x"] >= 40 and A.sizes["y"] >= 20
    for name in layers:
        if name not in A:  # a morphology layer
            A2, B2 = xr.align(_open(a, name), _open(b, name), join="inner")
            va, vb = A2[name].values.astype(np.float64), B2[name].values.astype(np.float64)
        else:
            va, vb = A[name].values.astype(np.float64), B[name].values.astype(np.float64)
        na, nb = np.isnan(va), np.isnan(vb)  # flags' no-data (255) decodes as NaN
        assert (na == nb).all(), f"{name}: {(na != nb).sum()} cells NaN in one mosaic only"
        if name in ("dtm_filled", "building_mask", "vegetation_mask"):
            bad = int((va != vb)[~na].sum())
            assert bad == 0, f"{name}: {bad} cells differ"
            continue
        d = np.abs(va - vb)[~na]
        assert d.size == 0 or d.max() <= 1e-3, f"{name}: {(d > 1e-3).sum()} cells differ, worst {d.max():.4f} m"


def check_layouts(cat, tmp, tiles, layers=LAYERS, **options):
    ref, n = run(cat, tmp, cat[4], **options)
    assert n == 1
    import xarray as xr

    ds = xr.open_zarr(ref)
    assert np.isfinite(ds.dsm.values).sum() > 500
    for tile in tiles:
        out, n = run(cat, tmp, tile, **options)
        assert n >= 2, tile
        assert_same_mosaic(ref, out, layers)


def test_ign_defaults_every_layout(ign, tmp_path):
    check_layouts(ign, tmp_path, (25.0, 50.0, 100.0, ign[5]))


@pytest.mark.parametrize("method", ["pmf", "csf", "ptin", "auto", "existing"])
def test_ign_each_ground_method_with_noise(ign, tmp_path, method):
    """Each method's defaults, the noise stage on, against the shifted layout."""
    check_layouts(ign, tmp_path, (ign[5],), ground={"method": method})


def test_ign_morphology_layers(ign, tmp_path):
    from pointmill.workers.morphology_stage import MORPH_LAYERS

    check_layouts(ign, tmp_path, (ign[5],), layers=LAYERS + tuple(MORPH_LAYERS) + ("building_height",
                                                                                  "building_mask", "vegetation_mask"),
                  products=["dsm", "dtm", "chm", "morphology"], morphology={"cell": 2.5})


def test_lasr_forest_defaults_every_layout(lasr, tmp_path):
    check_layouts(lasr, tmp_path, (25.0, 50.0, 100.0, lasr[5]))


def test_classify_alone_equals_the_chunked_catalogue_run(tmp_path):
    """``pointmill classify`` on one file gives every point the class the pipeline gives it when
    the same file is a catalogue processed in 25 m chunks."""
    import laspy

    from pointmill.service.job import prepare_job
    from pointmill.service.spec import JobSpec
    from pointmill.workers.ground import resolve
    from pointmill.workers.lasfile import classify_file
    from pointmill.workers.noise import NoiseParams
    from pointmill.workers.pipeline import process_points
    from pointmill.workers.reader import read_chunk

    src = shared("ign", "test_data_77055_627755_LA93_IGN69.laz")
    dst = tmp_path / "classified.laz"
    classify_file(src, dst, "smrf", resolve("smrf"), noise_params=NoiseParams())
    las = laspy.read(dst)
    keys = (np.round(np.asarray(v) / 0.01).astype(np.int64).tolist() for v in (las.x, las.y, las.z))
    alone = dict(zip(zip(*keys), las.classification.tolist()))

    db = _catalog(tmp_path, [src])
    spec = JobSpec.parse({"catalog": str(db), "output": str(tmp_path / "m.zarr"), "crs": "EPSG:2154",
                          "tile": 25.0, "cell": 0.5})
    prep = prepare_job(spec)
    seen = 0
    diff = 0
    for task in prep.tasks():
        chunk, _ = read_chunk(task, prep.context.crs_wkt)
        out = process_points(chunk, prep.context).chunk
        own = chunk.in_tile()
        ox, oy = chunk.origin
        X = np.round((chunk.x[own] + ox) / 0.01).astype(np.int64)
        Y = np.round((chunk.y[own] + oy) / 0.01).astype(np.int64)
        Z = np.round(chunk.z[own] / 0.01).astype(np.int64)
        for key, k in zip(zip(X.tolist(), Y.tolist(), Z.tolist()), out.classification[own].tolist()):
            a = alone.get(key)
            if a is None:
                continue  # duplicates of a point: compared once through the dict
            seen += 1
            g_alone, g_chunk = a == 2, k == 2
            diff += (g_alone != g_chunk) or ((a == 7) != (k == 7))
    assert seen > 0.95 * len(las.points)
    assert diff == 0, f"{diff} of {seen} points change class between classify and the chunked run"
