"""The first hour of a new user (issue 15): each numbered item through the command line, with its
exit code and its message. Cheap checks call ``main(argv)``; runs that start a cluster or need
Ctrl-C are marked ``cluster`` (a subprocess for Ctrl-C, since a terminal signals the whole group)."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import laspy
import numpy as np
import pytest
import zarr

from pointmill.service.cli import build_parser, leaf_parsers, main
from pointmill.service.config import load_settings  # imports croniter, which runs `file` once: not in a test
from pointmill.testing.synthetic import write_scene

from .conftest import shared

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = (500000.0, 5700000.0, 500200.0, 5700200.0)


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """Four 100 m tiles of a small synthetic city (EPSG:25832), and one copy without any CRS."""
    root = tmp_path_factory.mktemp("newcomer")
    _, paths = write_scene(root / "tiles", seed=3, kind="urban", bounds=BOUNDS, density=3.0, tile=100.0)
    (root / "nocrs").mkdir()
    strip_crs(paths[0], root / "nocrs" / "a.laz")
    (root / "west").mkdir()
    (root / "east").mkdir()
    for p in paths:  # tiles t_5000_* are west, t_5001_* east
        (root / ("west" if "_5000_" in p.name else "east") / p.name).symlink_to(p)
    return root, paths


@pytest.fixture(scope="module")
def scheduler():
    """One small cluster (threads, on tcp) that the module's in-process runs join with --scheduler,
    instead of each starting a LocalCluster of its own (test 3 starts its own, through Ctrl-C)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp", dashboard_address=None,
                      scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"}) as cluster:
        yield cluster.scheduler_address


def strip_crs(src: Path, dst: Path) -> None:
    las = laspy.read(str(src))
    h = laspy.LasHeader(point_format=las.header.point_format, version=las.header.version)
    h.scales, h.offsets = las.header.scales, las.header.offsets
    out = laspy.LasData(h)
    out.points = las.points.copy()
    out.write(str(dst))


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# -- 1. no hidden state beside the output ---------------------------------------------------------
@pytest.mark.cluster
def test_1_assume_crs_on_the_retry_applies_and_other_inputs_are_not_part_of_the_job(city, tmp_path, capsys,
                                                                                      scheduler):
    root, paths = city
    out = tmp_path / "n.zarr"
    rc, _, err = run_cli(capsys, "run", "--input", root / "nocrs", "--out", out, "--tile", 100, "--scheduler",
                         scheduler, "--quiet")
    assert rc == 2 and err.strip().endswith("pointmill: error: --crs: no input file has a usable CRS; give "
                                            "--assume-crs for the files that carry none (e.g. --assume-crs EPSG:2154)")
    assert f"quarantined {root / 'nocrs' / 'a.laz'}: the file has no CRS" in err
    # the retry the error suggests works: the quarantine kept in the catalogue does not stick
    rc, stdout, err = run_cli(capsys, "run", "--input", root / "nocrs", "--out", out, "--tile", 100,
                              "--assume-crs", "EPSG:25832", "--scheduler", scheduler, "--quiet")
    assert rc == 0 and "state: succeeded" in stdout, err
    assert f"catalogue {tmp_path / 'n.catalog.sqlite'} (kept beside the output; scan 2: 1 changed; 1 usable file)" in err
    assert "mosaic CRS EPSG:25832: the CRS of every input file" in err

    # inputs do not pile up: a second run with other inputs is about those only
    mix = tmp_path / "mix.zarr"
    rc, _, err = run_cli(capsys, "run", "--input", root / "west", "--out", mix, "--tile", 100, "--scheduler",
                         scheduler, "--quiet")
    assert rc == 0, err
    rc, _, err = run_cli(capsys, "run", "--input", root / "east", "--out", mix, "--tile", 100, "--scheduler",
                         scheduler, "--quiet")
    assert rc == 2 and "2 left out (not among this run's inputs)" in err
    assert (f"{mix} holds another job, so it cannot be resumed: --restart replaces it with this one (or write to "
            f"another --out)") in err
    rc, stdout, err = run_cli(capsys, "run", "--input", root / "east", "--out", mix, "--tile", 100, "--scheduler",
                              scheduler, "--quiet", "--restart")
    assert rc == 0 and "state: succeeded; 2/2 chunks: 2 computed, 0 failed" in stdout, err
    layout = zarr.open_group(str(mix), mode="r").attrs["pointmill:layout"]
    assert layout["tiles"][0] == layout["tiles"][2] == 5001  # the east column only
    # item 7: the summary's point counts agree with the files' headers, and its rate is a rate
    in_files = sum(laspy.open(str(p)).header.point_count for p in paths if "_5001_" in p.name)
    used = int(re.search(r"; ([\d,]+) points in ", stdout).group(1).replace(",", ""))
    assert float(re.search(r"\(([\d.]+) M points/s\)", stdout).group(1)) > 0
    assert used == in_files or (f"the input files hold {in_files:,} points; {in_files - used:,} "
                                f"{'is' if in_files - used == 1 else 'are'} not in the mosaic") in stdout


