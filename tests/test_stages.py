"""One Stage type, one registry: a toy stage registered from here runs through a job; a type is
registered once; both spellings of a job's stages are the same job; the buffer is the chained reach."""
from __future__ import annotations

import math
from typing import ClassVar

import laspy
import numpy as np
import pytest
import zarr
from pydantic import Field

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.job import prepare_job, run_serial
from pointmill.service.modes import option_mismatches, processing_options, spec_hash
from pointmill.service.spec import JobSpec, SpecError
from pointmill.testing.synthetic import DEFAULT_BOUNDS, write_scene
from pointmill.workers.events import reporting
from pointmill.workers.stages import (Layer, Stage, StageRegistryError, describe, make_stage, register,
                                      stage_types, unregister)

X0, Y0 = DEFAULT_BOUNDS[:2]
AREA = [X0, Y0, X0 + 40.0, Y0 + 40.0]


class PointCount(Stage):
    """Points per cell of the base grid (every point the reader kept, noise or not)."""

    type: ClassVar[str] = "point_count"
    description: ClassVar[str] = "number of points per cell"

    min_z: float = Field(-1e6, description="count only the points at least this high (m)")

    def outputs(self, layout):
        n = layout.grid.cells_per_tile
        return (Layer("point_count", ("y", "x"), "float32", np.nan, (n, n),
                      {"long_name": "points per cell", "units": "1"}, reduction="max"),)

    def __call__(self, chunk, layers, window):
        keep = chunk.z >= self.min_z
        flat = window.flat_index(chunk.x[keep], chunk.y[keep])
        h, w = window.shape
        layers["point_count"] = np.bincount(flat[flat >= 0], minlength=h * w).reshape(h, w).astype(np.float64)
        return chunk, layers


@pytest.fixture
def point_count():
    register(PointCount)
    yield PointCount
    unregister("point_count")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("stages")
    _, paths = write_scene(root / "laz", seed=3, bounds=tuple(AREA), density=3, tile=20)
    with Catalog(root / "cat.sqlite") as c:
        scan(c, [root / "laz"])
    return root, paths


def test_a_type_is_registered_once(point_count):
    with pytest.raises(StageRegistryError, match="'point_count' is already registered"):
        register(PointCount)

    class OtherDsm(Stage):
        type: ClassVar[str] = "dsm"

    with pytest.raises(StageRegistryError, match="'dsm' is already registered"):
        register(OtherDsm)
    assert stage_types()["dsm"].__name__ == "DsmStage"
    with pytest.raises(StageRegistryError):
        register(int)


def test_records_name_their_options_and_defaults(point_count):
    rec = {r["name"]: r for r in describe()}
    assert list(rec)[:6] == ["noise", "ground", "dsm", "dtm", "chm", "morphology"]
    (opt,) = rec["point_count"]["options"]
    assert opt == {"name": "min_z", "type": "float", "default": -1e6,
                   "description": "count only the points at least this high (m)"}
    dtm = {o["name"]: o for o in rec["dtm"]["options"]}
    assert dtm["max_gap"]["default"] == 50.0 and "circumcircle" in dtm["max_gap"]["description"]
    assert rec["dtm"]["requires"] == ["ground"] and rec["chm"]["requires"] == ["dsm", "dtm"]
    slope = [o for o in rec["ground"]["options"] if o["name"] == "slope" and o.get("method") == "smrf"]
    assert slope and slope[0]["default"] == 0.15


