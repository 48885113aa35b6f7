"""The HTTP API on FastAPI's TestClient: auth and scopes, validation (422 naming fields),
size limits, the error table, and the routes over a store (no job runner, no cluster)."""
from __future__ import annotations

import json
import tempfile

import pytest
from fastapi.testclient import TestClient

from pointmill.service.api import ERROR_STATUS, create_app, status_for
from pointmill.service.auth import hash_token
from pointmill.service.config import load_settings
from pointmill.service.errors import (AuthError, JobNotFoundError, JobStateError, OutputBusyError, PayloadTooLargeError,
                            ScopeError)
from pointmill.service.server import Service
from pointmill.service.spec import SpecError
from pointmill.service.store import MemoryStore

READ = "pm_read_token_for_tests_0123456789abcdefghij"
SUBMIT = "pm_submit_token_for_tests_0123456789abcdefgh"
BOTH = "pm_both_token_for_tests_0123456789abcdefghijk"


@pytest.fixture(scope="module")
def catalog(tmp_path_factory):
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.testing.synthetic import DEFAULT_BOUNDS, write_scene

    d = tmp_path_factory.mktemp("scene")
    x0, y0 = DEFAULT_BOUNDS[:2]
    write_scene(d / "laz", seed=1, bounds=(x0, y0, x0 + 100, y0 + 100), density=2, tile=100)
    with Catalog(d / "cat.sqlite") as c:
        scan(c, [d / "laz"])
    return str(d / "cat.sqlite"), (x0, y0, x0 + 100, y0 + 100)


def settings(**kw):
    tokens = [{"name": "reader", "hash": hash_token(READ), "scopes": ["read"]},
              {"name": "submitter", "hash": hash_token(SUBMIT), "scopes": ["submit"]},
              {"name": "ops", "hash": hash_token(BOTH, method="pbkdf2_sha256", iterations=1000),
               "scopes": ["read", "submit"]}]
    kw.setdefault("input_roots", [tempfile.gettempdir()])  # pytest's tmp_path folders
    kw.setdefault("output_roots", [tempfile.gettempdir()])
    return load_settings(None, store=":memory:", tokens=tokens, **kw)


@pytest.fixture
def svc():
    return Service(settings(max_request_bytes=4096), store=MemoryStore())


@pytest.fixture
def http(svc):
    with TestClient(create_app(svc, manage=False)) as c:
        yield c


def H(token):
    return {"Authorization": f"Bearer {token}"}


def spec_for(cat, tmp_path, **kw):
    path, (x0, y0, x1, y1) = cat
    d = {"catalog": path, "output": str(tmp_path / "out.zarr"), "crs": "EPSG:25832", "area": [x0, y0, x1, y1],
         "tile": 50, "cell": 1.0}
    d.update(kw)
    return d


# -- auth -----------------------------------------------------------------------------------------------
def test_no_token_is_401_with_challenge(http):
    r = http.get("/jobs")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert r.json()["error"] == "AuthError" and "missing bearer token" in r.json()["message"]


def test_wrong_token_is_401(http):
    assert http.get("/jobs", headers=H("pm_nope")).status_code == 401
    assert http.get("/jobs", headers={"Authorization": "Basic abc"}).status_code == 401
    assert http.get("/jobs", headers=H(READ + "x")).status_code == 401


def test_read_token_cannot_submit_or_cancel(http, catalog, tmp_path):
    r = http.post("/jobs", json=spec_for(catalog, tmp_path), headers=H(READ))
    assert r.status_code == 403 and "lacks the 'submit' scope" in r.json()["message"]
    assert http.post("/jobs/x/cancel", headers=H(READ)).status_code == 403
    assert http.get("/jobs", headers=H(READ)).status_code == 200


def test_submit_only_token_cannot_read(http):
    assert http.get("/jobs", headers=H(SUBMIT)).status_code == 403


def test_pbkdf2_token_and_health_without_token(http):
    assert http.get("/jobs", headers=H(BOTH)).status_code == 200
    assert http.get("/health").json()["status"] == "ok"


def test_tokens_are_not_stored_in_clear(tmp_path):
    from pointmill.service.auth import add_token, load_tokens_file, verify_token

    f = tmp_path / "tokens.json"
    tok = add_token(f, "ci", ["read", "submit"])
    text = f.read_text()
    assert tok not in text and tok[3:] not in text
    (e,) = load_tokens_file(f)
    assert e.hash.startswith("sha256$") and verify_token(tok, e.hash) and not verify_token(tok + "x", e.hash)
    assert oct(f.stat().st_mode & 0o777) == "0o600"
    s = load_settings(None, store=":memory:", tokens_file=str(f))
    assert tok not in json.dumps(s.model_dump())
    with pytest.raises(ValueError, match="exists already"):
        add_token(f, "ci", ["read"])
    with pytest.raises(ValueError, match="unknown scope"):
        add_token(f, "x", ["root"])


def test_auth_off_on_trusted_loopback(catalog, tmp_path):
    svc = Service(settings(auth=False), store=MemoryStore())
    with TestClient(create_app(svc, manage=False)) as c:
        assert c.get("/jobs").status_code == 200


