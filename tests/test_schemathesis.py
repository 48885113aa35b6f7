"""Schemathesis against the live app: uvicorn on a free loopback port, the real service (memory
store, a real catalogue inside the roots, no job runner), its own /openapi.json. For a bounded
number of cases per operation: no 500, no status code or body the schema does not declare,
schema-invalid requests refused."""
from __future__ import annotations

import socket
from collections import Counter
import threading
import time

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi import checks as oa_checks

# imported here, not in the test: croniter's import runs `file` once (platform.architecture), a process
# that the cost-marker check charges to the test that happens to trigger it (this one, run on its own)
from pointmill.service.config import load_settings  # noqa: F401

pytestmark = pytest.mark.slow

TOKEN = "pm_schemathesis_token_0123456789abcdefghijkl"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    import uvicorn

    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.api import create_app
    from pointmill.service.auth import hash_token
    from pointmill.service.schedules import ScheduleSpec
    from pointmill.service.server import Service
    from pointmill.service.store import MemoryStore
    from pointmill.testing.synthetic import DEFAULT_BOUNDS, write_scene

    d = tmp_path_factory.mktemp("schemathesis")
    x0, y0 = DEFAULT_BOUNDS[:2]
    write_scene(d / "laz", seed=6, bounds=(x0, y0, x0 + 60, y0 + 60), density=2, tile=60)
    with Catalog(d / "cat.sqlite") as c:
        scan(c, [d / "laz"])
    spec = {"catalog": str(d / "cat.sqlite"), "output": str(d / "s.zarr"), "crs": "EPSG:25832", "tile": 20.0}
    s = load_settings(None, store=":memory:", input_roots=[str(d)], output_roots=[str(d)], max_request_bytes=100_000,
                      tokens=[{"name": "st", "hash": hash_token(TOKEN), "scopes": ["read", "submit", "admin"]}],
                      schedules=[ScheduleSpec(name="nightly", cron="0 2 * * *", spec=spec)])
    svc = Service(s, store=MemoryStore())
    job = svc.submit(spec, owner="st")  # something for the job routes to find
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(svc, manage=False), host="127.0.0.1", port=port,
                                           log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", job.id
    server.should_exit = True
    t.join(10)


@pytest.fixture(scope="module")
def api_schema(live):
    url, _ = live
    return schemathesis.openapi.from_url(f"{url}/openapi.json")


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.auth.auth()
class Bearer:
    """The token, set the way schemathesis knows about (so that its own tests without it stay so)."""

    def get(self, case, ctx):
        return TOKEN

    def set(self, case, data, ctx):
        case.headers = {**(case.headers or {}), "Authorization": f"Bearer {data}"}


@schema.parametrize()
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_conforms_to_its_schema(case, live):
    url, _ = live
    # positive_data_acceptance is left out: a request the schema allows may still be refused on
    # purpose (a catalogue outside the roots, an existing output, a job already finished)
    r = case.call_and_validate(base_url=url, excluded_checks=[oa_checks.positive_data_acceptance])
    CASES[(case.method, case.path, r.status_code)] += 1


CASES: Counter = Counter()


@pytest.fixture(scope="module", autouse=True)
def _tally():
    yield
    if CASES:  # shown with -s: how many cases each operation got, by status
        total = sum(CASES.values())
        print(f"\nschemathesis: {total} cases, statuses {sorted({k[2] for k in CASES})}")
        for k, n in sorted(CASES.items()):
            print(f"  {k[0]:5} {k[1]:24} {k[2]}: {n}")
