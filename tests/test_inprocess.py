"""A small job runs in this process, on threads (issue #16.2): the same mosaic, cell for cell, as on
worker processes; the threshold comes from the plan's point estimate (POINTMILL_INPROCESS_POINTS)."""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service import cluster
from pointmill.service.job import prepare_job
from pointmill.service.jobs import run
from pointmill.service.machine import JobState
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

BOUNDS = (499800.0, 5699800.0, 500000.0, 5700000.0)  # 200 m × 200 m: 2 × 2 tiles of 100 m


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    root = tmp_path_factory.mktemp("inproc")
    scene = make_scene(seed=5, bounds=BOUNDS, kind="urban")
    pts = sample_points(scene, density=3.0, seed=5)
    write_tiles(scene, pts, root / "tiles", tile=100.0)
    db = root / "catalog.sqlite"
    with Catalog(db) as cat:
        scan(cat, [root / "tiles"])
    return root, db


def _spec(root, db, name):
    return JobSpec.parse({"catalog": str(db), "output": str(root / name), "crs": "EPSG:25832",
                          "area": list(BOUNDS), "tile": 100.0, "cell": 1.0, "mode": "replace"})


def test_the_threshold_follows_the_plan_and_the_environment(town, monkeypatch):
    root, db = town
    p = prepare_job(_spec(root, db, "unused.zarr"), create_output=False)
    est = float(p.plan.tile_points().sum())
    assert 100_000 < est < cluster.SMALL_JOB_POINTS
    # each chunk carries its share of that estimate (the driver starts the largest first)
    tasks = list(p.plan.tasks())
    assert [t.points for t in tasks] == [float(v) for v in p.plan.tile_points()] and min(t.points for t in tasks) > 0
    monkeypatch.delenv("POINTMILL_INPROCESS_POINTS", raising=False)
    assert cluster.is_small(p)
    assert cluster.local_options(p, 2) == {"processes": False, "n_workers": 1, "threads_per_worker": 2}
    monkeypatch.setenv("POINTMILL_INPROCESS_POINTS", str(int(est) - 1))
    assert not cluster.is_small(p) and cluster.local_options(p, 2) == {}
    monkeypatch.setenv("POINTMILL_INPROCESS_POINTS", "0")
    assert not cluster.is_small(p)


@pytest.mark.cluster
@pytest.mark.slow
def test_in_process_threads_give_the_mosaic_of_worker_processes(town, monkeypatch):
    root, db = town
    monkeypatch.delenv("POINTMILL_INPROCESS_POINTS", raising=False)
    a = run(_spec(root, db, "threads.zarr"), n_workers=2)
    assert a.extras["local_cluster"]["processes"] is False and a.extras["local_cluster"]["threads"] == 2
    monkeypatch.setenv("POINTMILL_INPROCESS_POINTS", "0")
    b = run(_spec(root, db, "processes.zarr"), n_workers=2)
    assert b.extras["local_cluster"] == {"processes": True, "workers": 2}
    assert a.state is JobState.SUCCEEDED and b.state is JobState.SUCCEEDED
    assert (a.done, a.points) == (b.done, b.points) and a.points > 100_000
    ga, gb = zarr.open_group(str(root / "threads.zarr"), mode="r"), zarr.open_group(str(root / "processes.zarr"),
                                                                                        mode="r")
    for name in ("dsm", "dtm", "chm", "dtm_filled"):
        x, y = ga[name][:], gb[name][:]
        assert np.isfinite(x).sum() > 30_000, name
        assert np.array_equal(x, y, equal_nan=True), name  # cell for cell


@pytest.mark.cluster
def test_the_cluster_started_while_planning_is_taken_only_when_the_plan_wants_its_kind():
    from distributed import Client

    seen = []
    early = cluster.EarlyCluster.start(True, 2, on_ready=lambda c: seen.append(sum(c.nthreads().values())))
    got = early.take(cluster.early_options(True, 2))
    assert got is not None and seen == [2]
    c, stack = got
    with stack, Client(c) as client:
        assert client.submit(lambda x: x + 1, 41).result() == 42
    # a plan asking for worker processes: the early in-process cluster is closed, not handed out
    early = cluster.EarlyCluster.start(True, 2)
    assert early.take({}) is None and early.cluster.status.name == "closed"
    assert cluster.same_local({}, {"memory_limit": "1GiB"}) and not cluster.same_local({}, cluster.early_options(True, 2))
