"""A corpus of broken inputs, generated here, each run as a job through the service.

A seeded synthetic town in Lambert-93 (300 m x 300 m, nine 100 m LAZ tiles, ~320,000 points)
is the clean input. Each case breaks the centre tile (or adds a file) the way issue #13 found
real archives broken, scans the folder, submits the job to a running :class:`Service` (in
process, on a threaded Dask cluster) and checks: the right quarantine or warning, naming the
file, with counts; every array of the mosaic (overviews included) equal to a clean run of the
inputs the job may use; the job's state; the service still healthy. The runtime rows of the
issue's table (disk full, a SIGKILLed scheduler, a killed worker) are at the end of this file
and in ``tests/test_real_cluster.py``.
"""
from __future__ import annotations

import math
import shutil
import struct
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

pytestmark = pytest.mark.cluster

B = (770000.0, 6277000.0, 770300.0, 6277300.0)
CENTRE = "urban_7701_62771.laz"


# -- the clean corpus, the cluster and the service (one of each for the module) --------------------
@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

    root = tmp_path_factory.mktemp("corpus")
    scene = make_scene(seed=3, bounds=B, kind="urban", crs="EPSG:2154")
    pts = sample_points(scene, density=3.0)
    paths = write_tiles(scene, pts, root / "clean", tile=100.0)
    assert sorted(p.name for p in paths)[4] == CENTRE and len(paths) == 9
    return root


@pytest.fixture(scope="module")
def service(corpus):
    from distributed import Client, LocalCluster

    from pointmill.service.config import load_settings
    from pointmill.service.server import Service

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None)
    client = Client(cluster)
    s = load_settings(None, store=str(corpus / "svc.sqlite"), poll_interval=0.05, retry_delay=0.05,
                      input_roots=[str(corpus)], output_roots=[str(corpus)], auth=False)
    svc = Service(s, client=client)
    svc.start()
    yield svc
    svc.stop()
    client.close()
    cluster.close()


def make_case(corpus: Path, name: str, *, drop=(), add: dict | None = None) -> Path:
    """A folder of the clean tiles but ``drop``, plus ``add`` (file name -> bytes)."""
    d = corpus / name / "laz"
    d.mkdir(parents=True)
    for p in sorted((corpus / "clean").iterdir()):
        if p.name not in drop:
            shutil.copy(p, d / p.name)
    for fname, data in (add or {}).items():
        (d / fname).write_bytes(data)
    return d


def scan_case(folder: Path):
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan

    db = folder.parent / "cat.sqlite"
    with Catalog(db) as cat:
        res = scan(cat, [folder])
        status = {Path(r.path).name: (r.status, r.reason) for r in cat.files(None)}
    return db, res, status


def run_case(service, folder: Path, **options):
    """Scan ``folder``, submit its job, wait for the end; (job record, scan statuses)."""
    db, _, status = scan_case(folder)
    spec = {"catalog": str(db), "output": str(folder.parent / "m.zarr"), "crs": "EPSG:2154", "tile": 100.0,
            "cell": 1.0, "noise": {"enabled": False}, **options}
    job = service.submit(spec)
    deadline = time.monotonic() + 240
    while not (rec := service.store.get_job(job.id)).state.terminal:
        assert time.monotonic() < deadline, f"job {job.id} still {rec.state.value}"
        time.sleep(0.05)
    assert service.health()["status"] == "ok"  # the service is alive after every case
    return rec, status


def arrays(path) -> dict[str, np.ndarray]:
    """Every array of a mosaic, overviews included (not the record of done tiles)."""
    import zarr

    out = {}

    def walk(g, prefix):
        for name, a in g.arrays():
            out[prefix + name] = np.asarray(a[...])
        for name, sub in g.groups():
            if name != "pointmill_ledger":
                walk(sub, f"{prefix}{name}/")

    walk(zarr.open_group(str(path), mode="r"), "")
    return out


def assert_same_mosaic(a, b):
    a, b = arrays(a), arrays(b)
    assert sorted(a) == sorted(b)
    assert len([k for k in a if "overviews" in k]) >= 4
    for k in a:
        assert a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def reference(corpus, service):
    """Clean runs: of all nine tiles, and of the eight without the centre one."""
    full, _ = run_case(service, make_case(corpus, "ref_all"))
    without, _ = run_case(service, make_case(corpus, "ref_without_centre", drop=(CENTRE,)))
    for r in (full, without):
        assert r.state.value == "succeeded", (r.error, (r.report or {}).get("failures", [])[:1])
    return {"all": Path(full.output), "without": Path(without.output), "layout": full.report["extras"]["layout"]}


