"""End to end on synthetic scenes with known truth: seam-free, accurate, precise, reprojected.

Runs chunks in-process (``service.job.run_serial``): the result of a chunk does not
depend on where it runs; the Dask path is covered in test_cli_run.py.
"""
from __future__ import annotations

import numpy as np
import pytest
import zarr
from scipy import ndimage

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.job import run_serial
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

# 300 m × 300 m: one 300 m tile, or 3 × 3 tiles of 100 m (origins multiples of both)
BOUNDS = (499800.0, 5699700.0, 500100.0, 5700000.0)


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    root = tmp_path_factory.mktemp("city")
    scene = make_scene(seed=7, bounds=BOUNDS, kind="urban")
    pts = sample_points(scene, density=10.0, seed=7)
    write_tiles(scene, pts, root / "tiles", tile=100.0)
    db = root / "catalog.sqlite"
    with Catalog(db) as cat:
        scan(cat, [root / "tiles"])
    return scene, root, db


def _run(root, db, tile, name, **kw):
    spec = JobSpec.parse({"catalog": str(db), "output": str(root / name), "crs": "EPSG:25832",
                          "area": list(BOUNDS), "tile": tile, "cell": 1.0, **kw})
    results = run_serial(spec)
    return spec, results, zarr.open_group(spec.output, mode="r")


@pytest.fixture(scope="module")
def one_and_nine(city):
    scene, root, db = city
    s1, r1, g1 = _run(root, db, 300.0, "one.zarr")
    s9, r9, g9 = _run(root, db, 100.0, "nine.zarr")
    assert len(r1) == 1 and len(r9) == 9
    assert s1.effective_buffer() == s9.effective_buffer()
    return scene, g1, g9


@pytest.mark.slow
def test_seam_free_one_chunk_equals_nine(one_and_nine):
    _, g1, g9 = one_and_nine
    for name in ("dsm", "dtm", "chm"):
        a, b = np.asarray(g1[name][:]), np.asarray(g9[name][:])
        assert a.shape == b.shape == (300, 300)
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        assert np.isfinite(a).mean() > 0.999, name
        diff = np.nanmax(np.abs(a - b))
        assert diff <= 1e-3, f"{name} differs by {diff} m between 1 and 9 chunks"
    assert np.array_equal(np.asarray(g1["dtm_filled"][:]), np.asarray(g9["dtm_filled"][:]))


@pytest.fixture(scope="module")
def urban(city):
    """The city as one chunk with the ground filter's ``urban`` preset (SMRF's PDAL defaults
    stop at objects about 36 m wide; the scene has buildings up to 60 m across)."""
    scene, root, db = city
    _, _, g = _run(root, db, 300.0, "urban.zarr", ground={"method": "smrf", "preset": "urban"})
    return scene, g


def _grid(g):
    return np.meshgrid(np.asarray(g["x"][:]), np.asarray(g["y"][:]))


def test_dtm_accuracy_against_true_terrain(urban):
    scene, g9 = urban
    gx, gy = _grid(g9)
    dtm = np.asarray(g9["dtm"][:], np.float64)
    err = dtm - scene.terrain(gx, gy)
    covered = (scene.building_index(gx, gy) >= 0) | np.isfinite(scene.canopy(gx, gy))
    rmse_open = np.sqrt(np.nanmean(err[~covered] ** 2))
    rmse_all = np.sqrt(np.nanmean(err ** 2))
    assert covered.mean() > 0.2  # the scene really is a city
    assert rmse_open <= 0.10, rmse_open
    assert rmse_all <= 0.25, rmse_all


def test_chm_building_and_tree_heights(urban):
    scene, g9 = urban
    gx, gy = _grid(g9)
    chm = np.asarray(g9["chm"][:], np.float64)
    bidx = scene.building_index(gx, gy)
    # interior of footprints (one cell in from the walls), true height = roof − terrain
    inner = ndimage.binary_erosion(bidx >= 0, iterations=1) & (bidx >= 0)
    true_h = scene.roof(gx, gy) - scene.terrain(gx, gy)
    b_err = np.abs(chm[inner] - true_h[inner])
    assert inner.sum() > 5000
    assert np.median(b_err) <= 0.3, np.median(b_err)
    # tree tops: the highest CHM cell within 1 m of each top vs the true tree height
    tx, ty, tz = scene.tree_tops()
    heights = tz - scene.terrain(tx, ty)
    x0, y1 = float(g9["x"][0]) - 0.5, float(g9["y"][0]) + 0.5
    col = np.floor(tx - x0).astype(int)
    row = np.floor(y1 - ty).astype(int)
    ok = (col >= 1) & (col < 299) & (row >= 1) & (row < 299) & (scene.building_index(tx, ty) < 0)
    local_max = ndimage.maximum_filter(np.nan_to_num(chm, nan=-1), size=3)
    t_err = np.abs(local_max[row[ok], col[ok]] - heights[ok])
    assert ok.sum() >= 10
    assert np.median(t_err) <= 0.3, np.median(t_err)


