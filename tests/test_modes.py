"""What a job may do to an existing output: ``full`` refuses it, ``resume`` finishes it (tiles
recorded as done from the same inputs are kept), ``replace`` recreates it; through the library
path (:func:`service.jobs.run`) and the service. Small scene: 60 m x 60 m, 9 chunks of 20 m."""
from __future__ import annotations

import hashlib
import shutil
import time

import numpy as np
import pytest
import zarr

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.job import prepare_job
from pointmill.service.jobs import run
from pointmill.service.modes import RECORD_GROUP, MosaicRecord, output_state
from pointmill.service.spec import JobSpec, SpecError
from pointmill.testing.synthetic import DEFAULT_BOUNDS, write_scene

pytestmark = pytest.mark.cluster

LAYERS = ("dsm", "dtm", "chm", "dtm_filled")
X0, Y0 = DEFAULT_BOUNDS[:2]
AREA = [X0, Y0, X0 + 60.0, Y0 + 60.0]


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


@pytest.fixture
def scene(tmp_path):
    write_scene(tmp_path / "laz", seed=4, bounds=tuple(AREA), density=4, tile=30)
    with Catalog(tmp_path / "cat.sqlite") as c:
        scan(c, [tmp_path / "laz"])
    return tmp_path


def spec(root, out="m.zarr", **kw) -> JobSpec:
    d = {"catalog": str(root / "cat.sqlite"), "output": str(root / out), "crs": "EPSG:25832", "area": AREA,
         "tile": 20.0, "cell": 1.0, "buffer": 10.0, "allow_seams": True, "noise": {"enabled": False}}
    d.update(kw)
    return JobSpec.parse(d)


def arrays(path) -> dict[str, np.ndarray]:
    g = zarr.open_group(str(path), mode="r")
    return {k: np.asarray(g[k][...]) for k in LAYERS}


def assert_same(a, b):
    for k in LAYERS:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


def test_full_into_an_existing_mosaic_is_refused_naming_the_modes(scene, client):
    r = run(spec(scene), client=client)
    assert r.state.value == "succeeded" and r.done == 9
    before = arrays(scene / "m.zarr")
    with pytest.raises(SpecError) as e:
        run(spec(scene), client=client)
    (field, msg), = e.value.errors
    assert field == "mode" and all(f"'{m}'" in msg for m in ("resume", "incremental", "replace"))
    assert_same(arrays(scene / "m.zarr"), before)  # untouched


def test_the_record_holds_each_done_chunks_fingerprint(scene, client):
    run(spec(scene), client=client)
    prepared = prepare_job(spec(scene), create_output=False)
    rec = zarr.open_group(str(scene / "m.zarr"), mode="r")[RECORD_GROUP]["done"]
    ti0, tj0 = prepared.layout.ti0, prepared.layout.tj0
    for t in prepared.tasks():
        assert bytes(np.asarray(rec[t.tj - tj0, t.ti - ti0, :])).hex() == hashlib.sha1(
            "".join(f"{f.path}|{f.fingerprint}|{hashlib.sha1(f.crs_wkt.encode()).hexdigest()}\n"
                    for f in sorted(t.files, key=lambda f: f.path)).encode()).hexdigest()
    # xarray sees only the layers
    import xarray as xr

    assert RECORD_GROUP not in xr.open_zarr(str(scene / "m.zarr")).variables


def test_resume_finishes_an_interrupted_job_and_equals_a_full_run(scene, client):
    ref = run(spec(scene, out="ref.zarr"), client=client)
    assert ref.done == 9
    # an interrupted run: 4 of the 9 tiles written
    s = spec(scene)
    first = prepare_job(s, only_tiles={(t.ti, t.tj) for t in list(prepare_job(s, create_output=False).tasks())[:4]})
    r1 = run(s, prepared=first, client=client)
    assert (r1.state.value, r1.done) == ("succeeded", 4)
    r2 = run(spec(scene, mode="resume"), client=client)
    assert (r2.state.value, r2.skipped, r2.done) == ("succeeded", 4, 5)
    assert_same(arrays(scene / "m.zarr"), arrays(scene / "ref.zarr"))
    r3 = run(spec(scene, mode="resume"), client=client)  # nothing left to do
    assert (r3.skipped, r3.done) == (9, 0)


def test_resume_without_a_mosaic_is_a_full_run(scene, client):
    r = run(spec(scene, mode="resume"), client=client)
    assert (r.state.value, r.done, r.skipped) == ("succeeded", 9, 0)


def test_resume_recomputes_tiles_whose_inputs_changed_or_vanished(scene, client):
    run(spec(scene), client=client)
    # one file removed, another replaced by a new survey of the same place
    files = sorted((scene / "laz").glob("*.laz"))
    removed, changed = files[0], files[-1]
    removed.unlink()
    other = write_scene(scene / "other", seed=9, bounds=tuple(AREA), density=4, tile=30)[1]
    time.sleep(0.01)
    shutil.copy(next(p for p in other if p.name == changed.name), changed)
    with Catalog(scene / "cat.sqlite") as c:
        scan(c, [scene / "laz"])
    r = run(spec(scene, mode="resume"), client=client)
    assert r.state.value == "succeeded" and 0 < r.skipped < 9 and r.done + r.empty + r.skipped >= 9
    ref = run(spec(scene, out="fresh.zarr"), client=client)
    assert ref.state.value == "succeeded"
    assert_same(arrays(scene / "m.zarr"), arrays(scene / "fresh.zarr"))