# -- breaking a file ---------------------------------------------------------------------------------
def centre_bytes(corpus) -> bytes:
    return (corpus / "clean" / CENTRE).read_bytes()


def patched(data: bytes, fmt: str, offset: int, value) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


# LAS 1.4 header offsets
X_SCALE, X_OFFSET, MAX_X = 131, 155, 179
LEGACY_COUNT, COUNT = 107, 247


def as_las(corpus) -> bytes:
    las = laspy.read(str(corpus / "clean" / CENTRE))
    p = corpus / "tmp.las"
    las.write(str(p))
    return p.read_bytes()


def rewritten(corpus, fn) -> bytes:
    """The centre tile read with laspy, changed by ``fn(las) -> las``, written as LAZ."""
    las = fn(laspy.read(str(corpus / "clean" / CENTRE)))
    p = corpus / "tmp.laz"
    las.write(str(p), laz_backend=laspy.LazBackend.Lazrs)
    return p.read_bytes()


def check_quarantined(service, corpus, reference, name, data: bytes, reason: str, *, fname=CENTRE):
    """The centre tile replaced by ``data``: quarantined at scan with ``reason``, the job ends
    succeeded_with_warnings naming it with its points, the mosaic is the clean run without it."""
    rec, status = run_case(service, make_case(corpus, name, drop=(CENTRE,), add={fname: data}))
    st, why = status[fname]
    assert st == "quarantined" and reason in why, why
    assert rec.state.value == "succeeded_with_warnings", (rec.state, rec.error)
    lost = rec.report["lost_files"]
    assert [(Path(f["path"]).name, f["stage"]) for f in lost] == [(fname, "scan")]
    assert lost[0]["points"] > 30_000 and reason in lost[0]["reason"]
    assert fname in rec.error
    assert rec.report["extras"]["layout"] == reference["layout"]
    assert_same_mosaic(rec.output, reference["without"])
    return rec


# -- the rows of the table ------------------------------------------------------------------------
def test_header_claims_more_points_than_the_file_holds(service, corpus, reference):
    las = as_las(corpus)
    (n,) = struct.unpack_from("<Q", las, COUNT)
    claims = patched(patched(las, "<Q", COUNT, int(n * 1.8)), "<I", LEGACY_COUNT, int(n * 1.8))
    check_quarantined(service, corpus, reference, "claims_more_las", claims,
                      f"the header claims {int(n * 1.8):,} points but the file holds {n:,} whole point records",
                      fname=CENTRE.replace(".laz", ".las"))
    # the same lie in a LAZ file: its chunk table holds fewer points than the header claims
    laz = centre_bytes(corpus)
    claims = patched(patched(laz, "<Q", COUNT, int(n * 1.8)), "<I", LEGACY_COUNT, int(n * 1.8))
    check_quarantined(service, corpus, reference, "claims_more_laz", claims,
                      f"the header claims {int(n * 1.8):,} points but the LAZ chunk table holds at most 50,000")


@pytest.mark.parametrize("what,fmt,offset,value,reason", [
    ("nan_offset", "<d", X_OFFSET, math.nan, "x offset is nan"),
    ("inf_offset", "<d", X_OFFSET, math.inf, "x offset is inf"),
    ("offset_1e12", "<d", X_OFFSET, 1e12, "x offset 1e+12 with scale 0.001 can only encode x in"),
    ("scale_zero", "<d", X_SCALE, 0.0, "x scale is 0"),
])
def test_impossible_scale_or_offset(service, corpus, reference, what, fmt, offset, value, reason):
    check_quarantined(service, corpus, reference, what, patched(centre_bytes(corpus), fmt, offset, value), reason)


def test_x_1e12_with_a_consistent_header(service, corpus, reference):
    def shift(las):
        h = laspy.LasHeader(point_format=las.header.point_format, version=las.header.version)
        h.vlrs = las.header.vlrs
        h.scales = las.header.scales
        h.offsets = las.header.offsets + np.array([1e12, 0.0, 0.0])
        out = laspy.LasData(h)
        out.points = laspy.ScaleAwarePointRecord.zeros(len(las.points), header=h)
        for dim in ("x", "y", "z"):
            setattr(out, dim, getattr(las, dim) + (1e12 if dim == "x" else 0.0))
        out.classification = las.classification
        return out

    rec = check_quarantined(service, corpus, reference, "x_1e12", rewritten(corpus, shift),
                            "x reaches 1e+12, farther from the origin than any place on Earth")
    # planned from the other eight: no 7 TiB layout, no stub mosaic, a layout of 3 x 3 tiles
    assert rec.report["extras"]["layout"]["shape"] == reference["layout"]["shape"] == [300, 300]