def test_a_toy_stage_runs_through_a_job(scene, point_count, tmp_path):
    root, paths = scene
    job = tmp_path / "job.toml"
    job.write_text(f"""
catalog = "{root / 'cat.sqlite'}"
output = "{tmp_path / 'm.zarr'}"
crs = "EPSG:25832"
tile = 20.0
cell = 1.0

[[stages]]
type = "noise"

[[stages]]
type = "ground"
method = "smrf"
window = 12.0

[[stages]]
type = "dsm"

[[stages]]
type = "point_count"
min_z = -1000.0
""")
    spec = JobSpec.from_toml(job)
    assert [s.type for s in spec.stages] == ["noise", "ground", "dsm", "point_count"]
    assert spec.products == ["dsm", "point_count"]  # every stage that writes layers
    assert spec.stage("ground").params.window == 12.0
    events = []
    with reporting(lambda name, info: events.append(name)):
        results = run_serial(spec)
    # progress: one event per stage as it starts, by its type, the toy stage too
    chunks = " ".join(events).replace("read read", "read").split("write")
    assert [c.split() for c in chunks[:-1]] == [
        ["read", "noise", "ground", "dsm", "point_count"] if "noise" in r.timings else ["read"] for r in results]
    assert sum(1 for r in results if "point_count" in r.timings) >= 4
    g = zarr.open_group(str(tmp_path / "m.zarr"), mode="r")
    got = np.asarray(g["point_count"][:])
    assert "dtm" not in g and g.attrs["pointmill:arrays"]["point_count"]["reduction"] == "max"
    # the truth: every point of the files, binned on the global 1 m grid
    xs, ys = [], []
    for p in paths:
        las = laspy.read(p)
        xs.append(np.asarray(las.x))
        ys.append(np.asarray(las.y))
    X, Y = np.concatenate(xs), np.concatenate(ys)
    lay = g.attrs["pointmill:layout"]
    ti0, tj0, ti1, tj1 = lay["tiles"]
    n = int(round(lay["tile"] / lay["cell"]))
    col = np.floor(X / 1.0).astype(np.int64) - ti0 * n
    row = (tj1 + 1) * n - 1 - np.floor(Y / 1.0).astype(np.int64)
    want = np.zeros(got.shape)
    np.add.at(want, (row, col), 1)
    assert want.sum() == len(X) > 4000
    np.testing.assert_array_equal(got, want)
    # and the overview keeps the declared reduction: the most points of any child cell
    ov = np.asarray(g["overviews/1/point_count"][:])
    np.testing.assert_array_equal(ov[:want.shape[0] // 2, :want.shape[1] // 2],
                                  want.reshape(want.shape[0] // 2, 2, want.shape[1] // 2, 2).max(axis=(1, 3)))


def test_products_can_name_a_registered_stage(point_count):
    spec = JobSpec.parse({"catalog": "c", "output": "o", "crs": "EPSG:2154", "products": ["dsm", "point_count"]})
    assert [s.type for s in spec.stages] == ["noise", "dsm", "point_count"] and spec.products == ["dsm", "point_count"]


BASE = {"catalog": "c", "output": "o", "crs": "EPSG:2154"}


def _explicit(*stages, **kw):
    return JobSpec.parse({**BASE, "stages": list(stages), **kw})


def test_both_spellings_are_one_job():
    short = JobSpec.parse({**BASE, "products": ["dtm", "dsm", "chm"], "ground": {"method": "pmf", "slope": 0.5},
                           "dtm": {"max_gap": 30.0}, "noise": {"sor_k": 10}})
    long = _explicit({"type": "noise", "sor_k": 10}, {"type": "ground", "method": "pmf", "slope": 0.5},
                     {"type": "dsm"}, {"type": "dtm", "max_gap": 30.0}, {"type": "chm"})
    assert short.stages == long.stages and short.products == long.products == ["dsm", "dtm", "chm"]
    assert processing_options(short) == processing_options(long) and spec_hash(short) == spec_hash(long)
    assert short.effective_buffer() == long.effective_buffer()
    # what a mosaic stores of either parses back to the same job, and matches the other spelling
    for a, b in ((short, long), (long, short)):
        stored = a.model_dump(mode="json")
        assert "ground" not in stored and stored["stages"][1]["method"] == "pmf"
        assert option_mismatches(stored, b) == []
        assert spec_hash(JobSpec.parse(stored)) == spec_hash(b)
    # a mosaic made before [[stages]] existed stored the tables: the same job too
    old = {**BASE, "products": ["dsm", "dtm", "chm"], "ground": {"method": "pmf", "preset": None, "slope": 0.5},
           "noise": {"sor_k": 10}, "dsm": {"fill_holes": 3},
           "dtm": {"max_gap": 30.0, "max_edge": None, "max_fill": 10.0, "fill": "nearest", "thin": 1.0},
           "morphology": {}}
    assert option_mismatches(old, long) == []
    # a preset is a spelling of its parameters
    urban = JobSpec.parse({**BASE, "ground": {"method": "smrf", "preset": "urban"}})
    spelled = dict(urban.stage("ground").params.model_dump(), method="smrf")
    assert spec_hash(JobSpec.parse({**BASE, "ground": spelled})) == spec_hash(urban)
    # a disabled noise stage is no stage
    assert spec_hash(JobSpec.parse({**BASE, "noise": {"enabled": False}})) == spec_hash(
        _explicit({"type": "ground"}, {"type": "dsm"}, {"type": "dtm"}, {"type": "chm"}))


def test_a_changed_option_is_named_by_its_stage():
    a = JobSpec.parse({**BASE, "dtm": {"max_gap": 30.0}})
    b = _explicit({"type": "noise"}, {"type": "ground"}, {"type": "dsm"}, {"type": "dtm", "max_gap": 40.0},
                  {"type": "chm"})
    assert option_mismatches(a.model_dump(mode="json"), b) == [("dtm", {"max_gap": 30.0}, {"max_gap": 40.0})]
    assert spec_hash(a) != spec_hash(b)
    c = _explicit({"type": "noise"}, {"type": "ground"}, {"type": "dsm"}, {"type": "dtm", "max_gap": 30.0})
    assert option_mismatches(a.model_dump(mode="json"), c) == [
        ("chm", a.stage("chm").canonical(), "no such stage"), ("products", ["dsm", "dtm", "chm"], ["dsm", "dtm"])]


def test_resuming_in_the_other_spelling_is_the_same_job(scene, tmp_path):
    root, _ = scene
    common = {"catalog": str(root / "cat.sqlite"), "output": str(tmp_path / "m.zarr"), "crs": "EPSG:25832",
              "tile": 20.0, "cell": 1.0}
    prepare_job(JobSpec.parse({**common, "ground": {"method": "csf"}, "products": ["dsm", "dtm"]}))
    same = JobSpec.parse({**common, "mode": "resume", "stages": [
        {"type": "noise"}, {"type": "ground", "method": "csf"}, {"type": "dsm"}, {"type": "dtm"}]})
    prep = prepare_job(same)
    assert not prep.record.fresh  # the record of done tiles is kept: the same key
    other = JobSpec.parse({**common, "mode": "resume", "stages": [
        {"type": "noise"}, {"type": "ground", "method": "smrf"}, {"type": "dsm"}, {"type": "dtm"}]})
    with pytest.raises(SpecError) as e:
        prepare_job(other)
    assert [f for f, _ in e.value.errors] == ["ground", "buffer"]  # CSF's and SMRF's reaches differ too


def _old_buffer(r: dict, cell: float) -> float:
    """service/spec.py's rule before stages were data: noise, then max(DSM, ground + DTM), then morphology."""
    dtm = r.get("dtm", 0.0)
    need = r.get("noise", 0.0) + max(r.get("dsm", 0.0), r["ground"] + dtm if dtm else 0.0) + r.get("morphology", 0.0)
    return math.ceil(need / cell - 1e-9) * cell


@pytest.mark.parametrize("opts", [
    {}, {"cell": 0.5}, {"ground": {"method": "pmf"}}, {"ground": {"method": "csf"}}, {"ground": {"method": "ptin"}},
    {"ground": {"method": "existing"}}, {"noise": {"enabled": False}}, {"dsm": {"fill_holes": 0}},
    {"dtm": {"max_gap": 5.0, "max_fill": 2.0}}, {"products": ["dsm"]}, {"products": ["chm"]},
    {"products": ["dsm", "dtm", "chm", "morphology"]}, {"products": ["dsm", "morphology"], "cell": 0.5},
    {"ground": {"method": "existing"}, "dsm": {"fill_holes": 40}, "products": ["dsm", "dtm"]},
])
def test_the_buffer_is_the_chained_reach(opts):
    spec = JobSpec.parse({**BASE, **opts})
    assert spec.required_buffer() == _old_buffer(spec.stage_reaches(), spec.cell)


def test_stage_lists_are_checked():
    with pytest.raises(SpecError) as e:
        _explicit({"type": "noise"}, {"type": "dtm"})
    assert e.value.errors == [("stages", "stage 1 (dtm) needs 'ground' before it")]
    with pytest.raises(SpecError) as e:
        _explicit({"type": "ground"}, {"type": "ground"}, {"type": "dsm"})
    assert "runs each stage type once" in e.value.errors[0][1]
    with pytest.raises(SpecError) as e:
        _explicit({"type": "noise", "sor_k": 0}, {"type": "ground", "method": "smrf", "slop": 1},
                  {"type": "grond"}, {"type": "dtm", "thin": 0.3})
    fields = dict(e.value.errors)
    assert set(fields) == {"stages.0.sor_k", "stages.1.slop", "stages.2.type", "stages.3.thin"}
    assert "did you mean 'ground'" in fields["stages.2.type"] and "1/k" in fields["stages.3.thin"]
    with pytest.raises(SpecError) as e:
        _explicit({"type": "noise"}, {"type": "ground"}, {"type": "dsm"}, dtm={"max_gap": 3.0})
    assert e.value.errors[0][0] == "dtm" and "[[stages]]" in e.value.errors[0][1]
    with pytest.raises(SpecError) as e:
        _explicit({"type": "noise"}, {"type": "ground"}, {"type": "dsm"}, products=["dtm"])
    assert e.value.errors[0][0] == "products"
    with pytest.raises(SpecError) as e:
        _explicit({"type": "noise"}, {"type": "ground"})
    assert e.value.errors[0][0] == "stages" and "writes a layer" in e.value.errors[0][1]
    for bad in ([1], ["noise"], [{"type": ["x"]}], [{"type": "ground", "params": 3}],
                [{"type": "ground", "preset": ["urban"]}]):
        with pytest.raises(SpecError):
            JobSpec.parse({**BASE, "stages": bad})
    # the shorthand tables name their fields (noise and morphology: the first bad one)
    with pytest.raises(SpecError) as e:
        JobSpec.parse({**BASE, "ground": {"slope": -1}, "dtm": {"thin": 0.3}, "noise": {"sor_k": 0}})
    assert {f for f, _ in e.value.errors} == {"ground.slope", "dtm.thin", "noise.sor_k"}


def test_make_stage_validates_like_a_job():
    s = make_stage({"type": "ground", "method": "csf", "preset": "urban"})
    assert s.method == "csf" and s.neighbourhood(1.0) == s.params.neighbourhood() > 0
    assert make_stage(s.model_dump()) == s
    assert make_stage({"type": "dtm"}).neighbourhood(0.5) == pytest.approx(50.0 + 0.5 + 1e-3)


def test_the_readme_stages_example_is_the_tables_example():
    """README.md's [[stages]] job file is the same job as its city.toml (tables shorthand)."""
    import re
    import tomllib
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    tables = re.search(r"```toml\n(# city\.toml.*?)```", text, re.S).group(1)
    listed = re.search(r"<!-- stages job -->\n```toml\n(.*?)```", text, re.S).group(1)
    a, b = JobSpec.parse(tomllib.loads(tables)), JobSpec.parse(tomllib.loads(listed))
    assert [s.type for s in b.stages] == ["noise", "ground", "dsm", "dtm", "chm"]
    assert [s.canonical() for s in a.stages] == [s.canonical() for s in b.stages]
    assert a.products == b.products and spec_hash(a) == spec_hash(b)
    assert a.required_buffer() == b.required_buffer() == 150.0  # at 0.5 m cells (README: buffer)
