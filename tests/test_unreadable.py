"""One bad file never costs good tiles (issue #13.2): a file that cannot be decoded at run time is
left out of every chunk that needed it, the job ends ``succeeded_with_warnings`` naming the file and
those tiles in ``lost_files``, and every other tile equals a clean run's, cell for cell; with and
without the scratch store."""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.jobs import run
from pointmill.service.machine import JobState
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

BOUNDS = (499800.0, 5699800.0, 500400.0, 5700000.0)  # 600 m × 200 m: 6 × 2 tiles of 100 m


@pytest.fixture(scope="module")
def strip(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    scene = make_scene(seed=3, bounds=BOUNDS, kind="urban")
    pts = sample_points(scene, density=3.0, seed=3)
    paths = write_tiles(scene, pts, root / "tiles", tile=100.0)
    db = root / "catalog.sqlite"
    with Catalog(db) as cat:
        scan(cat, [root / "tiles"])
    return root, db, paths


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as c, \
            Client(c) as cl:
        yield cl


def _spec(root, db, name):
    return JobSpec.parse({"catalog": str(db), "output": str(root / name), "crs": "EPSG:25832",
                          "area": list(BOUNDS), "tile": 100.0, "cell": 1.0, "noise": {"enabled": False}})


@pytest.mark.cluster
@pytest.mark.parametrize("scratch", [True, False])
def test_a_file_unreadable_at_run_time_costs_only_its_points(strip, client, tmp_path, scratch):
    root, db, paths = strip
    clean = run(_spec(root, db, "clean.zarr").model_copy(update={"mode": "replace"}), client=client)
    assert clean.state is JobState.SUCCEEDED
    bad = next(p for p in paths if p.name.endswith("_4998_56998.laz"))  # the south-west corner file
    good_bytes = bad.read_bytes()
    try:
        import laspy

        with laspy.open(str(bad)) as r:
            start = r.header.offset_to_point_data
        bad.write_bytes(good_bytes[: start + (len(good_bytes) - start) // 3])  # truncated after the scan
        spec = _spec(tmp_path, db, f"bad-{scratch}.zarr")
        rep = run(spec, client=client, scratch=scratch)
    finally:
        bad.write_bytes(good_bytes)
    # every tile written, none failed; the file quarantined, named with the tiles computed without it
    assert rep.state is JobState.SUCCEEDED_WITH_WARNINGS and rep.failed == 0
    assert rep.done + rep.empty == 12  # the corner tile held only the bad file's points (its DTM may be filled)
    assert str(bad) in rep.error
    (entry,) = rep.lost_files
    assert (entry["path"], entry["stage"], entry["kind"]) == (str(bad), "read", "skipped")
    assert str(bad) in entry["reason"] and entry["points"] > 0
    # the tiles whose buffered box meets the corner file: its own and its neighbours within the buffer
    from pointmill.service.job import prepare_job

    hit = sorted(t.key for t in prepare_job(spec, create_output=False).tasks()
                 if any(f.path == str(bad) for f in t.files))
    assert "t_4998_56998" in hit and len(hit) < 12
    assert entry["tiles"] == hit and entry["chunks"] == len(hit)
    assert {w["chunk"] for w in rep.warnings} == set(entry["tiles"])
    a = zarr.open_group(str(root / "clean.zarr"), mode="r")
    b = zarr.open_group(spec.output, mode="r")
    for name in ("dsm", "dtm", "chm", "dtm_filled"):
        x, y = a[name][:], b[name][:]
        # rows north-up: the two tile rows are 0:100 (north, tj 56999) and 100:200; columns per tile
        for tj, rows in ((56999, slice(0, 100)), (56998, slice(100, 200))):
            for k, ti in enumerate(range(4998, 5004)):
                cols = slice(100 * k, 100 * (k + 1))
                same = np.array_equal(x[rows, cols], y[rows, cols], equal_nan=True)
                if f"t_{ti}_{tj}" in entry["tiles"]:
                    continue
                assert same, (name, ti, tj)
        assert not np.array_equal(x[100:200, 0:100], y[100:200, 0:100], equal_nan=True), name


def _hog(task, ctx):
    """A chunk function that needs far more memory than its worker may have."""
    import time

    blocks = []
    for _ in range(40):
        blocks.append(np.ones(25 << 20, np.uint8))  # 25 MiB at a time, touched
        time.sleep(0.05)
    return {"points": 1, "status": "done"}


@pytest.mark.cluster
@pytest.mark.slow
def test_a_worker_killed_for_memory_is_reported_naming_the_chunk(tmp_path):
    from pointmill.service.runner import run_job

    from .test_runner import FakePrepared, tasks_for

    prepared = FakePrepared(tasks_for(1), tmp_path)
    rep = run_job(None, prepared=prepared, chunk_fn=_hog, n_workers=1, memory_limit="600MiB", local=False,
                  max_attempts=1)
    assert rep.state is JobState.FAILED
    (f,) = rep.failures
    assert f["key"] == "t_0_0" and f["type"] == "MemoryError"
    assert "t_0_0" in f["error"] and "killed for memory" in f["error"] and "600 MiB limit" in f["error"]
    kills = rep.extras["memory_kills"]
    assert kills and all(k["limit_mb"] == 600 for k in kills) and ["t_0_0"] in [k["chunks"] for k in kills]
