"""Transforms are chosen once, when the job is prepared: workers apply the planned operation
(its PROJ pipeline string, or the user's Helmert) and never plan one of their own."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import zarr

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.job import prepare_job
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles
from pointmill.workers.pipeline import run_chunk
from pointmill.workers.reader import read_chunk

BOUNDS = (500000.0, 5700000.0, 500100.0, 5700100.0)


@pytest.fixture(scope="module")
def utm33(tmp_path_factory):
    """A 100 m tile of an urban scene, delivered in UTM 33 for a mosaic in UTM 32."""
    root = tmp_path_factory.mktemp("planned")
    scene = make_scene(seed=9, bounds=BOUNDS, kind="urban")
    pts = sample_points(scene, density=6.0, seed=9)
    write_tiles(scene, pts, root / "t", tile=100.0, crs_of=lambda ti, tj: "EPSG:25833")
    with Catalog(root / "c.sqlite") as cat:
        scan(cat, [root / "t"])
    return root


def _prepare(root, name):
    spec = JobSpec.parse({"catalog": str(root / "c.sqlite"), "output": str(root / f"{name}.zarr"),
                          "crs": "EPSG:25832", "area": list(BOUNDS), "tile": 100.0, "cell": 1.0,
                          "buffer": 20.0, "noise": {"enabled": False}, "products": ["dsm"]})
    return prepare_job(spec)


def _no_planning(monkeypatch):
    """Any attempt to choose an operation in the worker fails the test."""
    import pyproj

    from pointmill.catalog import transform

    def refuse(*a, **k):
        raise AssertionError("a worker planned a transformation")

    for name in ("plan_transform", "_plan_transform", "TransformerGroup"):
        monkeypatch.setattr(transform, name, refuse)
    monkeypatch.setattr(pyproj.Transformer, "from_crs", staticmethod(refuse))
    monkeypatch.setattr(pyproj.transformer, "TransformerGroup", refuse)


def test_the_context_carries_the_reported_operation(utm33):
    prepared = _prepare(utm33, "report")
    (src, plan), = [(s, p) for s, p in prepared.context.transforms if not p.noop]
    reported = prepared.report_extras["transforms"]["EPSG:25833"]  # keyed by the source CRS's name
    assert reported["pipeline"] == plan.pipeline and reported["description"] == plan.description
    assert "+proj=utm" in plan.pipeline and "+zone=33" in plan.pipeline


def test_worker_applies_exactly_the_planned_operation_and_never_plans(utm33, monkeypatch):
    """Planning chose operation A; the worker's own PROJ would choose B (the usual UTM 33 -> 32).
    A is B followed by a 3 m east, 2 m south shift: the tile comes out shifted by exactly that."""
    plain = _prepare(utm33, "plain")
    shifted = _prepare(utm33, "shifted")
    (src, plan), = [(s, p) for s, p in plain.context.transforms if not p.noop]
    a = dataclasses.replace(plan, pipeline=plan.pipeline + " +step +proj=affine +xoff=3 +yoff=-2",
                            description="B, then 3 m east and 2 m south")
    ctx = dataclasses.replace(shifted.context, transforms=((src, a),))
    (task,) = list(plain.tasks())

    _no_planning(monkeypatch)
    res_plain = run_chunk(task, plain.context)
    res_shifted = run_chunk(task, ctx)
    (path,) = [f.path for f in task.files]
    assert res_plain.transforms == {path: plan.pipeline} and res_shifted.transforms == {path: a.pipeline}
    p = np.asarray(zarr.open_group(plain.context.output, mode="r")["dsm"][:])
    s = np.asarray(zarr.open_group(ctx.output, mode="r")["dsm"][:])
    # rows run north to south: 3 cells east, 2 cells south; compare away from the shifted edges
    np.testing.assert_array_equal(s[2 + 5:-5, 3 + 5:-5], p[5:-7, 5:-8])
    assert np.isfinite(p[5:-7, 5:-8]).mean() > 0.99


def test_reader_refuses_a_file_whose_crs_has_no_planned_operation(utm33):
    from pointmill.catalog.errors import CRSError

    prepared = _prepare(utm33, "missing")
    (task,) = list(prepared.tasks())
    with pytest.raises(CRSError) as e:
        read_chunk(task, prepared.context.crs_wkt, transforms=(), cache=None)
    assert task.files[0].path in str(e.value) and "no transformation was planned" in str(e.value)
