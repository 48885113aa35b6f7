"""A tile's layers are all written or none are; flags never claim data that is not there; a
mosaic whose creation failed or was killed never blocks its rerun. On a store that runs out
of space after a given number of bytes (``FullDisk``); the real full disk (a tmpfs) is in
``tests/test_broken_inputs.py``."""
from __future__ import annotations

import asyncio
import errno

import numpy as np
import pytest
import zarr
from zarr.storage import WrapperStore

from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.workers.store import MosaicStore
from pointmill.workers.writer import DTM_FILLED, MosaicWriter, create_mosaic, is_stub, mosaic_arrays

EPSG = 25832
LAYERS = ("dsm", "dtm", "chm", DTM_FILLED)


class FullDisk(WrapperStore):
    """A store with room for ``capacity`` bytes of chunks (metadata is free); deleting frees room,
    as on a file system. ``written`` lists the chunk keys stored, in order."""

    def __init__(self, store, state: dict):
        super().__init__(store)
        self.state = state

    def _with_store(self, store):
        return type(self)(store, self.state)

    @staticmethod
    def _is_chunk(key: str) -> bool:
        return not key.rsplit("/", 1)[-1].startswith((".z", "zarr.json"))

    async def set(self, key, value):
        if self._is_chunk(key):
            s = self.state
            if s.get("delay", {}).get(key):
                await asyncio.sleep(s["delay"][key])  # a write still in flight when another one fails
            n = len(value)
            if s["used"] - s["sizes"].get(key, 0) + n > s["capacity"] or s["fail"](key):
                raise OSError(errno.ENOSPC, "No space left on device", key)
            s["used"] += n - s["sizes"].get(key, 0)
            s["sizes"][key] = n
            s["written"].append(key)
        await self._store.set(key, value)

    async def delete(self, key):
        s = self.state
        s["used"] -= s["sizes"].pop(key, 0)
        await self._store.delete(key)


@pytest.fixture
def full_disk(monkeypatch):
    state = {"capacity": 1 << 40, "used": 0, "sizes": {}, "written": [], "location": None,
             "fail": lambda key: False}
    original = MosaicStore.zarr

    def zarr_(self, read_only=False):
        store = original(self, read_only)
        return store if read_only or self.location != state["location"] else FullDisk(store, state)

    monkeypatch.setattr(MosaicStore, "zarr", zarr_)
    return state


def layout():
    return MosaicLayout(TileGrid(10.0, 1.0), 0, 0, 2, 0)  # 3 tiles of 10 x 10 cells


def tile_layers(value: float, nan_dtm: bool = False) -> dict:
    rng = np.random.default_rng(int(value))
    dsm = (value + rng.random((10, 10))).astype(np.float32)  # incompressible enough to take room
    dtm = np.full((10, 10), np.nan if nan_dtm else value, np.float32)
    return {"dsm": dsm, "dtm": dtm, "chm": dsm - dtm, DTM_FILLED: np.ones((10, 10), np.uint8)}


def read_tiles(path) -> dict:
    g = zarr.open_group(str(path), mode="r")
    return {k: np.asarray(g[k][...]) for k in LAYERS}


def nodata(a, k):
    return (a == 255).all() if k == DTM_FILLED else np.isnan(a).all()


def test_a_write_in_flight_when_another_fails_lands_before_the_rollback(tmp_path, full_disk):
    """The defect behind the intermittent failure below (about 1 run in 2): the tile's layers are
    stored concurrently, and the batch raised at the first failure while the others were still in
    flight, so a write landing after the rollback left that layer of the failed tile with data.
    Made deterministic: the dtm's write is held back while the dsm's fails."""
    out = tmp_path / "m.zarr"
    lay = layout()
    mid = create_mosaic(out, lay, f"EPSG:{EPSG}", mosaic_arrays(lay, ["dsm", "dtm", "chm"]))
    full_disk["location"] = str(out)
    w = MosaicWriter(out, lay, mid)
    full_disk["delay"] = {"dtm/0.1": 0.3}
    full_disk["fail"] = lambda key: key == "dsm/0.1"
    with pytest.raises(OSError, match="No space left on device"):
        w.write_tile(1, 0, tile_layers(2.0))
    assert "dtm/0.1" in full_disk["written"]  # it was stored, then reset
    got = read_tiles(out)
    for k in LAYERS:
        assert nodata(got[k][:, 10:20], k), k
    assert full_disk["used"] == 0