def test_truncated_laz_inside_good_tiles(service, corpus, reference):
    data = centre_bytes(corpus)
    rec = check_quarantined(service, corpus, reference, "truncated", data[: len(data) * 6 // 10],
                            "corrupt or truncated LAZ: chunk table offset")
    # every chunk is computed, none failed: the eight good tiles around it, and its own tile (no point
    # of its own now, but its DTM filled from the neighbours' ground: not "empty")
    assert (rec.report["done"], rec.report["empty"], rec.report["failed"]) == (9, 0, 0)
    # the centre tile's DTM: interpolated from the neighbours' ground where the TIN's triangles are
    # at most max_gap (50 m) across, filled within max_fill (10 m), NaN beyond; equal to the run
    # of the other eight files (check_quarantined compared the mosaics)
    a = arrays(rec.output)
    centre = (slice(100, 200), slice(100, 200))
    assert 0 < np.isfinite(a["dtm"][centre]).sum() < 10_000
    assert set(np.unique(a["dtm_filled"][centre])) <= {0, 1, 255}


def test_plausible_but_wrong_projected_crs(service, corpus, reference):
    """EPSG:32631 on Lambert-93 coordinates: plausible on its own (the North Sea at lat 56.6°, inside
    UTM 31N's area of use), 1,455 km north of France once reprojected into the Lambert-93 mosaic."""
    from laspy.vlrs.known import WktCoordinateSystemVlr
    from pyproj import CRS

    def retag(las):
        las.header.vlrs = [v for v in las.header.vlrs if not isinstance(v, WktCoordinateSystemVlr)]
        las.header.vlrs.append(WktCoordinateSystemVlr(CRS.from_epsg(32631).to_wkt("WKT1_GDAL")))
        return las

    from pointmill.service.spec import SpecError

    folder = make_case(corpus, "wrong_crs", drop=(CENTRE,), add={CENTRE: rewritten(corpus, retag)})
    # over the whole catalogue: refused before any work, the two groups listed, the stray file named
    # with its own CRS, and no mosaic left behind
    with pytest.raises(SpecError) as err:
        run_case(service, folder)
    msg = str(err.value)
    assert "area: the catalogue's usable files lie in 2 groups far apart" in msg
    assert "1,455.0 km in EPSG:2154" in msg and f"1 file ({CENTRE})" in msg
    assert "(or in its own CRS: --crs EPSG:32631)" in msg
    assert not (folder.parent / "m.zarr").exists()
    # the area the message offers for the Lambert-93 group: the eight files, nothing from the stray
    rec, status = run_case(service, folder, area=[770000.0, 6277000.0, 770300.0, 6277300.0])
    assert status[CENTRE] == ("ok", None)  # its own tag is plausible
    assert rec.state.value == "succeeded" and rec.report["lost_files"] == []
    assert rec.report["extras"]["layout"] == reference["layout"]
    assert_same_mosaic(rec.output, reference["without"])


def test_the_same_points_under_a_second_name(service, corpus, reference):
    # another header (system identifier, creation day) over the very same point records
    data = bytearray(centre_bytes(corpus))
    data[26:58] = b"another copy".ljust(32, b"\0")
    data[90:92] = struct.pack("<H", 17)
    rec, status = run_case(service, make_case(corpus, "duplicate", add={"z_copy.laz": bytes(data)}))
    st, why = status["z_copy.laz"]
    assert st == "quarantined" and why.startswith("duplicate of ") and why.split()[2].rstrip(":").endswith(CENTRE)
    assert status[CENTRE] == ("ok", None)
    # used once: nothing is lost, the job plainly succeeded, the mosaic equals the clean one
    assert rec.state.value == "succeeded" and rec.report["lost_files"] == []
    assert_same_mosaic(rec.output, reference["all"])


def test_points_outside_the_header_bounds(service, corpus, reference):
    """The header's max x 30 m short of the points: the points beyond are left out in every chunk
    alike (the planner feeds the file by those bounds), and counted."""
    data = centre_bytes(corpus)
    (xmax,) = struct.unpack_from("<d", data, MAX_X)
    short = xmax - 30.0
    las = laspy.read(str(corpus / "clean" / CENTRE))
    beyond = int((np.asarray(las.x) > short + 0.001).sum())
    assert beyond > 5000
    rec, status = run_case(service, make_case(corpus, "outside_bounds", drop=(CENTRE,),
                                              add={CENTRE: patched(data, "<d", MAX_X, short)}))
    assert status[CENTRE] == ("ok", None)
    assert rec.state.value == "succeeded_with_warnings"
    (lost,) = rec.report["lost_files"]
    assert (Path(lost["path"]).name, lost["stage"], lost["kind"]) == (CENTRE, "read", "outside_header_bounds")
    assert lost["points"] == beyond and f"{beyond:,} points outside the file's header bounds" in lost["reason"]
    # equal to a clean run of the centre tile without those points
    kept = rewritten(corpus, lambda las: las[np.asarray(las.x) <= short + 0.001])
    ref, _ = run_case(service, make_case(corpus, "outside_bounds_ref", drop=(CENTRE,), add={CENTRE: kept}))
    assert ref.state.value == "succeeded"
    assert_same_mosaic(rec.output, ref.output)


def test_existing_ground_on_unclassified_data_leaves_no_flag_over_nodata(service, corpus, reference):
    """method = 'existing' on files classed 1 everywhere: no ground point, so no DTM. Flags must not
    claim data there (they said 'filled' over a NaN DTM), and each chunk says why its DTM is empty.
    No input point was lost, so the state stays 'succeeded'."""
    rec, _ = run_case(service, make_case(corpus, "existing_unclassified"), ground={"method": "existing"})
    assert rec.state.value == "succeeded"
    assert len(rec.report["warnings"]) == 9
    assert all("no ground point in the chunk (ground method 'existing')" in w["message"] for w in rec.report["warnings"])
    got, ref = arrays(rec.output), arrays(reference["all"])
    assert np.isnan(got["dtm"]).all() and np.isnan(got["chm"]).all()
    assert (got["dtm_filled"] == 255).all()
    for k in got:
        if k.endswith("dtm_filled"):
            assert (got[k] == 255).all(), k
    np.testing.assert_array_equal(got["dsm"], ref["dsm"])  # the DSM needs no ground


def test_decoding_checks_a_file_changed_after_the_scan(corpus, tmp_path):
    """The point sources run the scan's checks again and count what they decode: a catalogue may be
    older than the file (or than these checks)."""
    from pointmill.errors import UnreadableFileError
    from pointmill.workers.las import LasSource

    src = LasSource()
    las = as_las(corpus)
    (n,) = struct.unpack_from("<Q", las, COUNT)
    p = tmp_path / "more.las"
    p.write_bytes(patched(las, "<Q", COUNT, n + 10))
    with pytest.raises(UnreadableFileError, match=f"the header claims {n + 10:,} points but the file holds {n:,}") as e:
        src.read(str(p))
    assert e.value.path == str(p)
    # a LAZ header claiming a few more points than written: within its last chunk, so only decoding sees it
    p = tmp_path / "more.laz"
    p.write_bytes(patched(centre_bytes(corpus), "<Q", COUNT, n + 10))
    with pytest.raises(UnreadableFileError, match="more.laz"):
        src.read(str(p))
    p.write_bytes(patched(centre_bytes(corpus), "<d", X_OFFSET, math.nan))
    with pytest.raises(UnreadableFileError, match="x offset is nan"):
        src.read(str(p))
    # all points outside the header's bounds: nothing usable, an unreadable file rather than an empty one
    data = centre_bytes(corpus)
    (xmin,) = struct.unpack_from("<d", data, MAX_X + 8)
    p.write_bytes(patched(data, "<d", MAX_X, xmin - 1.0))  # max x below min x ... inverted
    with pytest.raises(UnreadableFileError, match="header bounds are inverted"):
        src.read(str(p))


# -- a full disk -------------------------------------------------------------------------------------
def tiles_of(a: dict, n: int = 100):
    """{(row, col): {layer: cells}} of the base layers of a mosaic's arrays."""
    rows, cols = a["dtm"].shape[0] // n, a["dtm"].shape[1] // n
    return {(r, c): {k: a[k][r * n:(r + 1) * n, c * n:(c + 1) * n] for k in ("dsm", "dtm", "chm", "dtm_filled")}
            for r in range(rows) for c in range(cols)}


@pytest.fixture
def tmpfs(corpus):
    import os
    import subprocess

    mnt = corpus / "diskfull" / "mnt"
    mnt.mkdir(parents=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=800k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)])