def test_1_catalog_scan_assume_crs_applies_to_files_it_already_knows(city, tmp_path, capsys):
    root, _ = city
    db = tmp_path / "c.sqlite"
    rc, out, _ = run_cli(capsys, "catalog", "scan", root / "nocrs", "--db", db)
    assert rc == 0 and "1 added, 0 changed, 0 removed, 0 unchanged, 1 quarantined" in out
    rc, out, _ = run_cli(capsys, "catalog", "scan", root / "nocrs", "--db", db, "--assume-crs", "EPSG:25832")
    assert rc == 0 and "0 added, 1 changed, 0 removed, 0 unchanged, 0 quarantined" in out
    rc, out, _ = run_cli(capsys, "catalog", "list", "--db", db)
    assert out.startswith("ok ") and "EPSG:25832 (assumed)" in out
    rc, out, _ = run_cli(capsys, "catalog", "scan", root / "nocrs", "--db", db)  # no new assumption: kept
    assert "0 changed, 0 removed, 1 unchanged, 0 quarantined" in out


# -- 2. no planet-sized mosaics ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def far_apart(tmp_path_factory):
    root = tmp_path_factory.mktemp("far")
    write_scene(root / "in", seed=1, bounds=(500000.0, 5700000.0, 500100.0, 5700100.0), density=1.0, tile=100.0)
    write_scene(root / "in", seed=2, bounds=(700000.0, 5800000.0, 700100.0, 5800100.0), density=1.0, tile=100.0)
    return root


@pytest.mark.cluster
def test_2_files_far_apart_are_refused_with_their_groups_then_an_area_picks_one(far_apart, tmp_path, capsys,
                                                                                scheduler):
    out = tmp_path / "far.zarr"
    rc, _, err = run_cli(capsys, "run", "--input", far_apart / "in", "--out", out, "--tile", 100, "--quiet")
    assert rc == 2 and not out.exists()
    assert "mosaic CRS EPSG:25832: the CRS of every input file (--crs to choose another)" in err
    assert ("--area: the catalogue's usable files lie in 2 groups far apart (more than 10 km between groups), so a "
            "mosaic over all of them would span 200.1 km × 100.1 km in EPSG:25832") in err
    assert re.search(r"    [12]\. 1 file \(urban_5000_57000\.laz\), [\d,]+ points, in EPSG:25832, around 9\.00°E "
                     r"51\.45°N: area \[500000, 5700000, 500100, 5700100\]\n", err)
    assert re.search(r"    [12]\. 1 file \(urban_7000_58000\.laz\), [\d,]+ points, in EPSG:25832, around .*: area "
                     r"\[700000, 5800000, 700100, 5800100\]\n", err)
    assert "pick one: give its area (--area XMIN YMIN XMAX YMAX with pointmill run --input" in err
    rc, stdout, err = run_cli(capsys, "run", "--input", far_apart / "in", "--out", out, "--tile", 100, "--quiet",
                              "--area", 500000, 5700000, 500100, 5700100, "--scheduler", scheduler)
    assert rc == 0 and "state: succeeded; 1/1 chunks" in stdout, err


def test_2_a_mostly_empty_area_and_a_ballpark_operation_are_refused(tmp_path, capsys):
    # four small files at the corners of an 8 km square: one group, 0.06 % of the tiles with data
    for k, (x, y) in enumerate([(500000, 5700000), (508000, 5700000), (500000, 5708000), (508000, 5708000)]):
        write_scene(tmp_path / "sparse", seed=k, bounds=(x, y, x + 100.0, y + 100.0), density=0.5, tile=100.0)
    rc, _, err = run_cli(capsys, "run", "--input", tmp_path / "sparse", "--out", tmp_path / "s.zarr", "--tile", 100)
    assert rc == 2 and ("--area: a mosaic over the catalogue's usable files would span 8.1 km × 8.1 km in "
                        "EPSG:25832, and only 0.061 % of its tiles would hold data (at least 1 % is needed)") in err
    # Réunion (RGR92 / UTM 40S) into Lambert-93: PROJ knows no datum shift, only a ballpark
    write_scene(tmp_path / "reunion", seed=5, bounds=(377000.0, 7655900.0, 377100.0, 7656000.0), density=0.5,
                tile=100.0, crs="EPSG:2975")
    rc, _, err = run_cli(capsys, "run", "--input", tmp_path / "reunion", "--out", tmp_path / "r.zarr", "--crs",
                         "EPSG:2154")
    assert rc == 2 and not (tmp_path / "r.zarr").exists()
    assert ("--crs: 1 file (urban_3770_76559.laz) in EPSG:2975 can reach EPSG:2154 only by PROJ's ballpark "
            "operation") in err and "Process them as a job of their own in their CRS (--crs EPSG:2975" in err


