"""The scan's cheap checks (catalog.checks), content fingerprints and duplicates, on generated files."""
from __future__ import annotations

import math
import shutil
import struct
from pathlib import Path

import laspy
import numpy as np
import pytest

from pointmill.catalog.checks import (content_fingerprint, content_hash, header_problems, storage_problems)
from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan

X_SCALE, X_OFFSET, MAX_X, MIN_X, COUNT = 131, 155, 179, 187, 247


def write(path, n=20_000, seed=0, laz=None, x0=500_000.0, y0=5_700_000.0):
    rng = np.random.default_rng(seed)
    h = laspy.LasHeader(point_format=6, version="1.4")
    h.scales = np.array([0.001, 0.001, 0.001])
    h.offsets = np.array([x0, y0, 0.0])
    h.add_crs(__import__("pyproj").CRS.from_epsg(25832))
    las = laspy.LasData(h)
    las.x = x0 + rng.uniform(0, 100, n)
    las.y = y0 + rng.uniform(0, 100, n)
    las.z = rng.uniform(0, 20, n)
    las.classification = np.full(n, 1, np.uint8)
    path = Path(path)
    las.write(str(path), laz_backend=laspy.LazBackend.Lazrs) if path.suffix == ".laz" else las.write(str(path))
    return path


def header(path):
    with laspy.open(str(path)) as r:
        return r.header


def patch(path, fmt, offset, value):
    b = bytearray(Path(path).read_bytes())
    struct.pack_into(fmt, b, offset, value)
    Path(path).write_bytes(bytes(b))
    return path


def test_clean_files_pass(tmp_path):
    for name in ("a.las", "a.laz"):
        p = write(tmp_path / name)
        assert header_problems(header(p)) == [] and storage_problems(p, header(p)) == []


@pytest.mark.parametrize("fmt,offset,value,expect", [
    ("<d", X_SCALE, 0.0, "x scale is 0"),
    ("<d", X_SCALE, math.nan, "x scale is nan"),
    ("<d", X_OFFSET, -math.inf, "x offset is -inf"),
    ("<d", X_OFFSET, 1e12, "x offset 1e+12 with scale 0.001 can only encode x in 9.999978525e+11..1.000002147e+12, "
                           "but the header's bounds are 5000"),
    ("<d", MAX_X, math.nan, "header bounds are not finite"),
    ("<d", MAX_X, 1.0, "header bounds are inverted: x min"),
])
def test_header_problems(tmp_path, fmt, offset, value, expect):
    p = patch(write(tmp_path / "a.laz"), fmt, offset, value)
    (problem,) = header_problems(header(p))
    assert problem.startswith(expect), problem


