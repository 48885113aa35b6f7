"""Hypothesis fuzz of the job spec and of the HTTP API (FastAPI's TestClient on the real app and
service, with a real catalogue inside the roots): whatever comes in, only validation errors
(SpecError) and 4xx responses come out, and every status code is one the OpenAPI schema
declares for that route. Bounded example counts keep it to seconds."""
from __future__ import annotations

import json
import math
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pointmill.service.api import create_app
from pointmill.service.auth import hash_token
from pointmill.service.config import ServiceLimits, load_settings
from pointmill.service.server import Service
from pointmill.service.spec import LIBRARY_LIMITS, JobSpec, SpecError
from pointmill.service.store import MemoryStore

TOKEN = "pm_fuzz_tests_token_0123456789abcdefghijklmn"
FIELDS = list(JobSpec.model_fields)

# any JSON-ish value, with the awkward numbers in it
scalars = (st.none() | st.booleans() | st.integers() | st.integers(min_value=-10**400, max_value=10**400)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=30)
           | st.sampled_from(["EPSG:25832", "EPSG:4326", "EPSG:4978", "smrf", "csf", "pmf", "ptin", "existing",
                              "urban", "dsm", "morphology", "full", "resume", "replace", "incremental", "/etc/shadow",
                              "../../x", "nearest", "none", "", "\x00"]))
values = st.recursive(scalars, lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids,
                                                                                        max_size=5), max_leaves=20)
numbers = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(min_value=-10**30, max_value=10**30)
           | st.sampled_from([5e-324, 1e-300, 1e-12, 0.0, -0.0, 0.5, 1.0, 1e15, 1.1e15, 1e308]))
polygon = st.fixed_dictionaries({"type": st.sampled_from(["Polygon", "MultiPolygon", "Point"]),
                                 "coordinates": st.lists(st.lists(st.lists(numbers, max_size=3), max_size=6),
                                                         max_size=2)},
                                optional={"crs": values})
field_values = {
    "tile": numbers, "cell": numbers, "buffer": numbers | st.none(),
    "area": st.lists(numbers, max_size=5) | polygon | values,
    "products": st.lists(st.sampled_from(["dsm", "dtm", "chm", "morphology", "lai"]), max_size=5) | values,
    "ground": st.fixed_dictionaries({"method": st.sampled_from(["smrf", "pmf", "csf", "ptin", "existing", "x"])},
                                    optional={"preset": st.sampled_from(["urban", "rural", "forest", "steep", "x"]),
                                              "slope": numbers, "window": numbers, "threshold": numbers,
                                              "cell": numbers, "resolution": numbers}) | values,
    "noise": st.dictionaries(st.sampled_from(["enabled", "k", "multiplier", "isolated", "radius", "x"]),
                             numbers | st.booleans(), max_size=4) | values,
    "dtm": st.dictionaries(st.sampled_from(["max_edge", "fill", "thin", "x"]), numbers | st.text(max_size=8),
                           max_size=3) | values,
    "dsm": st.dictionaries(st.sampled_from(["fill_holes", "x"]), numbers, max_size=2) | values,
    "morphology": st.dictionaries(st.sampled_from(["cell", "directions", "use_classes", "height_threshold"]),
                                  numbers | st.lists(numbers, max_size=3) | st.booleans(), max_size=3) | values,
    "helmert": st.lists(st.dictionaries(st.sampled_from(["source", "tx", "rx", "s", "convention"]),
                                        numbers | st.sampled_from(["EPSG:31468", "position_vector", "x"]),
                                        max_size=5), max_size=2) | values,
}


def mutations(base: dict):
    """``base`` with some fields replaced, removed or added."""
    keys = st.sampled_from(FIELDS + ["colour", "", "x" * 50])
    return st.tuples(
        st.dictionaries(keys, values, max_size=3),
        st.fixed_dictionaries({}, optional={k: v for k, v in field_values.items()}),
        st.lists(st.sampled_from(FIELDS), max_size=3),
    ).map(lambda t: {**{k: v for k, v in base.items() if k not in t[2]}, **t[0], **t[1]})


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.testing.synthetic import DEFAULT_BOUNDS, write_scene

    d = tmp_path_factory.mktemp("fuzz")
    x0, y0 = DEFAULT_BOUNDS[:2]
    write_scene(d / "laz", seed=5, bounds=(x0, y0, x0 + 60, y0 + 60), density=2, tile=60)
    with Catalog(d / "cat.sqlite") as c:
        scan(c, [d / "laz"])
    base = {"catalog": str(d / "cat.sqlite"), "output": str(d / "out.zarr"), "crs": "EPSG:25832",
            "area": [x0, y0, x0 + 60, y0 + 60], "tile": 20.0, "cell": 1.0}
    return d, base


FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                         HealthCheck.too_slow])