# -- validation --------------------------------------------------------------------------------------
@pytest.mark.parametrize("change, field", [
    ({"products": ["dsm", "lai"]}, "products"),
    ({"cell": -1.0}, "cell"),
    ({"crs": "EPSG:999999"}, "crs"),
    ({"area": [100.0, 100.0, 200.0, 200.0]}, "area"),  # far from the catalogue's files
    ({"catalog": "/nonexistent/cat.sqlite"}, "catalog"),
    ({"ground": {"method": "smrf", "slope": -3}}, "ground.slope"),
    ({"colour": "red"}, "colour"),
])
def test_invalid_spec_is_422_naming_the_field(http, svc, catalog, tmp_path, change, field):
    r = http.post("/jobs", json=spec_for(catalog, tmp_path, **change), headers=H(SUBMIT))
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["error"] == "SpecError"
    assert field in [e["field"] for e in body["errors"]], body
    assert svc.store.list_jobs() == []  # nothing queued


def test_every_bad_field_is_named_at_once(http, catalog, tmp_path):
    r = http.post("/jobs", json=spec_for(catalog, tmp_path, cell=-1, products=["x"], crs="EPSG:4326"),
                  headers=H(SUBMIT))
    assert r.status_code == 422
    assert {"cell", "products", "crs"} <= {e["field"] for e in r.json()["errors"]}


