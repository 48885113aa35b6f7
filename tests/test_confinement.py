"""Confinement: the service reads only under its input roots and writes only under its output
roots; '..', absolute paths elsewhere and symlink escapes are refused with a 422 naming the
field, and a refusal does not tell whether a path outside the roots exists."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from pointmill.service.api import create_app
from pointmill.service.auth import hash_token
from pointmill.service.config import load_settings
from pointmill.service.confine import Roots
from pointmill.service.server import Service
from pointmill.service.spec import JobSpec, SpecError
from pointmill.service.store import MemoryStore

TOKEN = "pm_confinement_tests_token_0123456789abcdefgh"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """data/ (input root, with a real catalogue), out/ (output root), elsewhere/ (neither)."""
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.testing.synthetic import DEFAULT_BOUNDS, write_scene

    base = tmp_path_factory.mktemp("confine")
    data, out, elsewhere = base / "data", base / "out", base / "elsewhere"
    for d in (data, out, elsewhere):
        d.mkdir()
    x0, y0 = DEFAULT_BOUNDS[:2]
    write_scene(data / "laz", seed=2, bounds=(x0, y0, x0 + 60, y0 + 60), density=2, tile=60)
    with Catalog(data / "cat.sqlite") as c:
        scan(c, [data / "laz"])
    return {"base": base, "data": data, "out": out, "elsewhere": elsewhere, "area": [x0, y0, x0 + 60, y0 + 60]}


@pytest.fixture
def roots(world):
    return Roots.of([str(world["data"])], [str(world["out"])])


def test_paths_inside_are_resolved(world, roots):
    assert roots.check(str(world["data"] / "cat.sqlite"), "catalog") == str((world["data"] / "cat.sqlite").resolve())
    assert roots.check("cat.sqlite", "catalog") == str(world["data"] / "cat.sqlite")  # relative: to the first root
    assert roots.check(str(world["out"] / "new" / "m.zarr"), "output", write=True) == str(world["out"] / "new/m.zarr")
    assert roots.check(str(world["out"]), "output", write=True) == str(world["out"])


@pytest.mark.parametrize("path", ["/etc/x.zarr", "../../../../tmp/evil.zarr", "/tmp/../etc/x.zarr", "", "a\x00b"])
def test_outside_or_dotdot_is_refused_naming_the_field(roots, path):
    with pytest.raises(SpecError) as e:
        roots.check(path, "output", write=True)
    assert [f for f, _ in e.value.errors] == ["output"]


def test_dotdot_is_refused_even_when_it_stays_inside(world, roots):
    with pytest.raises(SpecError, match="'..' is not allowed"):
        roots.check(str(world["out"] / "a" / ".." / "m.zarr"), "output", write=True)


def test_input_root_is_not_an_output_root(world, roots):
    with pytest.raises(SpecError, match="not under the service's output roots"):
        roots.check(str(world["data"] / "m.zarr"), "output", write=True)


def test_symlink_escapes_are_refused(world, roots):
    # an output folder inside the root that is a symlink to elsewhere
    link = world["out"] / "sneaky"
    link.symlink_to(world["elsewhere"], target_is_directory=True)
    with pytest.raises(SpecError, match="not under the service's output roots"):
        roots.check(str(link / "m.zarr"), "output", write=True)
    # a catalogue inside the input root that is a symlink to a file elsewhere
    secret = world["elsewhere"] / "secret.sqlite"
    secret.write_bytes(b"not for you")
    clink = world["data"] / "cat-link.sqlite"
    clink.symlink_to(secret)
    with pytest.raises(SpecError, match="not under the service's input roots"):
        roots.check(str(clink), "catalog")
    # a symlink that stays inside is fine
    inside = world["data"] / "cat-alias.sqlite"
    inside.symlink_to(world["data"] / "cat.sqlite")
    assert roots.check(str(inside), "catalog") == str(world["data"] / "cat.sqlite")


def test_url_roots():
    r = Roots.of(["s3://lidar/in"], ["s3://mosaics/out/"])
    assert r.check("s3://mosaics/out/city.zarr", "output", write=True) == "s3://mosaics/out/city.zarr"
    for bad in ("s3://mosaics/outer/city.zarr", "s3://mosaics/out/../x.zarr", "/tmp/x.zarr"):
        with pytest.raises(SpecError):
            r.check(bad, "output", write=True)


def test_catalogue_files_outside_the_roots(world, roots):
    roots.check_files([str(world["data"] / "laz" / "a.laz")])
    with pytest.raises(SpecError, match=r"1 file\(s\) of the catalogue lie outside") as e:
        roots.check_files([str(world["data"] / "a.laz"), "/etc/passwd"])
    assert e.value.errors[0][0] == "catalog" and "/etc/passwd" in e.value.errors[0][1]


# -- through the service and its HTTP API ----------------------------------------------------------------
def _service(world, **kw):
    s = load_settings(None, store=":memory:", input_roots=[str(world["data"])], output_roots=[str(world["out"])],
                      tokens=[{"name": "alice", "hash": hash_token(TOKEN), "scopes": ["read", "submit"]}], **kw)
    return Service(s, store=MemoryStore())


@pytest.fixture
def http(world):
    svc = _service(world)
    with TestClient(create_app(svc, manage=False)) as c:
        c.headers["Authorization"] = f"Bearer {TOKEN}"
        yield svc, c


def _spec(world, **kw):
    d = {"catalog": str(world["data"] / "cat.sqlite"), "output": str(world["out"] / "m.zarr"), "crs": "EPSG:25832",
         "area": world["area"], "tile": 20.0, "cell": 1.0}
    d.update(kw)
    return d


def _fields(r):
    return [e["field"] for e in r.json()["errors"]]


def test_submission_inside_the_roots_is_queued(world, http):
    svc, c = http
    r = c.post("/jobs", json=_spec(world, output="city.zarr"))  # relative: under the first output root
    assert r.status_code == 201, r.text
    assert r.json()["spec"]["output"] == str(world["out"] / "city.zarr")
    assert r.json()["spec"]["catalog"] == str(world["data"] / "cat.sqlite")


@pytest.mark.parametrize("output", ["/etc/x.zarr", "../../../../tmp/evil.zarr"])
def test_submission_writing_outside_is_422_and_writes_nothing(world, http, output):
    svc, c = http
    r = c.post("/jobs", json=_spec(world, output=output))
    assert r.status_code == 422 and _fields(r) == ["output"], r.text
    assert svc.store.list_jobs() == []
    assert not Path("/etc/x.zarr").exists() and not Path("/tmp/evil.zarr").exists()


def test_etc_shadow_is_422_and_does_not_tell_whether_it_exists(world, http):
    svc, c = http
    msgs = {}
    for path in ("/etc/shadow", "/etc/no-such-file-here"):
        r = c.post("/jobs", json=_spec(world, catalog=path))
        assert r.status_code == 422 and _fields(r) == ["catalog"], r.text
        msgs[path] = r.json()["errors"][0]["message"].replace(path, "PATH")
    assert msgs["/etc/shadow"] == msgs["/etc/no-such-file-here"]


def test_grid_dir_outside_is_refused(world, http):
    _, c = http
    r = c.post("/jobs", json=_spec(world, grid_dir="/usr/share/proj"))
    assert r.status_code == 422 and _fields(r) == ["grid_dir"]


def test_every_bad_path_is_named_at_once(world, http):
    _, c = http
    r = c.post("/jobs", json=_spec(world, catalog="/etc/passwd", output="/etc/x.zarr"))
    assert r.status_code == 422 and set(_fields(r)) == {"catalog", "output"}


def test_a_non_sqlite_catalogue_inside_the_roots_is_422(world, http):
    _, c = http
    junk = world["data"] / "junk.sqlite"
    junk.write_bytes(os.urandom(4096))
    r = c.post("/jobs", json=_spec(world, catalog=str(junk)))
    assert r.status_code == 422 and _fields(r) == ["catalog"], r.text
    assert "not a pointmill catalogue" in r.json()["errors"][0]["message"]
    plain = world["data"] / "plain.sqlite"  # SQLite, but not a catalogue
    import sqlite3

    sqlite3.connect(plain).execute("CREATE TABLE t (x)").connection.close()
    r = c.post("/jobs", json=_spec(world, catalog=str(plain)))
    assert r.status_code == 422 and _fields(r) == ["catalog"], r.text


def test_output_symlinked_out_of_the_root_after_submission_is_refused_at_run(world):
    """A symlink planted between submission and run: the runner checks the paths again."""
    svc = _service(world)
    out = world["out"] / "later"
    out.mkdir()
    job = svc.submit(_spec(world, output=str(out / "m.zarr")))
    out.rmdir()
    out.symlink_to(world["elsewhere"], target_is_directory=True)
    svc.store.claim(job.id)
    state = svc.run_one(svc.store.get_job(job.id))
    j = svc.store.get_job(job.id)
    assert state.value == "failed" and "not under the service's output roots" in j.error
    assert not (world["elsewhere"] / "m.zarr").exists()


def test_catalogue_listing_files_outside_the_roots_fails_before_writing(world, tmp_path):
    """A catalogue inside the roots whose files lie elsewhere: the job fails at planning, naming
    the files, and nothing is written."""
    import shutil

    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan

    shutil.copytree(world["data"] / "laz", world["elsewhere"] / "laz2")
    with Catalog(world["data"] / "foreign.sqlite") as cat:
        scan(cat, [world["elsewhere"] / "laz2"])
    svc = _service(world)
    spec = JobSpec.parse(_spec(world, catalog=str(world["data"] / "foreign.sqlite"),
                               output=str(world["out"] / "foreign.zarr")))
    with pytest.raises(SpecError, match="lie outside the service's input roots") as e:
        svc.prepare_confined(spec)
    assert e.value.errors[0][0] == "catalog" and str(world["elsewhere"] / "laz2") in e.value.errors[0][1]
    assert not (world["out"] / "foreign.zarr").exists()


def test_default_roots_are_the_start_folder_and_config_roots_are_relative_to_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    s = load_settings(None, store=":memory:")
    assert s.input_roots == [str(tmp_path)] and s.output_roots == [str(tmp_path)]
    cfg = tmp_path / "conf" / "service.toml"
    cfg.parent.mkdir()
    cfg.write_text('store = ":memory:"\ninput_roots = ["lidar", "/srv/lidar"]\noutput_roots = ["mosaics"]\n')
    s = load_settings(cfg)
    assert s.input_roots == [str(tmp_path / "conf" / "lidar"), "/srv/lidar"]
    assert s.output_roots == [str(tmp_path / "conf" / "mosaics")]
    monkeypatch.setenv("POINTMILL_OUTPUT_ROOTS", '["/srv/out"]')
    assert load_settings(cfg).output_roots == ["/srv/out"]
