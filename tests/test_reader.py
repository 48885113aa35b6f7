"""The reader: bad files are refused with the file named, never crash the worker."""
from __future__ import annotations

import numpy as np
import pytest

from pointmill.catalog.db import Catalog
from pointmill.catalog.errors import UnreadableFileError
from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.catalog.plan import plan_chunks
from pointmill.catalog.scan import scan
from pointmill.workers.reader import FileCache, read_chunk
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles


@pytest.fixture()
def one_tile(tmp_path):
    scene = make_scene(seed=5, bounds=(500000.0, 5700000.0, 500100.0, 5700100.0), kind="flat")
    pts = sample_points(scene, density=8.0, seed=5)
    (path,) = write_tiles(scene, pts, tmp_path / "t", tile=100.0)
    with Catalog(tmp_path / "c.sqlite") as cat:
        scan(cat, [tmp_path / "t"])
        lay = MosaicLayout.covering(TileGrid(100.0, 1.0), (500000.0, 5700000.0, 500100.0, 5700100.0))
        (task,) = list(plan_chunks(cat, lay, "EPSG:25832", 10.0).tasks())
    return path, task, pts


def test_read_chunk_local_float64_and_noise_classes_dropped(one_tile):
    path, task, pts = one_tile
    chunk, stats = read_chunk(task, "EPSG:25832", cache=None)
    assert chunk.x.dtype == np.float64 and chunk.origin == (500000.0, 5700000.0)
    inside = (pts["x"] >= 499990) & (pts["x"] <= 500110) & (pts["y"] >= 5699990) & (pts["y"] <= 5700110)
    assert len(chunk) == int(inside.sum())  # classes="none": nothing is flagged as noise yet
    assert stats["points_read"] == len(pts["x"])
    np.testing.assert_allclose(np.sort(chunk.x + 500000.0), np.sort(pts["x"][inside]), atol=6e-4)


@pytest.mark.parametrize("damage", ["chunk_table", "truncate"])
def test_corrupt_laz_is_refused_naming_the_file(one_tile, damage):
    path, task, _ = one_tile
    data = bytearray(path.read_bytes())
    import laspy

    with laspy.open(str(path)) as r:
        start = r.header.offset_to_point_data
    if damage == "chunk_table":
        data[start:start + 8] = (2 ** 40).to_bytes(8, "little")  # chunk table far beyond the file
        path.write_bytes(bytes(data))
    else:
        path.write_bytes(bytes(data[: start + (len(data) - start) // 3]))
    from pointmill.workers.las import LasSource

    with pytest.raises(UnreadableFileError) as e:
        LasSource().read(str(path))
    assert str(path) in str(e.value)
    # a chunk leaves the file out (one bad file never costs the tile) and names it with the reason
    chunk, stats = read_chunk(task, "EPSG:25832", cache=FileCache(1 << 20))
    assert len(chunk) == 0
    assert stats["skipped"] == [(str(path), str(e.value))]