@pytest.mark.realdata
def test_2_the_ign_folder_with_its_reunion_tile_is_refused_before_any_work(tmp_path, capsys):
    ign = shared("ign")
    rc, _, err = run_cli(capsys, "run", "--input", ign, "--out", tmp_path / "ign.zarr")
    assert rc == 2 and not (tmp_path / "ign.zarr").exists()
    assert "mosaic CRS EPSG:2154: the CRS of 10 of 11 input files" in err
    assert "lie in 5 groups far apart" in err and "9,977.6 km × 6,262.4 km" in err
    assert "1 file (sample_lareunion_epsg2975.laz), 59,712 points, in EPSG:2975, around 55.82°E 21.19°S" in err
    assert "(or in its own CRS: --crs EPSG:2975)" in err


# -- 3. resume from the command line; Ctrl-C ----------------------------------------------------------
SLOW_CHUNKS = """
import time
import pointmill.workers.pipeline as pipeline

_real = pipeline.__dict__.setdefault("_run_chunk_unslowed", pipeline.run_chunk)  # Dask may import it twice


def run_chunk(*args, **kwargs):
    time.sleep(1.0)
    return _real(*args, **kwargs)


pipeline.run_chunk = run_chunk  # the chunk function is pickled by reference: the worker resolves it here
"""


