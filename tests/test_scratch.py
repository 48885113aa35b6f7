"""Each file decoded once (the scratch store), tiles in sub-windows, and unreadable files at run time.

The scratch store must give each chunk exactly the points, in the same order, that decoding its
files gives; a tile computed in sub-windows must equal the tile computed whole; a file that
cannot be read costs only its own points, and the job says so.
"""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from pointmill.catalog.plan import split_for, tile_windows
from pointmill.service.job import prepare_job, split_quantum
from pointmill.service.spec import JobSpec
from pointmill.workers import pipeline, scratch
from pointmill.workers.reader import read_chunk
from pointmill.workers.source import FIELDS

from .towns import reprojected_town

BOUNDS = (499800.0, 5699700.0, 500100.0, 5700000.0)  # 300 m: 3 × 3 tiles of 100 m


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    return reprojected_town(tmp_path_factory.mktemp("scratch"), BOUNDS)


def _spec(root, db, name, **kw):
    return JobSpec.parse({"catalog": str(db), "output": str(root / name), "crs": "EPSG:25832",
                          "area": list(BOUNDS), "tile": 100.0, "cell": 1.0, **kw})


@pytest.mark.slow
def test_blocks_hold_exactly_what_a_direct_read_gives(city, tmp_path):
    root, db = city
    prepared = prepare_job(_spec(root, db, "unused.zarr"), create_output=False)
    ctx, plan = prepared.context, prepared.plan
    tasks = list(prepared.tasks())
    assert len(tasks) == 9
    bins = {}
    for i, rec in enumerate(plan.records):
        ref = next(f for t in tasks for f in t.files if f.id == rec.id)
        windows = plan.file_windows(i)
        assert len(windows) >= 2  # 150 m files over 100 m tiles with a buffer: every file feeds several
        bins[rec.id] = scratch.bin_file(scratch.BinTask(ref, tuple(windows), str(tmp_path)), ctx.crs_wkt,
                                        ctx.transforms)
        assert bins[rec.id]["points_read"] == rec.point_count  # decoded once, whole
    assert any(not tp.noop for tp in dict(ctx.transforms).values())  # some files are reprojected
    for t in tasks:
        direct, s1 = read_chunk(t, ctx.crs_wkt, transforms=ctx.transforms, cache=None)
        binned, s2 = read_chunk(t, ctx.crs_wkt, transforms=ctx.transforms, cache=None, bins=bins)
        assert s2["points_read"] == 0 and s2["from_scratch"] == len(direct) > 0
        for f in FIELDS[2:]:
            assert np.array_equal(getattr(direct, f), getattr(binned, f)), (t.key, f)
        assert np.array_equal(direct.x, binned.x) and np.array_equal(direct.y, binned.y)  # same order, bit for bit
    # a block is removed once its chunk is written; the others stay
    res = bins[plan.records[0].id]
    key = res["windows"][0]
    scratch.drop_block(res, key)
    assert not (tmp_path / res["dir"] / f"{key}.pts").exists()
    # a retried chunk whose blocks an earlier attempt dropped (written, then its worker died) reads
    # the file itself: the same points, and the file is not taken for unreadable
    t = next(t for t in tasks if t.key == "_".join(key.split("_")[:3]))
    direct, _ = read_chunk(t, ctx.crs_wkt, transforms=ctx.transforms, cache=None)
    again, s3 = read_chunk(t, ctx.crs_wkt, transforms=ctx.transforms, cache=None, bins=bins)
    assert s3["skipped"] == [] and s3["points_read"] > 0
    assert np.array_equal(direct.x, again.x) and np.array_equal(direct.z, again.z)


def test_a_file_that_cannot_be_binned_is_reported_not_raised(city, tmp_path):
    root, db = city
    prepared = prepare_job(_spec(root, db, "unused.zarr"), create_output=False)
    ref = next(iter(prepared.tasks())).files[0]
    bad = type(ref)(ref.id, str(tmp_path / "gone.laz"), ref.crs_wkt, ref.bounds, False, ref.fingerprint,
                    ref.point_count)
    res = scratch.run_bin(scratch.BinTask(bad, (("t_0_0", (0.0, 0.0, 1.0, 1.0)),), str(tmp_path)),
                          prepared.context.crs_wkt, prepared.context.transforms)
    assert res["ok"] is False and "gone.laz" in res["error"] and res["error_type"] == "UnreadableFileError"
    assert list(tmp_path.iterdir()) == []  # nothing left behind