def test_spec_fuzz_only_spec_errors(world):
    _, base = world

    @FUZZ
    @given(mutations(base))
    def check(data):
        try:
            spec = JobSpec.parse(data)
        except SpecError as exc:
            assert exc.errors and all(isinstance(f, str) and isinstance(m, str) for f, m in exc.errors)
            return
        # a valid spec: every derived value is finite, and the limits check only says no with SpecError
        assert math.isfinite(spec.effective_buffer()) and spec.tile > 0 and spec.cell > 0
        for limits in (LIBRARY_LIMITS, ServiceLimits()):
            try:
                spec.check_limits(limits)
            except SpecError:
                pass
        json.dumps(spec.model_dump(mode="json"), allow_nan=False)

    check()


@pytest.fixture(scope="module")
def api(world):
    d, base = world
    s = load_settings(None, store=":memory:", max_request_bytes=200_000, input_roots=[str(d)],
                      output_roots=[str(d)],
                      tokens=[{"name": "fuzz", "hash": hash_token(TOKEN), "scopes": ["read", "submit", "admin"]}])
    svc = Service(s, store=MemoryStore())
    app = create_app(svc, manage=False)
    with TestClient(app, raise_server_exceptions=False) as c:
        schema = c.get("/openapi.json").json()
        yield svc, c, schema


def _documented(schema: dict, template: str, method: str) -> set[int]:
    op = schema["paths"][template][method.lower()]
    return {int(k) for k in op["responses"]}


def test_http_fuzz_job_specs_only_4xx(api, world):
    svc, c, schema = api
    _, base = world
    allowed = _documented(schema, "/jobs", "post")
    seen = []

    @FUZZ
    @given(mutations(base))
    def check(data):
        try:
            body = json.dumps(data, allow_nan=True).encode()
        except ValueError:  # ints beyond JSON's reach: send them as text anyway
            body = repr(data).encode()
        r = c.post("/jobs", content=body, headers={"Authorization": f"Bearer {TOKEN}",
                                                   "Content-Type": "application/json"})
        assert r.status_code < 500 and r.status_code in allowed, (r.status_code, r.text[:500], data)
        seen.append(r.status_code)
        if r.status_code == 201:  # accepted: free the output for the next example
            svc.store.set_state(r.json()["id"], "cancelled")

    check()
    assert seen.count(201) >= 3 and seen.count(422) >= 100, sorted(set(seen))  # both sides explored


def test_http_fuzz_raw_bodies_paths_and_queries(api):
    svc, c, schema = api
    templates = [("POST", "/jobs"), ("GET", "/jobs"), ("GET", "/jobs/{job_id}"), ("POST", "/jobs/{job_id}/cancel"),
                 ("GET", "/jobs/{job_id}/report"), ("GET", "/jobs/{job_id}/chunks"), ("GET", "/products"),
                 ("GET", "/schedules"), ("GET", "/health")]
    raw = (st.binary(max_size=300) | st.sampled_from([b"[" * 200_00 + b"]" * 200_00, b'{"tile": Infinity}',
                                                      b'{"tile": NaN}', b"\xff\xfe\x00", b"null", b"[]", b'"x"',
                                                      b"1e999", b'{"a":' * 5000 + b"1" + b"}" * 5000]))
    query = st.dictionaries(st.sampled_from(["state", "limit", "x"]),
                            st.text(max_size=12) | st.integers().map(str), max_size=2)
    auth = st.sampled_from([f"Bearer {TOKEN}", "Bearer pm_wrong", "Basic Zm9vOmJhcg==", "", "Bearer "])

    @FUZZ
    @given(st.sampled_from(templates), st.text(max_size=20), raw, query, auth)
    def check(route, job_id, body, params, authorization):
        method, template = route
        path = template.replace("{job_id}", quote(job_id, safe="") or "x")
        headers = {"Content-Type": "application/json"}
        if authorization:
            headers["Authorization"] = authorization
        r = c.request(method, path, content=body if method == "POST" else None, params=params, headers=headers)
        assert r.status_code < 500 and r.status_code in _documented(schema, template, method) | {404}, \
            (method, path, r.status_code, r.text[:300])
        if r.status_code == 201:
            svc.store.set_state(r.json()["id"], "cancelled")

    check()


def test_named_malformed_requests(api):
    """The issue's cases, one by one."""
    _, c, _ = api
    h = {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"}
    cases = {b"[" * 100_000 + b"]" * 100_000: "nested too deep", b'{"catalog": "\xff"}': "not UTF-8",
             b'{"tile": Infinity}': "Infinity is not valid JSON", b'{"tile": NaN}': "NaN is not valid JSON",
             b'{"tile": 1e999}': "not a finite number"}
    for body, msg in cases.items():
        r = c.post("/jobs", content=body, headers=h)
        assert r.status_code == 422 and msg in r.text, (body[:30], r.text)
    assert c.post("/jobs", content=b" " * 300_000, headers=h).status_code == 413