def _interrupt_after_first_chunk(cmd, env, cwd):
    """Run ``cmd`` in its own process group and send SIGINT to the group (as a terminal's Ctrl-C does)
    once its progress shows a chunk done; (returncode, stdout, stderr)."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd,
                         start_new_session=True)
    err, out = [], []
    readers = [threading.Thread(target=lambda s=s, a=a: a.extend(s), daemon=True)
               for s, a in ((p.stderr, err), (p.stdout, out))]
    for t in readers:
        t.start()
    deadline = time.monotonic() + 300
    while p.poll() is None and time.monotonic() < deadline:
        if any(re.match(r"chunks [1-9]\d*/", line) for line in list(err)):
            os.killpg(p.pid, signal.SIGINT)
            break
        time.sleep(0.05)
    p.wait(timeout=120)
    for t in readers:
        t.join(timeout=10)
    return p.returncode, "".join(out), "".join(err)


@pytest.mark.cluster
@pytest.mark.slow
def test_3_ctrl_c_stops_in_one_line_and_the_same_command_resumes(city, tmp_path):
    root, _ = city
    out = tmp_path / "r.zarr"
    cmd = [sys.executable, "-m", "pointmill.service.cli", "run", "--input", str(root / "tiles"), "--out", str(out),
           "--tile", "50", "--workers", "1"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    # progress prints every 5 s outside a terminal, and on a quiet machine the whole job can end
    # sooner: its worker holds each chunk 1 s first (a Dask worker preload, set through Dask's
    # config; a hook of Dask's, not of pointmill), so the Ctrl-C always lands mid-job
    preload = tmp_path / "slow_chunks.py"
    preload.write_text(SLOW_CHUNKS)
    slow = {**env, "POINTMILL_INPROCESS_POINTS": "0", "DASK_DISTRIBUTED__WORKER__PRELOAD": json.dumps([str(preload)])}
    rc, _, err = _interrupt_after_first_chunk(cmd, slow, tmp_path)
    assert rc == 130, err
    line = err.strip().splitlines()[-1]
    n = int(re.search(r"^job: (\d+) chunks of 50 m tiles", err, re.M).group(1))
    assert n == 16  # 4 x 4 tiles of data
    m = re.fullmatch(rf"pointmill: interrupted: (\d+) of {n} chunks done and kept in {re.escape(str(out))}; run the "
                     r"same command again to resume", line)
    assert m and 1 <= int(m.group(1)) < n, err
    for noise in ("Traceback", "CancelledError", "distributed", "KeyboardInterrupt"):
        assert noise not in err
    # the same command resumes, saying how many chunks it skipped
    again = subprocess.run(cmd + ["--quiet"], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert again.returncode == 0, again.stderr
    assert f"resuming {out}: the tiles it holds as done from the same inputs are kept" in again.stderr
    done = int(m.group(1))
    assert f"state: succeeded; {n}/{n} chunks: {n - done} computed, {done} already done (skipped), 0 failed" in again.stdout
    dsm = np.asarray(zarr.open_group(str(out), mode="r")["dsm"][:])
    assert np.isfinite(dsm).mean() > 0.99
    once_more = subprocess.run(cmd + ["--quiet"], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert once_more.returncode == 0 and (f"state: succeeded; all {n} chunks were already done from the same inputs: "
                                          "nothing to compute (--restart recomputes everything)") in once_more.stdout


# -- 4. the README's service quick start -------------------------------------------------------------
def test_4_the_example_config_writes_nothing_into_deploy_and_tokens_are_reloaded(tmp_path):
    from pointmill.errors import AuthError
    from pointmill.service.auth import Authenticator, add_token

    s = load_settings(ROOT / "deploy" / "service.example.toml")
    deploy = str(ROOT / "deploy")
    for path in (s.store, s.tokens_file, s.exports_dir or s.store):
        assert not str(path).startswith(deploy), path
    assert not (ROOT / "deploy" / "tokens.json").exists() or "deploy/tokens.json" in (ROOT / ".gitignore").read_text()
    # the service's authenticator sees a token added to its file while it runs, and a removed one go
    tokens = tmp_path / "tokens.json"
    auth = Authenticator([], tokens)
    with pytest.raises(AuthError):
        auth.authenticate("Bearer pm_nobody")
    alice = add_token(tokens, "alice", ["read"])
    assert auth.authenticate(f"Bearer {alice}").name == "alice"
    bob = add_token(tokens, "bob", ["read", "submit"])
    assert auth.authenticate(f"Bearer {bob}").scopes == {"read", "submit"}
    tokens.write_text(json.dumps([e for e in json.loads(tokens.read_text()) if e["name"] == "bob"]))
    with pytest.raises(AuthError):
        auth.authenticate(f"Bearer {alice}")
    tokens.write_text("[{not json")  # half-edited: the tokens read before still work
    assert auth.authenticate(f"Bearer {bob}").name == "bob"


def readme_block(title: str) -> str:
    """The bash block of README.md that follows the line ``<!-- {title} -->``."""
    text = (ROOT / "README.md").read_text()
    m = re.search(rf"<!-- {re.escape(title)} -->\s*```bash\n(.*?)```", text, re.S)
    assert m, f"README.md has no block marked <!-- {title} -->"
    return m.group(1)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.cluster
@pytest.mark.slow
def test_4_the_readme_service_quick_start_works_as_printed(tmp_path, scheduler):
    """The README's commands, in order, in a fresh folder; `pointmill demo --out demo` is replaced by
    a small demo folder of the same shape (city.toml, its catalogue and mosaic) to keep this cheap,
    and the service joins the module's cluster (POINTMILL_SCHEDULER) instead of starting one."""
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.job import run_serial
    from pointmill.service.spec import JobSpec

    demo = tmp_path / "demo"
    write_scene(demo / "tiles", seed=3, kind="urban", bounds=BOUNDS, density=1.0, tile=100.0)
    with Catalog(demo / "city.catalog.sqlite") as cat:
        scan(cat, [demo / "tiles"])
    (demo / "city.toml").write_text('catalog = "city.catalog.sqlite"\noutput = "city.zarr"\ncrs = "EPSG:25832"\n'
                                    'tile = 100\ncell = 1\n')
    run_serial(JobSpec.from_toml(demo / "city.toml"))  # the demo's mosaic
    block = readme_block("service quick start")
    assert "pointmill serve" in block and "pointmill token" in block and "from pointmill import Client" in block
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "POINTMILL_"))}
    env.update(POINTMILL_PORT=str(port), POINTMILL_URL=f"http://127.0.0.1:{port}", POINTMILL_SCHEDULER=scheduler,
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}")
    serve = re.search(r"^(pointmill serve .*?)\s+# in a second terminal.*$", block, re.M)
    assert serve, "the README starts the service in a second terminal"
    deploy_before = sorted(p.name for p in (ROOT / "deploy").iterdir())
    script = ("set -euo pipefail\ntrap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n"
              + block.replace(serve.group(0), f"{serve.group(1)} 2> serve.log &\n"
                              "for i in $(seq 200); do curl -sf $POINTMILL_URL/health >/dev/null && break; sleep 0.3; "
                              "done")
              + "\necho '== token added while the service runs'\n"
                "pointmill token bob --scopes read --tokens-file tokens.json > bob.token\n"
                "pointmill jobs --token $(cat bob.token) | head -1\n")
    done = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    out, err = done.stdout, done.stderr
    assert "Traceback" not in out + err
    assert re.search(r"^pm_[\w-]{40,}$", (tmp_path / "alice.token").read_text().strip())
    assert "stored hashed in tokens.json" in err
    jid = re.search(r"^(\S+): succeeded; 4/4 chunks$", out, re.M).group(1)
    assert f"mosaic: {demo / 'city.zarr'}" in out
    assert re.search(rf"^ID\s+STATE\s+CHUNKS\s+CREATED\s+OUTPUT\n{jid}\s+succeeded\s+4/4", out, re.M)
    assert "chunks: done 4" in out
    assert "succeeded 4 chunks already done" in out  # the Python client's resumed job
    assert out.strip().splitlines()[-1].split()[:2] == ["ID", "STATE"]  # bob's fresh token works at once
    assert sorted(p.name for p in (ROOT / "deploy").iterdir()) == deploy_before