def test_split_choice():
    # 10 M points over a 500 m tile with a 59 m buffer, at most 3 M a window, sides multiples of 10 m
    # (density 26.2 pts/m²: 2 × 2 windows of 250 + 2·59 m hold 3.55 M points, 5 × 5 of 100 + 2·59 m 1.24 M)
    assert split_for(10e6, 500.0, 59.0, 4e6, 10.0) == 2
    assert split_for(10e6, 500.0, 59.0, 3e6, 10.0) == 3  # sides of 160, 170 and 170 m (edges on 10 m)
    assert split_for(2e6, 500.0, 59.0, 3e6, 10.0) == 1
    assert split_for(50e6, 1000.0, 59.0, 5e6, 10.0) == 5
    assert split_for(10e6, 500.0, 59.0, 3e6, 500.0) == 1  # no finer side divides the tile
    # the buffer alone holds more than the limit (300 k points, 100 m tile, 151 m buffer: 169 k in a
    # window of side 0): the coarsest split within twice that floor, not the finest (100 windows)
    assert split_for(300e3, 100.0, 151.0, 80e3, 10.0) == 2
    wins = tile_windows(3, 4, 100.0, 10.0, 2)
    assert [w[0] for w in wins] == ["t_3_4_s0_0", "t_3_4_s1_0", "t_3_4_s0_1", "t_3_4_s1_1"]
    assert wins[3][2] == (350.0, 450.0, 400.0, 500.0) and wins[3][1] == (340.0, 440.0, 410.0, 510.0)
    assert tile_windows(3, 4, 100.0, 10.0, 1)[0][1:3] == ((290.0, 390.0, 410.0, 510.0), (300.0, 400.0, 400.0, 500.0))


def test_split_quantum_is_the_least_common_multiple_of_the_cells(city):
    root, db = city
    assert split_quantum(_spec(root, db, "q.zarr")) == 10.0  # cell 1, SMRF 1, noise 10 and 1
    assert split_quantum(_spec(root, db, "q.zarr", cell=0.5, noise={"enabled": False})) == 1.0
    assert split_quantum(_spec(root, db, "q.zarr", cell=0.25, noise={"sor_cell": 2.5, "low_cell": 0.75})) == 15.0


def test_only_jobs_of_point_and_raster_stages_split_their_chunks(city):
    """Noise and ground run per sub-window, DSM/DTM/CHM once from their results; a stage that
    needs the chunk's points at once (morphology), or a point stage after a raster stage, keeps
    every chunk whole."""
    from pointmill.workers.stages import make_stage, splittable

    root, db = city
    assert splittable(_spec(root, db, "s.zarr").stages)
    morph = _spec(root, db, "m.zarr", products=["dsm", "dtm", "chm", "morphology"], chunk_points=10_000)
    assert not splittable(morph.stages)
    assert {t.split for t in prepare_job(morph, create_output=False).tasks()} == {1}
    assert not splittable([make_stage({"type": "dsm"}), make_stage({"type": "noise"})])
    assert splittable([make_stage({"type": "noise"}), make_stage({"type": "dsm"})])


@pytest.mark.slow
def test_a_tile_in_sub_windows_equals_the_tile_whole(city):
    root, db = city
    whole = _spec(root, db, "whole.zarr")
    split = _spec(root, db, "split.zarr", chunk_points=200_000)
    p = prepare_job(split, create_output=False)
    # every chunk (about 210 k to 310 k points in its buffered box) is split, the middle one finer
    splits = {t.key: t.split for t in p.tasks()}
    assert min(splits.values()) >= 2 and len(set(splits.values())) >= 2, splits
    from pointmill.service.job import run_serial

    r1 = run_serial(whole)
    r2 = run_serial(split)
    assert [r.points for r in r1] == [r.points for r in r2]
    g1, g2 = zarr.open_group(whole.output, mode="r"), zarr.open_group(split.output, mode="r")
    assert np.array_equal(g1["dsm"][:], g2["dsm"][:], equal_nan=True)  # highest point: exact
    assert np.array_equal(g1["dtm_filled"][:], g2["dtm_filled"][:])
    for name in ("dtm", "chm"):
        a, b = g1[name][:], g2[name][:]
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        assert np.nanmax(np.abs(a - b)) <= 1e-3, name  # the seam tests' tolerance


def test_split_chunks_read_each_file_once(city, monkeypatch):
    """Without a scratch store, a split chunk bins its own files once rather than per sub-window."""
    root, db = city
    spec = _spec(root, db, "once.zarr", chunk_points=80_000)
    p = prepare_job(spec)
    task = next(t for t in p.tasks() if t.split == 2)
    calls = []
    real = scratch.bin_file

    def counting(t, *a, **k):
        calls.append(t.ref.path)
        return real(t, *a, **k)

    monkeypatch.setattr(scratch, "bin_file", counting)
    r = pipeline.run_chunk(task, p.context)
    assert sorted(calls) == sorted(f.path for f in task.files)  # once each
    assert r.status == "done" and r.points > 0
