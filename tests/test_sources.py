"""Point sources: one small interface (workers/source.py), tried in order with is_available(),
so a COPC file is read through its octree when laspy can, and streamed as LAZ otherwise."""
from __future__ import annotations

import numpy as np
import pytest

from pointmill.catalog.plan import ChunkTask, FileRef
from pointmill.errors import UnreadableFileError
from pointmill.workers import reader
from pointmill.workers.copc import CopcSource
from pointmill.workers.las import LasSource
from pointmill.workers.source import FilePoints, PointSource

BOX = (400_100.0, 5_700_600.0, 400_350.0, 5_700_850.0)


@pytest.fixture(scope="module")
def copc_file(tmp_path_factory):
    from pointmill.testing.copc import write_copc

    rng = np.random.default_rng(4)
    n = 40_000
    x = rng.uniform(400_000, 401_000, n)
    y = rng.uniform(5_700_000, 5_701_000, n)
    z = 50 + rng.gamma(1.0, 2.0, n)
    cls = rng.choice(np.array([1, 2, 6, 7, 18], np.uint8), n)  # with noise classes the reader drops
    p = tmp_path_factory.mktemp("src") / "s.copc.laz"
    write_copc(p, x, y, z, cls, crs="EPSG:25832", node_points=2000)
    import laspy

    with laspy.open(str(p)) as r:
        h = r.header
        bounds = (h.mins[0], h.mins[1], h.mins[2], h.maxs[0], h.maxs[1], h.maxs[2])
    wkt = h.parse_crs().to_wkt()
    return p, FileRef(1, str(p), wkt, bounds, True, "fp", n), wkt


def _task(ref):
    return ChunkTask(4001, 57006, (400_100.0, 5_700_600.0, 400_200.0, 5_700_700.0), BOX, (ref,))


def test_sources_are_tried_in_order():
    copc, las = CopcSource(), LasSource()
    assert [type(s) for s in reader.SOURCES] == [CopcSource, LasSource]
    ref_copc = FileRef(1, "a.copc.laz", "", (0,) * 6, True, "", 1)
    ref_laz = FileRef(2, "a.laz", "", (0,) * 6, False, "", 1)
    assert reader.source_for(ref_copc) is reader.SOURCES[0] and reader.source_for(ref_laz) is reader.SOURCES[1]
    assert copc.accepts(ref_copc) and not copc.accepts(ref_laz) and las.accepts(ref_copc)

    class Never(PointSource):
        name = "never"

        @classmethod
        def is_available(cls):
            return False

        def accepts(self, ref):
            return True

    assert reader.source_for(ref_copc, (Never(), las)) is las
    with pytest.raises(UnreadableFileError, match="no point source available.*never"):
        reader.source_for(ref_copc, (Never(),))


def test_copc_falls_back_to_the_laz_stream_with_the_same_points(copc_file, monkeypatch):
    _, ref, wkt = copc_file
    by_octree, stats_octree = reader.read_chunk(_task(ref), wkt, cache=None)
    monkeypatch.setattr(CopcSource, "is_available", classmethod(lambda cls: False))
    assert isinstance(reader.source_for(ref), LasSource)
    streamed, stats_stream = reader.read_chunk(_task(ref), wkt, cache=None)
    assert len(by_octree) == len(streamed) > 1000
    order_a = np.lexsort((by_octree.z, by_octree.y, by_octree.x))
    order_b = np.lexsort((streamed.z, streamed.y, streamed.x))
    for f in ("x", "y", "z", "classification", "return_number", "number_of_returns"):
        np.testing.assert_array_equal(getattr(by_octree, f)[order_a], getattr(streamed, f)[order_b], err_msg=f)
    assert not np.isin(streamed.classification, (7, 18)).any()
    # the octree read decodes a fraction of the file; the stream decodes all of it
    assert stats_octree["points_read"] < 0.5 * stats_stream["points_read"] == 0.5 * ref.point_count


def test_file_points_kept_drops_noise_and_withheld():
    p = FilePoints.kept([0.0, 1.0, 2.0, 3.0], [0.0] * 4, [5.0] * 4, [2, 7, 18, 1], [1] * 4, [1] * 4,
                        withheld=[False, False, False, True])
    assert p.x.tolist() == [0.0] and p.classification.dtype == np.uint8 and p.x.dtype == np.float64
    assert len(FilePoints.concat([p, p])) == 2 and len(FilePoints.empty()) == 0