def test_resume_writes_empty_the_tiles_whose_every_file_is_gone(scene, client):
    """Tiles of 10 m with a 2 m buffer well inside a removed file (x 10-40 m, y 0-30 m of the
    scene) are fed by no file any more: a full run leaves them empty, so the resumed job must
    empty them too."""
    first = run(spec(scene, tile=10.0, buffer=2.0), client=client)
    gone = scene / "laz" / "urban_16667_190000.laz"
    gone.unlink()
    with Catalog(scene / "cat.sqlite") as c:
        scan(c, [scene / "laz"])
    r = run(spec(scene, tile=10.0, buffer=2.0, mode="resume"), client=client)
    ref = run(spec(scene, out="fresh.zarr", tile=10.0, buffer=2.0), client=client)
    assert r.state.value == "succeeded" and first.total == r.total == 36
    assert ref.total == 34  # tiles (50002, 570000) and (50002, 570001) have no file left
    got, want = arrays(scene / "m.zarr"), arrays(scene / "fresh.zarr")
    assert np.isnan(got["dsm"][-20:, 20:30]).all()  # the two tiles, south row first from the bottom
    assert_same(got, want)


def test_resume_with_other_options_is_refused_naming_them(scene, client):
    run(spec(scene), client=client)
    with pytest.raises(SpecError) as e:
        prepare_job(spec(scene, mode="resume", dtm={"max_edge": 5.0}, cell=0.5))
    fields = {f for f, _ in e.value.errors}
    assert {"dtm", "cell"} <= fields and all("replace" in m or "keeps" in m for _, m in e.value.errors)


def test_replace_recreates_the_mosaic_with_another_grid(scene, client):
    run(spec(scene), client=client)  # on the same workers, which keep the first mosaic's writer open
    r = run(spec(scene, mode="replace", tile=30.0), client=client)
    assert r.state.value == "succeeded" and r.done == 6
    g = zarr.open_group(str(scene / "m.zarr"), mode="r")
    assert g.attrs["pointmill:layout"]["tile"] == 30.0 and g.attrs["pointmill:spec"]["mode"] == "replace"
    ref = run(spec(scene, out="ref30.zarr", tile=30.0), client=client)
    assert ref.done == 6
    assert_same(arrays(scene / "m.zarr"), arrays(scene / "ref30.zarr"))
    assert not list(scene.glob(".m.zarr.replaced-*"))


def test_replace_never_deletes_what_is_not_a_mosaic(scene):
    keep = scene / "m.zarr"
    keep.mkdir()
    (keep / "thesis.tex").write_text("years of work")
    assert output_state(str(keep)) == "other"
    for mode in ("full", "replace", "resume", "incremental"):
        with pytest.raises(SpecError, match="is not a pointmill mosaic"):
            prepare_job(spec(scene, mode=mode))
    assert (keep / "thesis.tex").read_text() == "years of work"


def test_replace_fails_before_deleting_when_planning_fails(scene, client):
    run(spec(scene), client=client)
    before = arrays(scene / "m.zarr")
    with pytest.raises(SpecError):
        prepare_job(spec(scene, mode="replace", area=[0.0, 0.0, 60.0, 60.0]))  # no data there
    assert_same(arrays(scene / "m.zarr"), before)


def test_an_empty_folder_is_no_mosaic(scene, client):
    (scene / "m.zarr").mkdir()
    assert run(spec(scene), client=client).done == 9


def test_record_marks_and_clears():
    import tempfile

    from pointmill.catalog.grid import MosaicLayout, TileGrid
    from pointmill.workers.writer import create_mosaic, mosaic_arrays

    with tempfile.TemporaryDirectory() as d:
        layout = MosaicLayout(TileGrid(10.0, 1.0), 3, 4, 5, 6)
        out = f"{d}/r.zarr"
        create_mosaic(out, layout, "EPSG:25832", mosaic_arrays(layout, ["dsm"], []))
        rec = MosaicRecord.ensure(out, [3, 4, 5, 6], "k")
        assert rec.fresh and rec.marked() == set()
        fp = hashlib.sha1(b"x").hexdigest()
        rec.set("t_4_6", fp)
        rec.set("t_9_9", fp)  # outside: ignored
        again = MosaicRecord.ensure(out, [3, 4, 5, 6], "k")
        assert not again.fresh and again.marked() == {(4, 6)}
        assert again.get(["t_4_6", "t_3_4", "nonsense"]) == {"t_4_6": fp}
        again.clear("t_4_6")
        assert again.marked() == set()
        other = MosaicRecord.ensure(out, [3, 4, 5, 6], "another spec")  # other options: a new, empty record
        assert other.fresh


def test_a_service_job_picked_up_again_resumes_instead_of_replacing(tmp_path):
    """After a crash, a 'replace' (or 'full') job must not delete the tiles it already wrote."""
    from pointmill.service.config import load_settings
    from pointmill.service.server import Service
    from pointmill.service.store import MemoryStore

    svc = Service(load_settings(None, store=":memory:", input_roots=[str(tmp_path)], output_roots=[str(tmp_path)]),
                  store=MemoryStore(), checker=lambda s: None)
    for mode in ("replace", "full", "incremental"):
        job = svc.submit({"catalog": str(tmp_path / "c.sqlite"), "output": str(tmp_path / f"{mode}.zarr"),
                          "crs": "EPSG:25832", "mode": mode})
        first = svc._next_job()
        assert first.id == job.id and first.runs == 1 and first.spec["mode"] == mode
        svc._resume = [job.id]  # what start() finds after a crash
        again = svc._next_job()
        assert again.runs == 2 and again.spec["mode"] == ("incremental" if mode == "incremental" else "resume")
        svc.store.set_state(job.id, "succeeded")