def test_disk_full_during_writes_leaves_whole_tiles_or_none_then_resumes(service, corpus, reference, tmpfs):
    """The mosaic on an 800 KiB tmpfs, which fills up about halfway through the tiles. Every tile
    is then whole (equal to the clean run in every layer) or nodata in every layer, flags
    included; the errors say why; once there is room, mode = 'resume' finishes it, equal to the
    clean run array by array."""
    import subprocess

    folder = make_case(corpus, "diskfull/in")
    db, _, _ = scan_case(folder)
    spec = {"catalog": str(db), "output": str(tmpfs / "m.zarr"), "crs": "EPSG:2154", "tile": 100.0, "cell": 1.0,
            "noise": {"enabled": False}}

    def run_to_end(s):
        job = service.submit(s)
        while not (rec := service.store.get_job(job.id)).state.terminal:
            time.sleep(0.05)
        assert service.health()["status"] == "ok"
        return rec

    rec = run_to_end(spec)
    assert rec.state.value in ("partial", "failed"), rec.state
    assert rec.report["failed"] >= 1 and "No space left on device" in rec.report["failures"][0]["error"]
    got, ref = tiles_of(arrays(tmpfs / "m.zarr")), tiles_of(arrays(reference["all"]))
    t0, t1 = reference["layout"]["tiles"][0], reference["layout"]["tiles"][3]  # west column, north row
    failed = {(t1 - int(f["key"].split("_")[2]), int(f["key"].split("_")[1]) - t0) for f in rec.report["failures"]}
    assert len(failed) == rec.report["failed"]
    whole = empty = 0
    for t, layers in got.items():
        same = [np.array_equal(layers[k], ref[t][k], equal_nan=True) for k in layers]
        blank = [(layers[k] == 255).all() if k == "dtm_filled" else np.isnan(layers[k]).all() for k in layers]
        # whole, or nodata in every layer (failed, or never started once the job gave up); a failed
        # tile may be whole when its layers were written but recording it as done ran out of room
        assert all(same) or all(blank), (t, t in failed, same, blank)
        assert not (t in failed and not all(blank)) or all(same)
        whole += all(same)
        empty += all(blank)
    assert whole >= 1 and empty >= 1 and whole + empty == len(ref) == 9
    recorded = rec.report["done"] + rec.report["empty"]
    subprocess.run(["mount", "-o", "remount,size=64m", str(tmpfs)], check=True)
    rec = run_to_end({**spec, "mode": "resume"})
    assert rec.state.value == "succeeded", rec.error
    # tiles recorded as done were kept (a tile whose record in the mosaic could not be written for
    # want of room is recomputed: skipped may be less than recorded)
    assert 1 <= rec.report["skipped"] <= recorded <= whole
    assert_same_mosaic(tmpfs / "m.zarr", reference["all"])