@pytest.mark.slow
def test_4_the_demo_city_plans_the_readme_s_2_by_2_grid(tmp_path, capsys):
    """The README's quick start prints a 2 × 2 grid of 400 m tiles for the 800 m city. A data extent is
    closed (it holds the points on its east and north edges), so a point that the files' 1 mm rounding
    put exactly on the city's edge added a row and a column of nearly empty tiles (3 × 3)."""
    import laspy

    from pointmill.testing.synthetic import demo_city

    scene, paths = demo_city(tmp_path / "tiles", seed=0, density=0.5)
    maxs = np.max([laspy.open(str(p)).header.maxs[:2] for p in paths], axis=0)
    assert list(maxs) == [scene.bounds[2] - 0.001, scene.bounds[3] - 0.001]  # up to the edge, not on it
    assert main(["catalog", "scan", str(tmp_path / "tiles"), "--db", str(tmp_path / "city.sqlite")]) == 0
    (tmp_path / "city.toml").write_text('catalog = "city.sqlite"\noutput = "city.zarr"\ncrs = "EPSG:25832"\n'
                                        'tile = 400\ncell = 1\n')
    capsys.readouterr()
    rc, out, err = run_cli(capsys, "plan", tmp_path / "city.toml")
    assert rc == 0 and "grid: 2 × 2 tiles, 800 × 800 cells, x 500000–500800, y 5700000–5700800" in err
    assert len(out.strip().splitlines()) == 4 and "4 chunk(s)" in err


# -- 5. user errors: one line, a traceback only with -v --------------------------------------------
def test_5_user_errors_are_one_line_saying_what_to_do(city, tmp_path, capsys, monkeypatch):
    root, _ = city
    monkeypatch.chdir(tmp_path)
    rc, _, err = run_cli(capsys, "run", "--input", "nope", "--out", "nope.zarr")
    assert rc == 2 and err == "pointmill: error: --input: no such file or folder: nope\n"
    assert not list(tmp_path.iterdir())  # no nope.catalog.sqlite left behind
    rc, _, err = run_cli(capsys, "run", "--input", "nope", "--out", "nope.zarr", "-v")
    assert rc == 2 and "Traceback (most recent call last)" in err
    rc, _, err = run_cli(capsys, "export", "cog", "nope.zarr", "--out", "x.tif")
    assert rc == 2 and err == ("pointmill: error: mosaic: no mosaic at nope.zarr; make one with 'pointmill run' "
                               "(or check the path)\n")
    rc, _, err = run_cli(capsys, "classify", "nope.laz", "--out", "classified")
    assert rc == 2 and err == "pointmill: error: nope.laz: no such file (give LAS/LAZ/COPC files)\n"
    assert not (tmp_path / "classified").exists()
    (tmp_path / "afile.zarr").write_text("x")
    rc, _, err = run_cli(capsys, "run", "--input", root / "tiles", "--out", "afile.zarr")
    assert rc == 2 and err == ("pointmill: error: --out: afile.zarr is a file; pointmill neither writes into it nor "
                               "deletes it: choose another --out (a new path, an empty folder, or a pointmill "
                               "mosaic)\n")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "notes.txt").write_text("mine")
    rc, _, err = run_cli(capsys, "run", "--input", root / "tiles", "--out", "folder")
    assert rc == 2 and "--out: folder is a folder that is not a pointmill mosaic" in err
    rc, _, err = run_cli(capsys, "export", "quicklook", "folder")
    assert rc == 2 and "mosaic: folder is not a pointmill mosaic" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile.zarr", "folder"]


def test_5_a_closed_pipe_ends_the_listing_quietly(city, tmp_path, capsys, monkeypatch):
    """``pointmill catalog list | head -1``: the reader went away; no BrokenPipeError traceback."""
    root, _ = city
    db = tmp_path / "c.sqlite"
    assert main(["catalog", "scan", str(root / "tiles"), "--db", str(db)]) == 0
    capsys.readouterr()
    r, w = os.pipe()
    os.close(r)
    with os.fdopen(w, "w") as closed:
        monkeypatch.setattr(sys, "stdout", closed)
        rc = main(["catalog", "list", "--db", str(db)])
        monkeypatch.undo()
    assert rc == 0 and capsys.readouterr().err == ""


