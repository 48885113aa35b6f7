"""``pointmill evaluate ground`` and ``pointmill classify`` on synthetic LAZ tiles."""
from __future__ import annotations

import json

import laspy
import numpy as np
import pytest

from pointmill.service.cli import main
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

ORIGIN = (500000.0, 5700000.0)


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiles")
    b = (ORIGIN[0], ORIGIN[1], ORIGIN[0] + 200.0, ORIGIN[1] + 100.0)
    scene = make_scene(2, b, kind="urban")
    pts = sample_points(scene, density=4.0)
    return write_tiles(scene, pts, d, tile=100.0, classes="truth")


def test_evaluate_ground_json(tiles, capsys):
    rc = main(["evaluate", "ground", *map(str, tiles), "--method", "smrf", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["results"]) == len(tiles) == 2
    for r in out["results"]:
        assert set(r) >= {"file", "type1", "type2", "total", "kappa", "points", "seconds"}
        assert r["points"] > 30000
        assert r["total"] < 2.0  # per cent
        assert r["kappa"] > 0.95
    assert out["mean"]["total"] == pytest.approx(np.mean([r["total"] for r in out["results"]]))


def test_evaluate_ground_table_and_preset(tiles, capsys):
    rc = main(["evaluate", "ground", str(tiles[0]), "--method", "pmf", "--preset", "urban"])
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "ground method pmf, preset urban"
    assert lines[-1].startswith("mean")
    assert tiles[0].name in lines[3]


def test_evaluate_bad_option_names_field(tiles, capsys):
    rc = main(["evaluate", "ground", str(tiles[0]), "--method", "smrf", "--set", "slope=-2"])
    assert rc == 2
    assert "ground.slope" in capsys.readouterr().err


@pytest.mark.parametrize("keep", [False, True])
def test_classify_preserves_everything_else(tiles, tmp_path, keep, capsys):
    args = ["classify", str(tiles[0]), "--out", str(tmp_path), "--method", "smrf"] + (["--keep-classes"] if keep else [])
    assert main(args) == 0
    src = laspy.read(str(tiles[0]))
    dst = laspy.read(str(tmp_path / tiles[0].name))
    assert dst.header.point_format.id == src.header.point_format.id
    assert dst.header.parse_crs() == src.header.parse_crs()
    assert [v.user_id for v in dst.vlrs] == [v.user_id for v in src.vlrs]
    for name in src.point_format.dimension_names:
        if name != "classification":
            assert np.array_equal(np.asarray(src[name]), np.asarray(dst[name])), name
    c_src = np.asarray(src.classification)
    c = np.asarray(dst.classification)
    truth_ground = c_src == 2
    # the truth classes were written: the new ground agrees with them
    assert np.mean((c == 2) == truth_ground) > 0.98
    assert (c == 7).sum() >= 0.9 * (c_src == 7).sum()
    if keep:
        roof = c_src == 6
        assert np.all(c[roof & (c != 2) & (c != 7)] == 6)
    else:
        assert set(np.unique(c)) <= {1, 2, 7}
