"""COPC range reads: only the octree nodes meeting the box are read, and the points are exact."""
from pathlib import Path

import laspy
import numpy as np
import pytest

from pointmill.catalog.errors import UnreadableFileError
from pointmill.workers.copc import copc_node_count, read_copc_box

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
COPC_FILES = ["pdal/lone-star.copc.laz", "pdal/1.2-with-color.copc.laz", "misc/autzen_test.copc.laz"]


def _path(name):
    p = DATA / name
    if not p.exists():
        pytest.skip(f"sample data {p} absent")
    return p


@pytest.mark.realdata
@pytest.mark.parametrize("name", COPC_FILES)
def test_box_query_matches_full_read(name):
    path = _path(name)
    las = laspy.read(str(path))
    x, y = np.asarray(las.x), np.asarray(las.y)
    x0, y0, x1, y1 = x.min(), y.min(), x.max(), y.max()
    box = (x0 + 0.3 * (x1 - x0), y0 + 0.2 * (y1 - y0), x0 + 0.6 * (x1 - x0), y0 + 0.55 * (y1 - y0))
    res = read_copc_box(path, box)
    m = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
    got = res["points"]
    assert len(got["x"]) == m.sum() > 0
    key = lambda a, b, c: np.lexsort((c, b, a))
    o1 = key(got["x"], got["y"], got["z"])
    o2 = key(x[m], y[m], np.asarray(las.z)[m])
    np.testing.assert_array_equal(got["x"][o1], x[m][o2])
    np.testing.assert_array_equal(got["z"][o1], np.asarray(las.z)[m][o2])
    np.testing.assert_array_equal(got["classification"][o1], np.asarray(las.classification)[m][o2])
    assert got["x"].dtype == np.float64 and got["withheld"].dtype == bool
    assert res["points_read"] >= m.sum() and res["file_size"] == path.stat().st_size


@pytest.mark.realdata
def test_small_box_reads_a_fraction_of_the_file():
    path = _path("pdal/1.2-with-color.copc.laz")
    nodes, total = copc_node_count(path)
    assert total == 1065 and nodes > 10
    h = laspy.open(str(path)).header
    x0, y0, x1, y1 = h.mins[0], h.mins[1], h.maxs[0], h.maxs[1]
    small = read_copc_box(path, (x0, y0, x0 + 0.25 * (x1 - x0), y0 + 0.25 * (y1 - y0)))
    full = read_copc_box(path, (x0, y0, x1, y1))
    assert small["nodes_read"] < full["nodes_read"] == nodes
    assert small["bytes_read"] < 0.5 * small["file_size"]
    assert small["points_read"] < full["points_read"] == 1065


@pytest.mark.realdata
def test_box_outside_reads_no_points():
    path = _path("pdal/lone-star.copc.laz")
    res = read_copc_box(path, (0, 0, 10, 10))
    assert len(res["points"]["x"]) == 0 and res["nodes_read"] == 0


def test_plain_laz_is_not_copc(tmp_path):
    p = tmp_path / "plain.laz"
    las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    las.x = np.arange(10.0); las.y = np.arange(10.0); las.z = np.arange(10.0)
    las.write(str(p))
    with pytest.raises(UnreadableFileError, match="plain.laz"):
        read_copc_box(p, (0, 0, 5, 5))


def test_synthetic_copc_round_trip_and_partial_reads(tmp_path):
    from pointmill.testing.copc import write_copc

    rng = np.random.default_rng(3)
    n = 60_000
    x = rng.uniform(400_000, 401_000, n)
    y = rng.uniform(5_700_000, 5_701_000, n)
    z = 50 + 10 * np.sin(x / 50.0) + rng.gamma(1.0, 2.0, n)
    cls = rng.integers(1, 7, n).astype(np.uint8)
    p = tmp_path / "s.copc.laz"
    info = write_copc(p, x, y, z, cls, crs="EPSG:25832", node_points=2000)
    assert info["depth"] == 3 and copc_node_count(p) == (info["nodes"], n)
    # a valid LAZ for ordinary readers too, with the same points (quantised to 1 cm)
    las = laspy.read(str(p))
    assert len(las.x) == n and las.header.parse_crs().to_epsg() == 25832
    np.testing.assert_allclose(np.sort(np.asarray(las.x)), np.sort(x), atol=0.0051)
    xq, yq = np.asarray(las.x), np.asarray(las.y)
    box = (400_100.0, 5_700_600.0, 400_350.0, 5_700_850.0)  # 1/16 of the area
    res = read_copc_box(p, box)
    m = (xq >= box[0]) & (xq <= box[2]) & (yq >= box[1]) & (yq <= box[3])
    assert len(res["points"]["x"]) == m.sum()
    np.testing.assert_array_equal(np.sort(res["points"]["z"]), np.sort(np.asarray(las.z)[m]))
    np.testing.assert_array_equal(np.bincount(res["points"]["classification"], minlength=7),
                                  np.bincount(np.asarray(las.classification)[m], minlength=7))
    assert res["bytes_read"] < 0.25 * res["file_size"]
    assert res["nodes_read"] < info["nodes"] / 4
