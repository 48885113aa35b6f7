"""The noise stage once per point (issue #16.3): per-tile noise tasks with the stage's own reach.

Every chunk takes the verdicts of the noise tasks of the tiles its buffer meets, and classifies
the points no task covered itself; the mosaic must be, cell for cell, the one of chunks that run
the noise stage over their whole buffer (which the seam tests prove equal to a single run).
"""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from pointmill.service.job import prepare_job
from pointmill.service.spec import JobSpec
from pointmill.workers import noise_prepass, pipeline, scratch
from pointmill.workers.chunk import CLASS_NOISE
from pointmill.workers.noise import classify_noise
from pointmill.workers.reader import read_chunk

from .towns import reprojected_town

DATA = (499800.0, 5699700.0, 500100.0, 5700000.0)  # 300 m of data
# the job's tiles leave out the data's west column of 100 m: its points are only ever in buffers,
# where no noise task covers them (the chunks classify them themselves)
AREA = [499900.0, 5699700.0, 500100.0, 5700000.0]
LAYERS = ("dsm", "dtm", "chm", "dtm_filled")


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    return reprojected_town(tmp_path_factory.mktemp("noisepre"), DATA, outlier_fraction=0.01)


def _spec(root, db, name, **kw):
    return JobSpec.parse({"catalog": str(db), "output": str(root / name), "crs": "EPSG:25832", "area": AREA,
                          "tile": 100.0, "cell": 1.0, "mode": "replace", **kw})


def _bin_all(prepared, folder, index=True):
    plan, ctx = prepared.plan, prepared.context
    refs = {f.id: f for t in prepared.tasks() for f in t.files}
    return {rec.id: scratch.bin_file(scratch.BinTask(refs[rec.id], tuple(plan.file_windows(i)), str(folder),
                                                     index=index), ctx.crs_wkt, ctx.transforms)
            for i, rec in enumerate(plan.records)}


def _layers(path):
    g = zarr.open_group(str(path), mode="r")
    return {name: g[name][:] for name in LAYERS}


def test_positions_identify_a_point_in_every_window(town, tmp_path):
    """The ``.idx`` beside each block: a point's position in its file, the same in every window."""
    root, db = town
    prepared = prepare_job(_spec(root, db, "unused.zarr"), create_output=False)
    ctx = prepared.context
    bins = _bin_all(prepared, tmp_path)
    seen: dict[tuple[int, int], tuple] = {}
    for t in prepared.tasks():
        chunk, st = read_chunk(t, ctx.crs_wkt, transforms=ctx.transforms, cache=None, bins=bins, positions=True)
        fid, pos = st["positions"]
        assert len(fid) == len(chunk) > 0 and (fid >= 0).all() and (pos >= 0).all()
        ax, ay = chunk.x + chunk.origin[0], chunk.y + chunk.origin[1]
        for f, p, x, y, z in zip(fid[::97], pos[::97], ax[::97], ay[::97], chunk.z[::97]):
            prev = seen.setdefault((int(f), int(p)), (x, y, z))
            assert prev == pytest.approx((x, y, z), abs=1e-6)  # one point, whichever window holds it
    assert len(seen) > 1000


@pytest.mark.slow
def test_noise_tasks_give_the_classes_of_the_whole_buffer(town, tmp_path):
    """Every point of every chunk gets the class the noise stage gives it over the chunk's whole
    buffer, where that class is final (within the buffer minus the stage's reach): with every
    task, and with some tasks missing (their points classified by the chunks)."""
    root, db = town
    prepared = prepare_job(_spec(root, db, "unused.zarr"), create_output=False)
    ctx = prepared.context
    stage = ctx.stage("noise")
    bins = _bin_all(prepared, tmp_path)
    tasks = list(prepared.tasks())
    assert len(tasks) == 6
    results = [noise_prepass.run_noise_tile(t, ctx, str(tmp_path), bins=bins) for t in tasks]
    assert all(r["ok"] for r in results) and sum(r["noise"] for r in results) > 20
    reach = stage.neighbourhood()
    for some in (results, results[::2], []):
        covered = 0
        for t in tasks:
            chunk, st = read_chunk(t, ctx.crs_wkt, transforms=ctx.transforms, cache=None, bins=bins, positions=True)
            got, n = noise_prepass.apply_noise(chunk, st["positions"], some, stage)
            covered += n
            want = classify_noise(chunk.x, chunk.y, chunk.z, stage, origin=chunk.origin)
            x0, y0, x1, y1 = chunk.local_tile_bounds
            m = ctx.buffer - reach
            final = (chunk.x >= x0 - m) & (chunk.x <= x1 + m) & (chunk.y >= y0 - m) & (chunk.y <= y1 + m)
            assert final.sum() > 0.5 * len(chunk)
            assert np.array_equal(got.classification[final] == CLASS_NOISE, want[final]), t.key
            assert want[final].sum() > 5
        assert (covered > 0) == bool(some)


@pytest.mark.slow
def test_chunks_with_noise_tasks_write_the_mosaic_of_chunks_without(town, tmp_path):
    """run_chunk with the noise tasks' results (and with one of them failed) writes, cell for cell,
    the mosaic of run_chunk reading its files directly and running every stage."""
    root, db = town
    ref = prepare_job(_spec(root, db, "direct.zarr"))
    for t in ref.tasks():
        pipeline.run_chunk(t, ref.context)
    want = _layers(root / "direct.zarr")
    assert np.isfinite(want["dsm"]).sum() > 30_000
    for name, drop in (("pre.zarr", None), ("pre_failed.zarr", 2)):
        p = prepare_job(_spec(root, db, name))
        ctx = p.context
        bins = _bin_all(p, tmp_path / name)
        tasks = list(p.tasks())
        results = [noise_prepass.run_noise_tile(t, ctx, str(tmp_path / name), bins=bins) for t in tasks]
        if drop is not None:
            results[drop] = {"ok": False, "tile": tasks[drop].key, "error": "its worker died"}
        for t in tasks:
            r = pipeline.run_chunk(t, ctx, bins={**bins, "noise": results})
            assert r.timings["noise"] > 0
        got = _layers(root / name)
        for layer in LAYERS:
            assert np.array_equal(got[layer], want[layer], equal_nan=True), (name, layer)


@pytest.mark.cluster
@pytest.mark.slow
def test_a_job_runs_the_noise_tasks_and_writes_the_same_mosaic(town, monkeypatch):
    """The whole job (in-process threads): one noise task per tile, the mosaic of a job without the
    scratch store."""
    from pointmill.service.jobs import run
    from pointmill.service.machine import JobState

    root, db = town
    monkeypatch.setenv("POINTMILL_INPROCESS_POINTS", "1e9")
    a = run(_spec(root, db, "job_scratch.zarr"), n_workers=2)
    b = run(_spec(root, db, "job_direct.zarr"), n_workers=2, scratch=False)
    assert a.state is JobState.SUCCEEDED and b.state is JobState.SUCCEEDED
    assert a.extras["scratch"]["noise_tasks"] == 6
    ga, gb = _layers(root / "job_scratch.zarr"), _layers(root / "job_direct.zarr")
    for layer in LAYERS:
        assert np.array_equal(ga[layer], gb[layer], equal_nan=True), layer