# -- 6. validation in one round ---------------------------------------------------------------------
def test_6_every_problem_of_a_job_file_in_one_round(tmp_path, capsys):
    job = tmp_path / "job.toml"
    job.write_text('catalog = "missing.sqlite"\noutput = "o.zarr"\ncrs = "EPSG:99999"\ntile = 0.5\ncell = 1\n'
                   'product = ["dsm"]\n[ground]\nmethod = "smrff"\n[dsm]\nfill_hole = 2\n')
    rc, _, err = run_cli(capsys, "run", job)
    assert rc == 2
    assert err.startswith(f"pointmill: error: {job}: 6 problems, all found before any work started:\n")
    for line in ("  crs: unknown CRS 'EPSG:99999' (PROJ: crs not found); e.g. EPSG:2154",
                 "  ground.method: unknown ground method 'smrff'; choose one of ['auto', 'csf', 'existing', 'pmf', "
                 "'ptin', 'smrf']; did you mean 'smrf'?",
                 "  product: unknown option 'product'; did you mean 'products'?",
                 "  dsm.fill_hole: unknown option 'fill_hole'; did you mean 'fill_holes'?",
                 "  tile: tile (0.5 m) must be a whole multiple of cell (1 m)",
                 f"  catalog: catalogue {tmp_path / 'missing.sqlite'} does not exist; create it with 'pointmill "
                 f"catalog scan FOLDER --db {tmp_path / 'missing.sqlite'}'"):
        assert line in err.splitlines(), err
    rc, _, err = run_cli(capsys, "run", job, "--cell", 2)
    assert rc == 2 and err == (f"pointmill: error: --cell: applies only with --input; with a job file, set it in "
                               f"{job} (cell = ...)\n")


def test_6_flags_are_named_as_flags_and_checked_before_scanning(city, tmp_path, capsys):
    root, _ = city
    rc, _, err = run_cli(capsys, "run", "--input", root / "tiles", "--out", tmp_path / "x.zarr", "--cell", 2,
                         "--tile", 3, "--assume-crs", "EPSG:99999", "--crs", "EPSG:4326", "--products", "dsm,dtms")
    assert rc == 2 and err.splitlines() == [
        "pointmill: error: 4 problems, all found before any work started:",
        "  --assume-crs: unknown CRS 'EPSG:99999' (PROJ: crs not found); e.g. EPSG:2154",
        "  --crs: mosaic CRS 'EPSG:4326' is not projected; pointmill grids are in metres",
        "  --products: unknown product(s) ['dtms']; known: ['dsm', 'dtm', 'chm', 'morphology'] (did you mean 'dtm' "
        "for 'dtms'?)",
        "  --tile: tile (3 m) must be a whole multiple of cell (2 m)"]
    assert not list(tmp_path.iterdir())  # nothing scanned, no catalogue


# -- 7. progress that tells the truth ----------------------------------------------------------------
def test_7_outside_a_terminal_one_line_every_few_percent():
    import io

    from pointmill.service.progress import Progress, ProgressDisplay

    buf = io.StringIO()
    d = ProgressDisplay(buf, interval=0.0)
    for k in range(1001):
        d(Progress("running" if k < 1000 else "succeeded", 1000, k, 0, 2, 0, 0, 1000 * k, 1.0 + k, 1e3, 1.0, 1.0,
                   stages={"noise": 1, "dtm": 1}, points_read=2000 * k))
    lines = buf.getvalue().splitlines()
    assert len(lines) == 21  # 0 %, 5 %, ... 100 %
    assert lines[1].startswith("chunks 50/1000   5.0% | running: noise, dtm | 0.1 M points read |")
    assert lines[-1].startswith("chunks 1000/1000 100.0%")


def test_7_running_chunks_count_by_their_stage():
    from pointmill.service.progress import DEFAULT_STAGE_START, stage_fractions

    assert stage_fractions({}) == DEFAULT_STAGE_START
    f = stage_fractions({"read": 1.0, "noise": 3.0, "ground": 2.0, "dtm": 4.0, "write": 0.0})
    assert f["read"] == 0.0 and f["noise"] == 0.1 and f["ground"] == 0.4 and f["dsm"] == f["dtm"] == 0.6
    assert f["write"] == 1.0