def test_body_not_json_or_not_an_object(http):
    r = http.post("/jobs", content=b"{nope", headers={**H(SUBMIT), "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "<body>"
    r = http.post("/jobs", json=[1, 2], headers=H(SUBMIT))
    assert r.status_code == 422 and "JSON object" in r.json()["errors"][0]["message"]


def test_request_size_limit(http, catalog, tmp_path):
    big = spec_for(catalog, tmp_path, name="x" * 5000)
    r = http.post("/jobs", json=big, headers=H(SUBMIT))
    assert r.status_code == 413 and r.json()["error"] == "PayloadTooLargeError"

    def gen():  # a streamed body, no Content-Length
        for _ in range(10):
            yield b" " * 1000

    r = http.post("/jobs", content=gen(), headers={**H(SUBMIT), "Content-Type": "application/json"})
    assert r.status_code == 413


def test_bad_query_parameter_is_422(http):
    r = http.get("/jobs?state=bogus", headers=H(READ))
    assert r.status_code == 422 and r.json()["errors"][0]["field"].startswith("query.state")


# -- routes ------------------------------------------------------------------------------------------------
def test_submit_list_get_cancel_report(http, svc, catalog, tmp_path):
    r = http.post("/jobs", json=spec_for(catalog, tmp_path, name="city"), headers=H(SUBMIT))
    assert r.status_code == 201, r.text
    job = r.json()
    assert job["state"] == "queued" and job["name"] == "city" and job["owner"] == "submitter"
    assert job["output"] == str((tmp_path / "out.zarr").resolve())
    assert job["spec"]["tile"] == 50.0 and job["spec"]["products"] == ["dsm", "dtm", "chm"]
    jid = job["id"]
    # same output while the first is active: refused
    r = http.post("/jobs", json=spec_for(catalog, tmp_path), headers=H(SUBMIT))
    assert r.status_code == 409 and jid in r.json()["message"]
    lst = http.get("/jobs", headers=H(READ)).json()["jobs"]
    assert [j["id"] for j in lst] == [jid]
    assert http.get("/jobs?state=running", headers=H(READ)).json()["jobs"] == []
    got = http.get(f"/jobs/{jid}", headers=H(READ)).json()
    assert got["chunks"] == {} and got["errors"] == []
    r = http.get(f"/jobs/{jid}/report", headers=H(READ))
    assert r.status_code == 409 and "queued" in r.json()["message"]
    r = http.post(f"/jobs/{jid}/cancel", headers=H(SUBMIT))
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    r = http.post(f"/jobs/{jid}/cancel", headers=H(SUBMIT))
    assert r.status_code == 409 and "already cancelled" in r.json()["message"]
    assert http.get("/jobs/nope", headers=H(READ)).status_code == 404
    assert http.get("/jobs/nope/chunks", headers=H(READ)).status_code == 404


def test_job_view_shows_chunks_by_state_and_errors(http, svc, catalog, tmp_path):
    from pointmill.service.machine import ChunkState, JobState

    job = svc.submit(spec_for(catalog, tmp_path))
    svc.store.claim()
    led = svc.store.ledger(job.id)
    for k in ("t_0_0", "t_1_0", "t_2_0"):
        led.start(k, "fp")
    led.finish("t_0_0", ChunkState.DONE, worker="w1", points=10)
    led.finish("t_1_0", ChunkState.FAILED, worker="w2", error="UnreadableFileError: a.laz: bad")
    svc.store.set_progress(job.id, {"total": 3, "done": 1, "failed": 1, "points_per_s": 1e6, "eta_s": 4.0})
    d = http.get(f"/jobs/{job.id}", headers=H(READ)).json()
    assert d["state"] == "running"
    assert d["chunks"] == {"done": 1, "failed": 1, "running": 1}
    assert d["errors"] == [{"key": "t_1_0", "error": "UnreadableFileError: a.laz: bad", "attempts": 1,
                            "worker": "w2"}]
    assert d["progress"]["points_per_s"] == 1e6 and d["progress"]["eta_s"] == 4.0
    ch = http.get(f"/jobs/{job.id}/chunks?state=done", headers=H(READ)).json()["chunks"]
    assert [c["key"] for c in ch] == ["t_0_0"] and ch[0]["points"] == 10
    svc.store.set_state(job.id, JobState.PARTIAL, report={"state": "partial", "failed": 1})
    assert http.get(f"/jobs/{job.id}/report", headers=H(READ)).json() == {"state": "partial", "failed": 1}
    prods = http.get("/products", headers=H(READ)).json()
    assert [p["name"] for p in prods["products"]][:3] == ["dsm", "dtm", "chm"]
    assert prods["mosaics"][0]["job"] == job.id and prods["mosaics"][0]["state"] == "partial"


def test_docs_and_openapi(http):
    assert http.get("/docs").status_code == 200
    api = http.get("/openapi.json").json()
    assert {"/jobs", "/jobs/{job_id}", "/jobs/{job_id}/cancel", "/jobs/{job_id}/report", "/products"} <= set(api["paths"])
    assert any(v.get("scheme") == "bearer" for v in api["components"]["securitySchemes"].values())
    body = api["paths"]["/jobs"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert "catalog" in body["properties"] and "$ref" not in json.dumps(body)


def test_error_table():
    assert status_for(SpecError([("cell", "x")])) == 422
    assert status_for(AuthError("x")) == 401
    assert status_for(ScopeError("x")) == 403
    assert status_for(JobNotFoundError("x")) == 404
    assert status_for(OutputBusyError("o", "j")) == 409
    assert status_for(JobStateError("x")) == 409
    assert status_for(PayloadTooLargeError("x")) == 413
    assert status_for(RuntimeError("x")) == 500
    assert len({t for t, _ in ERROR_STATUS}) == len(ERROR_STATUS)


# -- jobs belong to their owner ------------------------------------------------------------------------
OTHER = "pm_other_submitter_token_0123456789abcdefgh"
ADMIN = "pm_admin_token_for_tests_0123456789abcdefghi"


@pytest.fixture
def owners():
    tokens = [{"name": "alice", "hash": hash_token(SUBMIT), "scopes": ["read", "submit"]},
              {"name": "bob", "hash": hash_token(OTHER), "scopes": ["read", "submit"]},
              {"name": "root", "hash": hash_token(ADMIN), "scopes": ["submit", "admin"]}]
    svc = Service(load_settings(None, store=":memory:", tokens=tokens, input_roots=[tempfile.gettempdir()],
                                output_roots=[tempfile.gettempdir()]), store=MemoryStore())
    with TestClient(create_app(svc, manage=False)) as c:
        yield svc, c


def test_only_the_owner_or_an_admin_cancels(owners, catalog, tmp_path):
    svc, c = owners
    a = c.post("/jobs", json=spec_for(catalog, tmp_path / "a"), headers=H(SUBMIT)).json()
    assert a["owner"] == "alice"
    r = c.post(f"/jobs/{a['id']}/cancel", headers=H(OTHER))
    assert r.status_code == 403 and "belongs to 'alice'" in r.json()["message"] and "'admin'" in r.json()["message"]
    assert svc.store.get_job(a["id"]).state.value == "queued" and not svc.store.get_job(a["id"]).cancel_requested
    assert c.post(f"/jobs/{a['id']}/cancel", headers=H(SUBMIT)).json()["state"] == "cancelled"  # the owner
    b = c.post("/jobs", json=spec_for(catalog, tmp_path / "b"), headers=H(OTHER)).json()
    r = c.post(f"/jobs/{b['id']}/cancel", headers=H(ADMIN))  # an admin cancels anyone's
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    # scheduled jobs belong to no token: only an admin cancels them
    job = svc.submit(spec_for(catalog, tmp_path / "c"), owner="schedule:nightly", schedule="nightly")
    assert c.post(f"/jobs/{job.id}/cancel", headers=H(SUBMIT)).status_code == 403
    assert c.post(f"/jobs/{job.id}/cancel", headers=H(ADMIN)).status_code == 200
    assert c.post("/jobs/nope/cancel", headers=H(OTHER)).status_code == 404


def test_token_command_accepts_the_admin_scope(tmp_path, capsys):
    from pointmill.service.auth import load_tokens_file
    from pointmill.service.cli import main

    f = tmp_path / "tokens.json"
    assert main(["token", "ops", "--scopes", "read,submit,admin", "--tokens-file", str(f)]) == 0
    tok = capsys.readouterr().out.strip()
    (e,) = load_tokens_file(f)
    assert e.scopes == ["read", "submit", "admin"] and tok.startswith("pm_")
    assert main(["token", "x", "--scopes", "root", "--tokens-file", str(f)]) != 0
