"""A user 7-parameter Helmert given in the job spec reaches the reader and the report."""
from __future__ import annotations

import numpy as np
import pytest
from pyproj import Transformer

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.job import prepare_job
from pointmill.service.spec import JobSpec, SpecError
from pointmill.workers.reader import read_chunk
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles


def test_helmert_option_is_validated():
    base = {"catalog": "c.sqlite", "output": "o.zarr", "crs": "EPSG:25832"}
    with pytest.raises(SpecError, match="convention"):
        JobSpec.parse({**base, "helmert": [{"source": "EPSG:25833", "tx": 1.0}]})
    with pytest.raises(SpecError, match="helmert.0.tq|tq"):
        JobSpec.parse({**base, "helmert": [{"source": "EPSG:25833", "tq": 1.0, "convention": "position_vector"}]})


def test_helmert_from_job_spec_moves_points_as_proj_does(tmp_path):
    scene = make_scene(seed=2, bounds=(500000.0, 5700000.0, 500100.0, 5700100.0), kind="flat")
    pts = sample_points(scene, density=4.0, seed=2)
    write_tiles(scene, pts, tmp_path / "t", tile=100.0, crs_of=lambda ti, tj: "EPSG:25833")
    with Catalog(tmp_path / "c.sqlite") as cat:
        scan(cat, [tmp_path / "t"])
    h = {"source": "EPSG:25833", "tx": 5.0, "ty": -3.0, "tz": 2.0, "rx": 0.1, "ry": 0.0, "rz": -0.2, "s": 1.5,
         "convention": "position_vector"}
    base = {"catalog": str(tmp_path / "c.sqlite"), "crs": "EPSG:25832", "tile": 100.0, "cell": 1.0,
            "area": [500000.0, 5700000.0, 500100.0, 5700100.0], "buffer": 20.0,
            "allow_seams": True}
    plain = prepare_job(JobSpec.parse({**base, "output": str(tmp_path / "a.zarr")}), create_output=False)
    user = prepare_job(JobSpec.parse({**base, "output": str(tmp_path / "b.zarr"), "helmert": [h]}),
                       create_output=False)
    (desc,) = [t["description"] for t in user.report_extras["transforms"].values()]
    assert "elmert" in desc
    task = next(iter(user.tasks()))
    a, _ = read_chunk(task, plain.context.crs_wkt, cache=None, transforms=plain.context.transforms)
    b, _ = read_chunk(task, user.context.crs_wkt, cache=None, transforms=user.context.transforms)
    # the same pipeline written by hand: UTM 33 -> geocentric -> Helmert -> UTM 32 (GRS80 throughout)
    hand = Transformer.from_pipeline(
        "+proj=pipeline +step +inv +proj=utm +zone=33 +ellps=GRS80 +step +proj=cart +ellps=GRS80 "
        "+step +proj=helmert +x=5 +y=-3 +z=2 +rx=0.1 +ry=0 +rz=-0.2 +s=1.5 +convention=position_vector "
        "+step +inv +proj=cart +ellps=GRS80 +step +proj=utm +zone=32 +ellps=GRS80")
    to33 = Transformer.from_crs(25832, 25833, always_xy=True)
    x33, y33 = to33.transform(a.x + a.origin[0], a.y + a.origin[1])
    ex, ey, ez = hand.transform(x33, y33, a.z)
    # points near the buffer's edge may enter or leave the box: compare the common ones by nearest match
    from scipy.spatial import cKDTree

    d, i = cKDTree(np.column_stack([b.x + b.origin[0], b.y + b.origin[1]])).query(np.column_stack([ex, ey]))
    close = d < 0.01
    assert close.mean() > 0.9
    assert np.max(d[close]) < 1e-3
    np.testing.assert_allclose(b.z[i[close]], ez[close], atol=1e-3)
    shift = np.hypot(np.mean(ex - (a.x + a.origin[0])), np.mean(ey - (a.y + a.origin[1])))
    assert shift > 3.0  # the Helmert really moved them