@pytest.mark.cluster
def test_7_workers_report_stages_and_points_read_before_a_chunk_is_done(tmp_path, scheduler):
    """Progress moves within seconds: a chunk's stages reach the driver while it runs."""
    from distributed import Client

    from pointmill.service.runner import run_job
    from pointmill.service.store import MemoryLedger

    from .test_runner import FakePrepared, tasks_for

    snaps = []
    with Client(scheduler) as client:
        rep = run_job(None, prepared=FakePrepared(tasks_for(1), tmp_path), chunk_fn=_staged_chunk, client=client,
                      ledger=MemoryLedger(), progress=snaps.append, progress_interval=0.05)
    assert rep.state.value == "succeeded"
    running = [p for p in snaps if p.done == 0 and p.stages]
    assert any(p.stages == {"noise": 1} and p.points_read == 1234 and 0 < p.fraction < 1 for p in running), snaps
    assert snaps[-1].fraction == 1.0 and snaps[-1].points_read == 1234


def _staged_chunk(task, ctx):
    from pointmill.workers.events import stage

    stage("read")
    time.sleep(0.5)
    stage("read", points=1234, done=True)
    stage("noise")
    time.sleep(1.5)
    return {"points": 1000, "status": "done", "timings": {"read": 0.5, "noise": 1.5}}


# -- 8. reports and listings ---------------------------------------------------------------------------
def test_8_catalog_info_shows_the_extent_and_crs_and_explains_the_scans(city, tmp_path, capsys):
    root, _ = city
    db = tmp_path / "c.sqlite"
    main(["catalog", "scan", str(root / "tiles"), str(root / "nocrs"), "--db", str(db)])
    capsys.readouterr()
    rc, out, _ = run_cli(capsys, "catalog", "info", "--db", db)
    lines = out.splitlines()
    assert rc == 0 and re.fullmatch(rf"catalogue {re.escape(str(db))}: 4 usable files, [\d,]+ points, [\d.]+ MB; "
                                    r"1 quarantined", lines[0])
    assert lines[1] == "CRS (1):"
    assert re.fullmatch(r"  EPSG:25832 \(ETRS89 / UTM zone 32N\): 4 files, [\d,]+ points, x 500000\.\d\d–500200\.00, "
                        r"y 5700000\.\d\d–5700200\.00 m", lines[2])
    assert lines[3].startswith("extent (lon/lat): 9.0000")
    assert lines[4] == "scans (id, finished, files added / changed / removed / unchanged / quarantined, what was scanned):"
    assert re.fullmatch(r"\s+1  \d{4}-\d\d-\d\d \d\d:\d\d:\d\d  5 / 0 / 0 / 0 / 1  .*tiles, .*nocrs", lines[5])
    assert lines[6] == f"quarantined files: pointmill catalog list --db {db} --status quarantined"


def test_8_plan_shows_the_grid_crs_output_and_the_skipped_empty_tiles(far_apart, tmp_path, capsys):
    db = tmp_path / "c.sqlite"
    main(["catalog", "scan", str(far_apart / "in"), "--db", str(db)])
    job = tmp_path / "job.toml"
    job.write_text(f'catalog = "{db}"\noutput = "o.zarr"\ncrs = "EPSG:25832"\ntile = 100\n'
                   f'area = [499500, 5699500, 500600, 5700400]\n')
    capsys.readouterr()
    rc, out, err = run_cli(capsys, "plan", job)
    lines = out.splitlines()  # the tile with the file and the 24 around it, which the 151 m buffer reaches
    assert rc == 0 and len(lines) == 25 and lines[0] == "t_4998_56998  1 file(s)  urban_5000_57000.laz"
    assert (f"job: 25 chunks of 100 m tiles (buffer 151 m), cell 1 m, CRS EPSG:25832, products dsm,dtm,chm -> "
            f"{tmp_path / 'o.zarr'}") in err
    assert ("grid: 11 × 9 tiles, 1,100 × 900 cells, x 499500–500600, y 5699500–5700400; 74 tiles without data "
            "skipped") in err


@pytest.mark.cluster
def test_8_the_mosaic_report_names_transforms_quarantines_and_warnings(city, tmp_path, capsys, scheduler):
    from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

    root, _ = city
    scene = make_scene(seed=4, bounds=(500200.0, 5700000.0, 500300.0, 5700100.0))
    write_tiles(scene, sample_points(scene, density=2.0), tmp_path / "utm33", tile=100.0,
                crs_of=lambda ti, tj: "EPSG:25833")
    out = tmp_path / "rep.zarr"
    rc, stdout, err = run_cli(capsys, "run", "--input", root / "tiles", root / "nocrs", tmp_path / "utm33", "--out",
                              out, "--tile", 100, "--scheduler", scheduler, "--quiet", "--report",
                              tmp_path / "rep.json")
    # the file without a CRS is one of the job's inputs whose points are left out: exit code 3
    assert rc == 3, err
    assert "state: succeeded_with_warnings" in stdout and f"points lost (scan) {root / 'nocrs' / 'a.laz'}" in stdout
    assert "the others (EPSG:25833 (1 file)) are reprojected into it" in err
    rep = zarr.open_group(str(out), mode="r").attrs["pointmill:report"]
    assert rep == json.loads((tmp_path / "rep.json").read_text())
    ex = rep["extras"]
    assert set(ex["transforms"]) == {"EPSG:25832", "EPSG:25833"}
    t = ex["transforms"]["EPSG:25833"]
    assert "UTM zone 33N" in t["description"] and "+zone=33" in t["pipeline"] and t["accuracy_m"] == 0.0
    assert ex["quarantined_files"] == [[str(root / "nocrs" / "a.laz"), "the file has no CRS (no WKT or GeoTIFF VLR)"]]
    assert isinstance(ex["warnings"], list)


