"""Overviews: every overview cell is the documented reduction of its children, sparse data stays
visible at every level, and only the chunks above changed tiles are rebuilt."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.workers.morphology import MorphologyParams
from pointmill.workers.morphology_stage import morphology_arrays
from pointmill.workers.mosaic import Mosaic
from pointmill.workers.overviews import chunks_above, level_shapes, reduce2, update_overviews
from pointmill.workers.writer import MosaicWriter, create_mosaic, mosaic_arrays

EPSG = "EPSG:25832"


def _children(a, i, j):
    """The valid children of cell (i, j) of the next level: a[..., 2i:2i+2, 2j:2j+2]."""
    return a[..., 2 * i:2 * i + 2, 2 * j:2 * j + 2].reshape(a.shape[:-2] + (-1,))


def _expected(a, reduction, nodata=None, deps=None):
    """The reductions written out cell by cell, independently of workers.overviews."""
    H, W = math.ceil(a.shape[-2] / 2), math.ceil(a.shape[-1] / 2)
    out = np.full(a.shape[:-2] + (H, W), np.nan)
    for idx in np.ndindex(*a.shape[:-2]):
        for i in range(H):
            for j in range(W):
                v = _children(a[idx], i, j).astype(np.float64)
                ok = np.isfinite(v) if nodata is None else v != nodata
                name = reduction.split(":")[0]
                if not ok.any():
                    out[idx + (i, j)] = np.nan if nodata is None else nodata
                elif name == "mean":
                    out[idx + (i, j)] = v[ok].mean()
                elif name == "max":
                    out[idx + (i, j)] = v[ok].max()
                elif name == "mode":
                    vals, counts = np.unique(v[ok], return_counts=True)
                    out[idx + (i, j)] = vals[counts == counts.max()].max()  # ties to the larger class
                else:
                    w = _children(deps[reduction.split(":")[1]][idx], i, j)
                    ok &= np.isfinite(w)
                    if name == "weighted_mean":
                        out[idx + (i, j)] = (w[ok] * v[ok]).sum() / w[ok].sum() if w[ok].sum() > 0 else \
                            np.nanmean(v)
                    else:  # pooled_std
                        m = _children(deps[reduction.split(":")[2]][idx], i, j)
                        ok &= np.isfinite(m)
                        sw = w[ok].sum()
                        if sw > 0:
                            mbar = (w[ok] * m[ok]).sum() / sw
                            out[idx + (i, j)] = math.sqrt((w[ok] * (v[ok] ** 2 + (m[ok] - mbar) ** 2)).sum() / sw)
                        else:
                            out[idx + (i, j)] = np.nanmean(v)
    return out


def _sparse(rng, shape, valid=0.06):
    a = rng.normal(100, 10, shape)
    a[rng.random(shape) > valid] = np.nan
    return a


@pytest.mark.parametrize("shape", [(8, 8), (7, 9), (3, 5, 5)])
@pytest.mark.parametrize("reduction", ["mean", "max"])
def test_float_reductions_cell_by_cell(shape, reduction):
    a = _sparse(np.random.default_rng(1), shape, valid=0.4)
    np.testing.assert_allclose(reduce2(a, reduction), _expected(a, reduction), rtol=1e-12, equal_nan=True)


def test_mode_for_flags_ignores_nodata_and_ties_to_the_larger_class():
    rng = np.random.default_rng(2)
    a = rng.choice(np.array([0, 1, 255], np.uint8), size=(9, 11), p=[0.4, 0.2, 0.4])
    got = reduce2(a, "mode", nodata=255)
    np.testing.assert_array_equal(got, _expected(a, "mode", nodata=255))
    assert reduce2(np.array([[0, 1], [255, 255]], np.uint8), "mode", nodata=255)[0, 0] == 1  # filled wins a tie
    assert reduce2(np.array([[0, 0], [1, 255]], np.uint8), "mode", nodata=255)[0, 0] == 0
    assert reduce2(np.full((2, 2), 255, np.uint8), "mode", nodata=255)[0, 0] == 255


def test_weighted_mean_and_pooled_std_are_the_statistics_of_the_union():
    rng = np.random.default_rng(3)
    lp = rng.random((6, 6)) * (rng.random((6, 6)) > 0.3)  # λp, 0 where no building
    lp[0, 0] = np.nan
    zh = np.where(lp > 0, rng.uniform(5, 30, (6, 6)), 0.0)
    sd = np.where(lp > 0, rng.uniform(0, 4, (6, 6)), 0.0)
    deps = {"lambda_p": lp, "zh_mean": zh}
    np.testing.assert_allclose(reduce2(zh, "weighted_mean:lambda_p", deps=deps),
                               _expected(zh, "weighted_mean:lambda_p", deps=deps), rtol=1e-12)
    np.testing.assert_allclose(reduce2(sd, "pooled_std:lambda_p:zh_mean", deps=deps),
                               _expected(sd, "pooled_std:lambda_p:zh_mean", deps=deps), rtol=1e-12)
    # the union of two equal-area populations with known moments, closed form
    a = reduce2(np.array([[1.0, 3.0]]), "pooled_std:w:m", deps={"w": np.array([[1.0, 1.0]]),
                                                                   "m": np.array([[10.0, 14.0]])})
    assert a[0, 0] == pytest.approx(math.sqrt((1 + 9) / 2 + 4))


def test_sparse_data_stays_visible_at_every_level():
    """A 6 % valid DSM: a cell of any level has data exactly when some base cell under it has."""
    a = _sparse(np.random.default_rng(4), (256, 256), valid=0.06)
    cur = a
    for k in range(1, 9):
        cur = reduce2(cur, "max")
        f = 2 ** k
        under = np.isfinite(a).reshape(256 // f, f, 256 // f, f).any(axis=(1, 3))
        np.testing.assert_array_equal(np.isfinite(cur), under)
    assert cur.shape == (1, 1) and cur[0, 0] == np.nanmax(a)


def test_level_shapes_halve_down_to_one_chunk():
    assert level_shapes((1000, 1000), 500) == [(1000, 1000), (500, 500)]
    assert level_shapes((150, 350), 50) == [(150, 350), (75, 175), (38, 88), (19, 44)]
    assert level_shapes((40, 40), 50) == [(40, 40)]
    assert chunks_above([(0, 0), (0, 5), (3, 3)], 3) == [{(0, 0), (0, 2), (1, 1)}, {(0, 0), (0, 1)}, {(0, 0)}]


def _synthetic_mosaic(path, seed=0, valid=0.3):
    """A mosaic of 5 × 3 tiles (10 cells each) with a morphology grid (5 m cells), random sparse data."""
    layout = MosaicLayout(TileGrid(10.0, 1.0), 0, 0, 4, 2)
    params = MorphologyParams(cell=5.0, directions=4)
    extra, grid, attrs = morphology_arrays(layout, params)
    arrays = mosaic_arrays(layout, ["dsm", "dtm", "chm"], extra)
    mid = create_mosaic(path, layout, EPSG, arrays, grids=[grid], attrs=attrs)
    w = MosaicWriter(path, layout, mid)
    rng = np.random.default_rng(seed)
    for ti, tj in layout.tiles():
        w.write_tile(ti, tj, _tile(rng, valid))
    return layout, w


def _tile(rng, valid):
    t = {k: _sparse(rng, (10, 10), valid).astype(np.float32) for k in ("dsm", "dtm", "chm", "building_height")}
    t["dtm_filled"] = rng.choice(np.array([0, 1, 255], np.uint8), (10, 10))
    t["building_mask"] = rng.choice(np.array([0, 1, 255], np.uint8), (10, 10))
    t["vegetation_mask"] = rng.choice(np.array([0, 1, 255], np.uint8), (10, 10))
    from pointmill.workers.morphology_stage import MORPH_LAYERS, PER_DIRECTION

    for name in MORPH_LAYERS:
        shape = (4, 2, 2) if name in PER_DIRECTION else (2, 2)
        t[name] = _sparse(rng, shape, 0.8).astype(np.float32)
    t["lambda_p"] = np.where(np.isnan(t["lambda_p"]), np.nan, rng.random((2, 2))).astype(np.float32)
    return t


def test_every_overview_cell_of_every_layer_is_the_reduction_of_its_children(tmp_path):
    _synthetic_mosaic(tmp_path / "m.zarr")
    info = update_overviews(tmp_path / "m.zarr")
    m = Mosaic.open(tmp_path / "m.zarr")
    assert [lv.shape for lv in m.levels("dsm")] == [(30, 50), (15, 25), (8, 13), (4, 7)]
    assert [lv.shape for lv in m.levels("lambda_p")] == [(6, 10), (3, 5), (2, 3), (1, 2)]
    assert info["grids"] == {"base": [6, 2, 1], "morphology": [6, 2, 1]}  # chunks of 10 and 2 cells
    for name, layer in m.layers.items():
        for k in range(1, len(m.levels(name))):
            child = m.read(name, k - 1, masked=False).data
            got = m.read(name, k, masked=False).data
            deps = {d: m.read(d, k - 1, masked=False).data for d in layer.reduction.split(":")[1:]}
            want = _expected(child, layer.reduction, nodata=layer.nodata, deps=deps)
            np.testing.assert_allclose(got.astype(np.float64), want.astype(got.dtype).astype(np.float64),
                                       rtol=1e-6, equal_nan=True, err_msg=f"{name} level {k}")
            assert np.isfinite(want).any() or layer.nodata is not None


@pytest.mark.slow  # three overview builds of 120 small Zarr arrays: 5-8 s
def test_only_the_chunks_above_changed_tiles_are_rebuilt(tmp_path):
    layout, w = _synthetic_mosaic(tmp_path / "m.zarr")
    update_overviews(tmp_path / "m.zarr")
    before = {k: Mosaic.open(tmp_path / "m.zarr").read("dsm", k).data for k in (1, 2)}
    rng = np.random.default_rng(9)
    w.write_tile(4, 0, _tile(rng, 0.3))  # the south-east tile: base chunk (row 2, col 4)
    info = update_overviews(tmp_path / "m.zarr", [(2, 4)])
    assert info["grids"] == {"base": [1, 1, 1], "morphology": [1, 1, 1]}
    m = Mosaic.open(tmp_path / "m.zarr")
    l1 = m.read("dsm", 1).data
    # level-1 chunk (1, 2) holds rows 10..14, cols 20..24: the new tile's parents; the rest is untouched
    changed = ~((l1 == before[1]) | (np.isnan(l1) & np.isnan(before[1])))
    assert changed.any() and not changed[:10].any() and not changed[:, :20].any()
    # and the result is the full rebuild's
    create = tmp_path / "full.zarr"
    import shutil

    shutil.copytree(tmp_path / "m.zarr", create)
    update_overviews(create)
    full = Mosaic.open(create)
    for name in m.layers:
        for k in range(1, len(m.levels(name))):
            np.testing.assert_array_equal(m.read(name, k, masked=False).data, full.read(name, k, masked=False).data)


@pytest.mark.cluster
def test_overviews_as_dask_tasks_equal_the_serial_build(tmp_path):
    from distributed import Client, LocalCluster

    _synthetic_mosaic(tmp_path / "a.zarr", seed=5)
    _synthetic_mosaic(tmp_path / "b.zarr", seed=5)
    update_overviews(tmp_path / "a.zarr")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cl, \
            Client(cl) as client:
        info = update_overviews(tmp_path / "b.zarr", client=client)
    assert info["chunks"] == 18
    a, b = Mosaic.open(tmp_path / "a.zarr"), Mosaic.open(tmp_path / "b.zarr")
    for name in a.layers:
        for k in range(len(a.levels(name))):
            np.testing.assert_array_equal(a.read(name, k, masked=False).data, b.read(name, k, masked=False).data)