def test_reprojected_half_25833_mosaics_without_seam(tmp_path):
    scene = make_scene(seed=3, bounds=(499800.0, 5699800.0, 500000.0, 5700000.0), kind="flat")
    pts = sample_points(scene, density=8.0, seed=3)
    # tiles east of x = 499900 are delivered in UTM 33 (EPSG:25833)
    write_tiles(scene, pts, tmp_path / "tiles", tile=100.0,
                crs_of=lambda ti, tj: "EPSG:25833" if ti * 100.0 >= 499900.0 else None)
    with Catalog(tmp_path / "c.sqlite") as cat:
        res = scan(cat, [tmp_path / "tiles"])
        crss = {r.crs_epsg for r in cat.files()}
    assert not res.quarantined and {25832, 25833} <= crss
    spec = JobSpec.parse({"catalog": str(tmp_path / "c.sqlite"), "output": str(tmp_path / "m.zarr"),
                          "crs": "EPSG:25832", "area": [499800.0, 5699800.0, 500000.0, 5700000.0],
                          "tile": 100.0, "cell": 1.0})
    run_serial(spec)
    g = zarr.open_group(spec.output, mode="r")
    gx, gy = _grid(g)
    dtm = np.asarray(g["dtm"][:], np.float64)
    truth = scene.terrain(gx, gy)
    assert np.isfinite(dtm[2:-2, 2:-2]).all()
    open_ = (scene.building_index(gx, gy) < 0) & ~np.isfinite(scene.canopy(gx, gy))

    def jumps(c):  # cell-to-cell DTM step across the west edge of column c, less the true step
        j = (dtm[:, c] - dtm[:, c - 1]) - (truth[:, c] - truth[:, c - 1])
        ok = open_[:, c] & open_[:, c - 1]
        ok[:2] = ok[-2:] = False
        return j[ok]

    seam = jumps(100)  # column 100's west edge is x = 499900, the join between the two CRSs
    assert len(seam) > 100
    assert abs(np.mean(seam)) <= 0.01, np.mean(seam)        # no systematic step
    assert np.median(np.abs(seam)) <= 0.05, np.median(np.abs(seam))
    # the join is no rougher than anywhere else (interpolation noise of 3 cm points sets the floor)
    others = np.concatenate([jumps(c) for c in (40, 60, 80, 120, 140, 160)])
    assert np.percentile(np.abs(seam), 95) <= np.percentile(np.abs(others), 95) + 0.01
    # and the DTM is right on both sides, not merely continuous
    err = (dtm - truth)[2:-2, 2:-2]
    assert np.sqrt(np.nanmean(err ** 2)) <= 0.1


def test_precision_near_6_4e6_through_reprojection(tmp_path):
    """Two points 0.35 m apart at y ≈ 6.4e6 stay distinct through read, reproject, rasterise."""
    import laspy
    from pyproj import CRS, Transformer

    rng = np.random.default_rng(0)
    # a flat field in RGF93 / Lambert-93 (EPSG:2154) around (700100, 6400100), 10 pts/m²
    n = 40000
    x = 700000.0 + rng.uniform(0, 200, n)
    y = 6400000.0 + rng.uniform(0, 200, n)
    z = 100.0 + rng.normal(0, 0.01, n)
    # two poles 0.35 m apart, 1 m tall, away from everything else
    px = np.array([700100.10, 700100.45])
    py = np.array([6400100.10, 6400100.10])
    far = np.hypot(x[:, None] - px, y[:, None] - py).min(axis=1) > 0.6
    x, y, z = np.r_[x[far], px], np.r_[y[far], py], np.r_[z[far], [105.0, 108.0]]
    hdr = laspy.LasHeader(point_format=6, version="1.4")
    hdr.offsets = [700000.0, 6400000.0, 0.0]
    hdr.scales = [0.001, 0.001, 0.001]
    hdr.add_crs(CRS.from_epsg(2154))
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = x, y, z
    las.classification = np.ones(len(x), np.uint8)
    las.return_number = np.ones(len(x), np.uint8)
    las.number_of_returns = np.ones(len(x), np.uint8)
    (tmp_path / "in").mkdir()
    las.write(tmp_path / "in" / "field.las")
    with Catalog(tmp_path / "c.sqlite") as cat:
        scan(cat, [tmp_path / "in"])
    # mosaic in ETRS89-LAEA (EPSG:3035): every point is reprojected
    tr = Transformer.from_crs(2154, 3035, always_xy=True)
    qx, qy = tr.transform(px, py)
    area = [np.floor(qx.min() / 50) * 50 - 50, np.floor(qy.min() / 50) * 50 - 50,
            np.floor(qx.min() / 50) * 50 + 100, np.floor(qy.min() / 50) * 50 + 100]
    spec = JobSpec.parse({"catalog": str(tmp_path / "c.sqlite"), "output": str(tmp_path / "m.zarr"),
                          "crs": "EPSG:3035", "area": area, "tile": 50.0, "cell": 0.25, "products": ["dsm"],
                          "noise": {"enabled": False}})
    run_serial(spec)
    g = zarr.open_group(spec.output, mode="r")
    xs, ys = np.asarray(g["x"][:]), np.asarray(g["y"][:])
    assert xs.dtype == np.float64 and ys.dtype == np.float64
    dsm = np.asarray(g["dsm"][:])
    cols = np.floor((qx - (xs[0] - 0.125)) / 0.25).astype(int)
    rows = np.floor(((ys[0] + 0.125) - qy) / 0.25).astype(int)
    assert (cols[0], rows[0]) != (cols[1], rows[1])
    assert dsm[rows[0], cols[0]] == pytest.approx(105.0, abs=0.01)
    assert dsm[rows[1], cols[1]] == pytest.approx(108.0, abs=0.01)