def test_8_a_tile_without_points_of_its_own_but_filled_terrain_is_not_reported_empty(tmp_path):
    """A chunk is 'empty' only when its tile holds no data: a tile next to the data whose DTM is
    filled from the buffer's ground points is 'done'."""
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.job import run_serial
    from pointmill.service.spec import JobSpec

    write_scene(tmp_path / "t", seed=6, bounds=(500000.0, 5700000.0, 500100.0, 5700100.0), density=2.0, tile=100.0)
    with Catalog(tmp_path / "c.sqlite") as cat:
        scan(cat, [tmp_path / "t"])
    spec = JobSpec.parse({"catalog": str(tmp_path / "c.sqlite"), "output": str(tmp_path / "o.zarr"),
                          "crs": "EPSG:25832", "tile": 20.0, "cell": 1.0, "buffer": 10.0, "allow_seams": True,
                          "area": [500000.0, 5700000.0, 500140.0, 5700100.0], "products": ["dtm"]})
    results = {r.key: r for r in run_serial(spec)}
    g = zarr.open_group(str(tmp_path / "o.zarr"), mode="r")
    dtm = np.asarray(g["dtm"][:])
    for r in results.values():
        ti = int(r.key.split("_")[1]) - 25000
        col = dtm[:, ti * 20:(ti + 1) * 20]
        assert (r.status == "empty") == (not np.isfinite(col).any()), (r.key, r.status)
    next_door = results["t_25005_285000"]  # x 500100-500120: no points of its own, buffer reaches the data
    assert next_door.points == 0 and next_door.status == "done"


# -- 9. help --------------------------------------------------------------------------------------------
def test_9_version_and_verbose_after_the_command(capsys):
    from pointmill import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out == f"pointmill {__version__}\n"
    args = build_parser().parse_args(["run", "job.toml", "-vv"])
    assert args.verbose == 2
    assert build_parser().parse_args(["-v", "jobs"]).verbose == 1


def _options(parser):
    """(parser, action) of every option and positional argument of every command."""
    import argparse

    for leaf in leaf_parsers(parser):
        for action in leaf._actions:
            if not isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                yield leaf, action


def test_9_every_option_has_help_and_is_in_the_readme_reference():
    text = (ROOT / "README.md").read_text()
    ref = text[text.index("## Command-line reference"):text.index("## Layout of the code")]
    parser = build_parser()
    missing_help, missing_doc = [], []
    for leaf, action in _options(parser):
        name = action.option_strings[-1] if action.option_strings else action.dest
        if not action.help:
            missing_help.append(f"{leaf.prog} {name}")
        command = leaf.prog.removeprefix("pointmill ")
        if f"pointmill {command}" not in ref:
            missing_doc.append(leaf.prog)
        longs = [o for o in action.option_strings if o.startswith("--") and o != "--verbose"]
        if longs and not any(re.search(rf"(?<![\w-]){re.escape(o)}(?![\w-])", ref) for o in longs):
            missing_doc.append(f"{leaf.prog} {longs[-1]}")
    assert not missing_help, missing_help
    assert not missing_doc, sorted(set(missing_doc))


def test_9_run_help_says_which_options_need_input(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert "without a job file (these apply only with --input):" in out
    assert "--restart" in out and "--mode {full,resume,incremental,replace}" in out


def test_7_a_small_job_s_rate_is_not_rounded_to_zero(capsys):
    from pointmill.service.cmd_run import print_report
    from pointmill.service.progress import mpts
    from pointmill.service.machine import JobState
    from pointmill.service.report import JobReport

    assert (mpts(5_880_732 / 57.5), mpts(11_284 / 5.7), mpts(0.0)) == ("0.10", "0.002", "0.00")
    print_report(JobReport(state=JobState.SUCCEEDED, error=None, total=1, done=1, empty=0, skipped=0, failed=0,
                           points=11_284, elapsed=5.7, points_per_s=11_284 / 5.7, retries=0))
    assert "; 11,284 points in 5.7 s (0.002 M points/s)" in capsys.readouterr().out