def test_storage_problems_count_the_points_really_there(tmp_path):
    las = write(tmp_path / "a.las", n=20_000)
    patch(las, "<Q", COUNT, 20_001)
    assert storage_problems(las, header(las)) == [
        "the header claims 20,001 points but the file holds 20,000 whole point records (30 bytes each): "
        "truncated, or a wrong point count"]
    cut = tmp_path / "cut.las"
    cut.write_bytes(write(tmp_path / "b.las").read_bytes()[:-45])  # one and a half records short
    assert "holds 19,998 whole point records" in storage_problems(cut, header(cut))[0]
    laz = write(tmp_path / "a.laz", n=120_000)  # three chunks of 50,000
    patch(laz, "<Q", COUNT, 150_001)
    assert "the LAZ chunk table holds at most 150,000 (3 chunks)" in storage_problems(laz, header(laz))[0]
    patch(laz, "<Q", COUNT, 100_000)  # two chunks' worth, but the table has three
    assert "holds at most 150,000 (3 chunks)" in storage_problems(laz, header(laz))[0]
    laz = write(tmp_path / "b.laz", n=120_000)
    data = laz.read_bytes()
    laz.write_bytes(data[:len(data) // 2])
    assert storage_problems(laz, header(laz))[0].startswith("corrupt or truncated LAZ: chunk table offset")


def test_content_fingerprint_is_the_points_not_the_name_or_header(tmp_path):
    a = write(tmp_path / "a.laz", seed=1)
    b = tmp_path / "b.laz"
    data = bytearray(a.read_bytes())
    data[26:58] = b"other software".ljust(32, b"\0")  # system identifier
    b.write_bytes(bytes(data))
    assert content_fingerprint(a, header(a)) == content_fingerprint(b, header(b))
    assert content_hash(a) == content_hash(b)
    c = write(tmp_path / "c.laz", seed=2)
    assert content_fingerprint(c, header(c)) != content_fingerprint(a, header(a))
    # the same records with another offset are other points
    d = patch(tmp_path / "d.laz", "<d", X_OFFSET, 500_001.0) if shutil.copy(a, tmp_path / "d.laz") else None
    assert content_fingerprint(d, header(d)) != content_fingerprint(a, header(a))


def test_sampled_fingerprint_is_only_a_candidate_the_full_hash_decides(tmp_path):
    """Two uncompressed files equal in every sampled block but one point: same fingerprint, other
    hash, so both stay usable (a false match costs a read, never data)."""
    a = write(tmp_path / "a.las", n=40_000, seed=3)
    h = header(a)
    b = tmp_path / "b.las"
    data = bytearray(a.read_bytes())
    start, rec = h.offset_to_point_data, h.point_format.size
    # a record between the first and the second sampled block after the first 64 KiB
    i = (65536 + 4096 + 10000) // rec
    struct.pack_into("<i", data, start + i * rec + 8, 12345)  # its Z
    b.write_bytes(bytes(data))
    assert content_fingerprint(a, h) == content_fingerprint(b, header(b))
    assert content_hash(a) != content_hash(b)
    with Catalog(tmp_path / "c.sqlite") as cat:
        res = scan(cat, [a, b])
        assert res.quarantined == [] and {r.status for r in cat.files(None)} == {"ok"}


def test_duplicates_used_once_and_the_copy_comes_back_when_the_original_goes(tmp_path):
    d = tmp_path / "laz"
    d.mkdir()
    orig = write(d / "a.laz", seed=4)
    shutil.copy(orig, d / "b.laz")
    shutil.copy(orig, d / "c.laz")
    write(d / "other.laz", seed=5, x0=500_100.0)
    with Catalog(tmp_path / "c.sqlite") as cat:
        res = scan(cat, [d])
        st = {Path(r.path).name: (r.status, r.reason) for r in cat.files(None)}
        assert st["a.laz"] == ("ok", None) and st["other.laz"] == ("ok", None)
        for copy in ("b.laz", "c.laz"):
            assert st[copy] == ("quarantined", f"duplicate of {orig}: the same point records (used once, from that "
                                               f"file)")
        assert sorted(Path(p).name for p, _ in res.quarantined) == ["b.laz", "c.laz"]
        first = res.scan_id
        # a rescan changes nothing
        res = scan(cat, [d])
        assert res.quarantined == [] and res.unchanged == 4
        # the original goes: the earliest copy is used instead, and incremental jobs see it
        orig.unlink()
        res = scan(cat, [d])
        st = {Path(r.path).name: r for r in cat.files(None)}
        assert st["a.laz"].status == "removed" and st["b.laz"].status == "ok"
        assert st["c.laz"].reason.startswith(f"duplicate of {d / 'b.laz'}")
        changed = {Path(f.path).name for f in cat.footprints_since(first) if f.current}
        assert "b.laz" in changed
        # the ids the planner queries: exactly one of the copies
        ids = cat.query_lonlat((-180, -90, 180, 90))
        assert sorted(Path(cat.get(i).path).name for i in ids) == ["b.laz", "other.laz"]


def test_an_older_catalogue_is_migrated_and_its_files_checked_once(tmp_path):
    d = tmp_path / "laz"
    d.mkdir()
    good = write(d / "good.laz", seed=6)
    bad = patch(write(d / "bad.laz", seed=7), "<d", X_OFFSET, math.nan)
    db = tmp_path / "old.sqlite"
    with Catalog(db) as cat:
        scan(cat, [d])
        # what an older pointmill left: no content columns, and the bad file taken as usable
        cat.conn.execute("UPDATE files SET status='ok', reason=NULL")
        for col in ("content_fp", "content_sha", "duplicate_of"):
            cat.conn.execute(f"ALTER TABLE files DROP COLUMN {col}")
        cat.commit()
    with Catalog(db) as cat:  # migrated: the columns are back, empty
        assert {r.status for r in cat.files(None)} == {"ok"}
        res = scan(cat, [d])  # both unchanged, but checked now
        assert res.unchanged == 2
        assert res.quarantined == [(str(bad), "x offset is nan: every decoded x would be nan")]
        st = {Path(r.path).name: r.status for r in cat.files(None)}
        assert st == {"good.laz": "ok", "bad.laz": "quarantined"}
        assert cat.missing_content([str(good), str(bad)]) == []
        res = scan(cat, [d])  # once
        assert res.quarantined == []