def test_pointmill_run_exits_3_and_names_the_file(service, corpus, reference, capsys):
    """The command line on the NaN-offset case: exit code 3 (succeeded_with_warnings), the file named."""
    import json

    from pointmill.service.cli import main

    folder = make_case(corpus, "cli/in", drop=(CENTRE,),
                       add={CENTRE: patched(centre_bytes(corpus), "<d", X_OFFSET, math.nan)})
    db, _, _ = scan_case(folder)
    job = corpus / "cli" / "job.toml"
    job.write_text(f'catalog = "{db}"\noutput = "{corpus / "cli" / "m.zarr"}"\ncrs = "EPSG:2154"\ntile = 100.0\n'
                   f'cell = 1.0\n[noise]\nenabled = false\n')
    address = service.dask_client().scheduler.address
    rc = main(["run", str(job), "--scheduler", address, "--quiet", "--report", str(corpus / "cli" / "r.json")])
    out = capsys.readouterr().out
    assert rc == 3, out
    assert "state: succeeded_with_warnings" in out and f"points lost (scan) {folder / CENTRE}: x offset is nan" in out
    assert json.loads((corpus / "cli" / "r.json").read_text())["lost_files"][0]["path"] == str(folder / CENTRE)
    assert_same_mosaic(corpus / "cli" / "m.zarr", reference["without"])