def test_a_failed_write_leaves_every_layer_of_the_tile_at_nodata(tmp_path, full_disk):
    out = tmp_path / "m.zarr"
    lay = layout()
    mid = create_mosaic(out, lay, f"EPSG:{EPSG}", mosaic_arrays(lay, ["dsm", "dtm", "chm"]))
    full_disk["location"] = str(out)
    w = MosaicWriter(out, lay, mid)
    w.write_tile(0, 0, tile_layers(1.0))
    per_tile = full_disk["used"]
    # the disk fills up as tile 1's flags are written: its dsm, dtm and chm got in, and are reset
    full_disk["fail"] = lambda key: key == f"{DTM_FILLED}/0.1"
    with pytest.raises(OSError, match="No space left on device"):
        w.write_tile(1, 0, tile_layers(2.0))
    assert sorted(full_disk["written"][4:]) == ["chm/0.1", "dsm/0.1", "dtm/0.1"]
    got = read_tiles(out)
    for k in LAYERS:
        assert nodata(got[k][:, 10:20], k), k  # tile 1: nodata in every layer, flags included
        assert not nodata(got[k][:, 0:10], k), k  # tile 0 untouched
        assert nodata(got[k][:, 20:30], k), k
    assert full_disk["used"] == per_tile  # what tile 1 took was given back
    # a disk too full for the first data layer: nothing of the tile is written either
    full_disk["fail"] = lambda key: False
    full_disk["capacity"] = full_disk["used"] + 100
    with pytest.raises(OSError, match="No space left on device"):
        w.write_tile(2, 0, tile_layers(3.0))
    got = read_tiles(out)
    assert all(nodata(got[k][:, 20:30], k) for k in LAYERS) and full_disk["used"] == per_tile
    # room again: the tile is written whole
    full_disk["capacity"] = 1 << 40
    w.write_tile(1, 0, tile_layers(2.0))
    got = read_tiles(out)
    for k, v in tile_layers(2.0).items():
        np.testing.assert_array_equal(got[k][:, 10:20], v)


def test_data_layers_go_first_and_flags_last(tmp_path, full_disk):
    out = tmp_path / "m.zarr"
    lay = layout()
    mid = create_mosaic(out, lay, f"EPSG:{EPSG}", mosaic_arrays(lay, ["dsm", "dtm", "chm"]))
    full_disk["location"] = str(out)
    MosaicWriter(out, lay, mid).write_tile(2, 0, tile_layers(3.0))
    names = [k.split("/")[0] for k in full_disk["written"]]
    assert sorted(names[:3]) == ["chm", "dsm", "dtm"] and names[3] == DTM_FILLED


def test_flags_never_claim_data_where_the_dtm_is_nan(tmp_path):
    out = tmp_path / "m.zarr"
    lay = layout()
    mid = create_mosaic(out, lay, f"EPSG:{EPSG}", mosaic_arrays(lay, ["dsm", "dtm", "chm"]))
    layers = tile_layers(4.0, nan_dtm=True)
    layers["dtm"][:5] = 4.0  # half the tile interpolated
    MosaicWriter(out, lay, mid).write_tile(0, 0, layers)
    f = read_tiles(out)[DTM_FILLED][:, :10]
    assert (f[:5] == 1).all() and (f[5:] == 255).all()


def test_clear_tile_resets_every_array_of_the_mosaic(tmp_path):
    out = tmp_path / "m.zarr"
    lay = layout()
    mid = create_mosaic(out, lay, f"EPSG:{EPSG}", mosaic_arrays(lay, ["dsm", "dtm", "chm"]))
    w = MosaicWriter(out, lay, mid)
    for ti in range(3):
        w.write_tile(ti, 0, tile_layers(ti + 1.0))
    w.clear_tile(1, 0)
    w.clear_tile(1, 0)  # nothing left to delete: fine
    got = read_tiles(out)
    for k in LAYERS:
        assert nodata(got[k][:, 10:20], k) and not nodata(got[k][:, :10], k) and not nodata(got[k][:, 20:], k)


def test_a_creation_that_fails_leaves_no_stub(tmp_path, monkeypatch):
    from pointmill.workers import writer

    out = tmp_path / "m.zarr"
    lay = layout()

    def boom(*a, **k):
        raise MemoryError("Unable to allocate 7.28 TiB")

    monkeypatch.setattr(writer, "_create_arrays", boom)
    with pytest.raises(MemoryError):
        create_mosaic(out, lay, f"EPSG:{EPSG}", mosaic_arrays(lay, ["dsm"]))
    assert not out.exists()


def test_a_creation_killed_midway_is_replaced_not_refused(tmp_path):
    """What a process killed while creating the mosaic leaves: a group marked pointmill:creating with
    some arrays and no layout. A rerun (mode full, the default) makes the mosaic anew."""
    from pointmill.service.modes import output_state

    out = tmp_path / "m.zarr"
    g = zarr.open_group(str(out), mode="w", zarr_format=2, attributes={"pointmill:creating": True})
    g.create_array("dsm", shape=(10, 10), dtype="f4")
    assert is_stub(out) and output_state(str(out)) == "absent"
    lay = layout()
    mid = create_mosaic(out, lay, f"EPSG:{EPSG}", mosaic_arrays(lay, ["dsm", "dtm"]))
    attrs = dict(zarr.open_group(str(out), mode="r").attrs)
    assert "pointmill:creating" not in attrs and attrs["pointmill:mosaic_id"] == mid
    assert not is_stub(out) and output_state(str(out)) == "mosaic"
    # a folder that is not ours is still never taken
    other = tmp_path / "other.zarr"
    zarr.open_group(str(other), mode="w", zarr_format=2, attributes={"something": 1})
    assert not is_stub(other) and output_state(str(other)) == "other"
