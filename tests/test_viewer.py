"""The viewer's routes on FastAPI's TestClient: the page and the offline docs (no external URL),
the vendored files, tiles (auth, PNG, errors, cache hits, invalidation when a job rewrites the
mosaic), the point query, and exports (scopes, background run, fetching the file)."""
from __future__ import annotations

import re
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pyproj import Transformer

from pointmill.service import tiles as T
from pointmill.service.api import create_app
from pointmill.service.auth import hash_token
from pointmill.service.config import load_settings
from pointmill.service.machine import JobState
from pointmill.service.server import Service
from pointmill.service.store import MemoryStore

from .test_tiles import decode, slippy
from .viewer_support import CRS, X0, Y0, H, finished_job, make_mosaic, touch_metadata

READ = "pm_viewer_read_0123456789abcdefghijklmnopqrs"
SUBMIT = "pm_viewer_submit_0123456789abcdefghijklmnopq"
BOTH = "pm_viewer_both_0123456789abcdefghijklmnopqrst"
EXTERNAL = re.compile(r"""(?:https?:)?//[a-z0-9.-]+\.[a-z]{2,}""", re.I)
TO_LL = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)


def H_(token):
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def env(tmp_path):
    tokens = [{"name": "reader", "hash": hash_token(READ), "scopes": ["read"]},
              {"name": "submitter", "hash": hash_token(SUBMIT), "scopes": ["submit"]},
              {"name": "ops", "hash": hash_token(BOTH), "scopes": ["read", "submit"]}]
    store = MemoryStore()
    svc = Service(load_settings(None, store=":memory:", tokens=tokens, exports_dir=str(tmp_path / "exports")),
                  store=store)
    out = tmp_path / "city.zarr"
    truth = make_mosaic(out)
    job = finished_job(store, out)
    app = create_app(svc, manage=False)
    with TestClient(app) as c:
        yield {"http": c, "app": app, "svc": svc, "store": store, "job": job, "out": out, "truth": truth,
               "tmp": tmp_path}


def centre_tile(z=19, dx=60.0, dy=50.0):
    lon, lat = TO_LL.transform(X0 + dx, Y0 + dy)
    tx, ty, _, _ = slippy(lon, lat, z)
    return z, tx, ty


# -- page, docs, vendored files ----------------------------------------------------------------------------
def test_page_is_served_without_token_and_names_no_external_host(env):
    http = env["http"]
    assert http.get("/", follow_redirects=False).headers["location"] == "/viewer/"
    r = http.get("/viewer/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    csp = r.headers["content-security-policy"]
    assert "connect-src 'self'" in csp and "script-src 'self'" in csp
    assert not EXTERNAL.search(r.text), EXTERNAL.search(r.text)
    for asset in re.findall(r'(?:src|href)="(/static/[^"]+)"', r.text):
        a = http.get(asset)
        assert a.status_code == 200, asset
    js = http.get("/static/viewer/viewer.js")
    assert js.headers["content-type"].startswith("text/javascript")
    assert not EXTERNAL.search(js.text)
    assert "/static/vendor/maplibre-gl-6.22.0/maplibre-gl.mjs" in js.text


def test_vendored_maplibre_and_swagger_ui_with_their_licences(env):
    http = env["http"]
    for path, needle in [("maplibre-gl-6.22.0/maplibre-gl.mjs", "6.22.0"),
                         ("maplibre-gl-6.22.0/maplibre-gl-worker.mjs", ""),
                         ("maplibre-gl-6.22.0/LICENSE.txt", "Redistribution and use"),
                         ("swagger-ui-dist-5.36.0/swagger-ui-bundle.js", ""),
                         ("swagger-ui-dist-5.36.0/LICENSE", "Apache License")]:
        r = http.get(f"/static/vendor/{path}")
        assert r.status_code == 200 and needle in r.text, path
    assert http.get("/static/vendor/maplibre-gl-6.22.0/package.json").json()["version"] == "6.22.0"
    assert http.get("/static/vendor/swagger-ui-dist-5.36.0/package.json").json()["version"] == "5.36.0"
    assert http.get("/static/vendor/maplibre-gl-6.22.0/maplibre-gl.mjs").headers["content-type"].startswith(
        "text/javascript")


def test_docs_load_offline(env):
    http = env["http"]
    r = http.get("/docs")
    assert r.status_code == 200
    assert not EXTERNAL.search(r.text), EXTERNAL.search(r.text)
    assets = re.findall(r"""(?:src|href|url)\s*[=:]\s*['"](/[^'"]+)['"]""", r.text)
    assert {a for a in assets if a.startswith("/static/")} >= {
        "/static/vendor/swagger-ui-dist-5.36.0/swagger-ui-bundle.js",
        "/static/vendor/swagger-ui-dist-5.36.0/swagger-ui.css"}
    for a in assets:
        assert http.get(a).status_code == 200, a
    paths = http.get("/openapi.json").json()["paths"]
    assert {"/tiles/{job_id}/{product}/{z}/{x}/{y}.png", "/point/{job_id}", "/exports",
            "/exports/{export_id}/file"} <= set(paths)
    assert http.get("/docs/oauth2-redirect").status_code == 200


# -- tiles ------------------------------------------------------------------------------------------------------------
def test_tiles_need_a_read_token(env):
    http, job = env["http"], env["job"]
    z, x, y = centre_tile()
    url = f"/tiles/{job.id}/dtm/{z}/{x}/{y}.png"
    assert http.get(url).status_code == 401
    assert http.get(url, headers=H_(SUBMIT)).status_code == 403
    assert http.get(f"/tiles/{job.id}").status_code == 401
    assert http.get(f"/point/{job.id}?lon=9&lat=51").status_code == 401
    assert http.get(url, headers=H_(READ)).status_code == 200


def test_layers_describe_the_map(env):
    http, job = env["http"], env["job"]
    m = http.get(f"/tiles/{job.id}", headers=H_(READ)).json()
    assert m["crs"] == "EPSG:25832" and m["state"] == "succeeded"
    w, s, e, n = m["bounds"]
    lon, lat = TO_LL.transform(X0 + 75, Y0 + 50)
    assert w < lon < e and s < lat < n
    names = [la["name"] for la in m["layers"]]
    assert names[:3] == ["dtm", "dsm", "chm"] and {"lambda_p", "lambda_f", "lambda_f_mean", "dtm_filled"} <= set(names)
    by = {la["name"]: la for la in m["layers"]}
    assert by["dtm"]["hillshade"] and not by["chm"]["hillshade"]
    assert by["lambda_f"]["directions"] == [0.0, 90.0, 180.0, 270.0]
    assert by["dtm_filled"]["kind"] == "flags" and [f["label"] for f in by["dtm_filled"]["flags"]] == [
        "interpolated", "filled"]
    assert by["lambda_p"]["vmin"] == 0.0 and by["lambda_p"]["vmax"] == 1.0
    assert m["colormaps"]["viridis"][0] == "#440154"
    ground_px = T.pixel_size(m["maxzoom"]) * np.cos(np.radians(lat))  # a cell spans 4 to 8 pixels at maxzoom
    assert 1.0 / 8 < ground_px <= 1.0 / 4


def test_tile_png_cached_and_errors(env):
    http, job = env["http"], env["job"]
    z, x, y = centre_tile()
    url = f"/tiles/{job.id}/dtm/{z}/{x}/{y}.png?cmap=viridis&vmin=100&vmax=108"
    a = http.get(url, headers=H_(READ))
    assert a.status_code == 200 and a.headers["content-type"] == "image/png" and a.headers["x-cache"] == "miss"
    b = http.get(url, headers=H_(READ))
    assert b.headers["x-cache"] == "hit" and b.content == a.content
    src = T.open_source(str(env["out"]))
    assert a.content == T.render_tile(src, "dtm", z, x, y, T.Style("viridis", 100.0, 108.0))
    assert (decode(a.content)[..., 3] == 255).all()
    # the page's own version in the URL may be cached by the browser; any other must be revalidated
    v = a.headers["x-mosaic-version"]
    assert "max-age=3600" in http.get(url + f"&v={v}", headers=H_(READ)).headers["cache-control"]
    assert "no-cache" in http.get(url + "&v=old", headers=H_(READ)).headers["cache-control"]
    for bad, code, field in [(f"/tiles/nojob/dtm/{z}/{x}/{y}.png", 404, None),
                             (f"/tiles/{job.id}/nolayer/{z}/{x}/{y}.png", 404, None),
                             (f"/tiles/{job.id}/dtm/3/9/0.png", 404, None),
                             (f"/tiles/{job.id}/dtm/{z}/{x}/{y}.png?cmap=nope", 422, "cmap"),
                             (f"/tiles/{job.id}/dtm/{z}/{x}/{y}.png?vmin=5&vmax=1", 422, "vmax"),
                             (f"/tiles/{job.id}/lambda_f/{z}/{x}/{y}.png", 422, "direction"),
                             (f"/tiles/{job.id}/lambda_f/{z}/{x}/{y}.png?direction=45", 422, "direction")]:
        r = http.get(bad, headers=H_(READ))
        assert r.status_code == code, (bad, r.text)
        if field:
            assert r.json()["errors"][0]["field"] == field
    ok = http.get(f"/tiles/{job.id}/lambda_f/{z}/{x}/{y}.png?direction=90", headers=H_(READ))
    assert ok.status_code == 200


def test_a_job_rewriting_the_mosaic_invalidates_its_tiles(env):
    http, job, store, out = env["http"], env["job"], env["store"], env["out"]
    env["app"].state.tiles.version.ttl = 0.0  # no memo: see every change at once
    z, x, y = centre_tile()
    url = f"/tiles/{job.id}/dtm/{z}/{x}/{y}.png?cmap=viridis&vmin=100&vmax=110"
    first = http.get(url, headers=H_(READ))
    assert http.get(url, headers=H_(READ)).headers["x-cache"] == "hit"

    # an incremental job over the same output starts: queued changes nothing, running does
    j2 = store.create_job({"output": str(out)}, output=str(out), name="again")
    assert http.get(url, headers=H_(READ)).headers["x-cache"] == "hit"
    store.claim(j2.id)
    make_mosaic(out, dtm_offset=3.0)  # its chunks land
    store.set_progress(j2.id, {"done": 6, "total": 6})
    second = http.get(url, headers=H_(READ))
    assert second.headers["x-cache"] == "miss" and second.content != first.content
    assert second.headers["x-mosaic-version"] != first.headers["x-mosaic-version"]
    src = T.open_source(str(out))
    assert second.content == T.render_tile(src, "dtm", z, x, y, T.Style("viridis", 100.0, 110.0))
    store.set_state(j2.id, JobState.SUCCEEDED)
    assert http.get(url, headers=H_(READ)).headers["x-cache"] == "miss"
    cache = env["app"].state.tiles.cache
    assert len(cache) == 1  # the tiles of the older versions are gone

    # a rewrite from outside the service (pointmill run) is seen through the metadata's mtime
    touch_metadata(out)
    assert http.get(url, headers=H_(READ)).headers["x-cache"] == "miss"


def test_point_query(env):
    http, job, t = env["http"], env["job"], env["truth"]
    x, y = X0 + 30.2, Y0 + H - 29.7
    lon, lat = TO_LL.transform(x, y)
    p = http.get(f"/point/{job.id}?lon={lon}&lat={lat}", headers=H_(READ)).json()
    assert p["inside"] and p["cells"]["base"] == {"row": 29, "col": 30}
    assert p["x"] == pytest.approx(x, abs=1e-6) and p["y"] == pytest.approx(y, abs=1e-6)
    assert p["dtm"] == float(t["dtm"][29, 30]) and p["dsm"] == float(t["dsm"][29, 30])
    assert p["chm"] == pytest.approx(12.0)
    assert p["lambda_p"] == float(t["lambda_p"][1, 1])
    assert p["lambda_f"]["90"] == float(t["lambda_f"][1, 1, 1])
    q = http.get(f"/point/{job.id}?x={x}&y={y}", headers=H_(READ)).json()
    assert q["dtm"] == p["dtm"] and q["lon"] == pytest.approx(lon)
    east = http.get(f"/point/{job.id}?x={X0 + 130}&y={Y0 + 50}", headers=H_(READ)).json()
    assert east["dtm"] is None and east["lambda_p"] is not None
    r = http.get(f"/point/{job.id}", headers=H_(READ))
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "lon"


# -- exports ------------------------------------------------------------------------------------------------------
def wait_export(http, eid, timeout=60):
    deadline = time.monotonic() + timeout
    while True:
        e = http.get(f"/exports/{eid}", headers=H_(READ)).json()
        if e["state"] in ("succeeded", "failed") or time.monotonic() > deadline:
            return e
        time.sleep(0.05)


def test_export_a_cog_and_fetch_it(env):
    import rasterio

    http, job, t = env["http"], env["job"], env["truth"]
    body = {"job": job.id, "kind": "cog", "layer": "dtm"}
    assert http.post("/exports", json=body, headers=H_(READ)).status_code == 403   # read cannot make files
    r = http.post("/exports", json=body, headers=H_(SUBMIT))
    assert r.status_code == 202, r.text
    e = r.json()
    assert e["state"] in ("queued", "running", "succeeded") and e["owner"] == "submitter"
    e = wait_export(http, e["id"])
    assert e["state"] == "succeeded", e
    assert [f["name"] for f in e["files"]] == ["dtm.tif", "dtm.json"]
    assert http.get(f"/exports/{e['id']}/file").status_code == 401
    f = http.get(f"/exports/{e['id']}/file", headers=H_(READ))
    assert f.status_code == 200
    path = env["tmp"] / "got.tif"
    path.write_bytes(f.content)
    with rasterio.open(path) as ds:
        assert ds.crs.to_epsg() == 25832 and ds.bounds.left == X0 and ds.bounds.top == Y0 + H
        np.testing.assert_array_equal(ds.read(1), t["dtm"])
    item = http.get(e["files"][1]["href"], headers=H_(READ)).json()
    assert item["type"] == "Feature" and any(a["href"].endswith("dtm.tif") for a in item["assets"].values())
    assert http.get(f"/exports/{e['id']}/files/../../etc/passwd", headers=H_(READ)).status_code == 404
    assert http.get(f"/exports/{e['id']}/files/nope.tif", headers=H_(READ)).status_code == 404
    listed = http.get("/exports", headers=H_(READ)).json()["exports"]
    assert [x["id"] for x in listed] == [e["id"]]


def test_export_any_layer_level_bbox_and_direction(env):
    """Through the export library: a morphology layer for one wind direction, and a window of an overview."""
    import rasterio

    from pointmill.workers.mosaic import Mosaic

    http, job, t = env["http"], env["job"], env["truth"]
    bbox = [X0 + 20.0, Y0 + 30.0, X0 + 80.0, Y0 + 70.0]
    reqs = {"lf90": {"job": job.id, "kind": "cog", "layer": "lambda_f", "direction": 90},
            "dtm1": {"job": job.id, "kind": "cog", "layer": "dtm", "level": 1, "bbox": bbox, "filled": "keep"}}
    ids = {k: http.post("/exports", json=v, headers=H_(SUBMIT)).json()["id"] for k, v in reqs.items()}
    got = {}
    for k, eid in ids.items():
        e = wait_export(http, eid)
        assert e["state"] == "succeeded", e
        path = env["tmp"] / f"{k}.tif"
        path.write_bytes(http.get(f"/exports/{eid}/file", headers=H_(READ)).content)
        with rasterio.open(path) as ds:
            got[k] = (ds.read(1), ds.transform, ds.count)
    lf, tr, count = got["lf90"]
    assert count == 1 and tr.a == 25.0 and (tr.c, tr.f) == (X0, Y0 + H)
    np.testing.assert_array_equal(lf, t["lambda_f"][1])
    d1, tr, _ = got["dtm1"]
    want = Mosaic.open(str(env["out"])).read("dtm", 1, bbox=bbox)
    assert tr.a == 2.0 and (tr.c, tr.f) == (want.transform[2], want.transform[5])
    np.testing.assert_array_equal(d1, want.data)
    # the level-1 cells are the means of the base cells
    r0 = int((Y0 + H - want.transform[5]) / 1.0)
    c0 = int((want.transform[2] - X0) / 1.0)
    assert d1[0, 0] == pytest.approx(float(np.nanmean(t["dtm"][r0:r0 + 2, c0:c0 + 2])), rel=1e-6)


def test_export_requests_are_checked_before_queuing(env):
    http, job, store, out = env["http"], env["job"], env["store"], env["out"]
    for body, field in [({"layer": "nope"}, "layer"), ({"layer": "dtm", "level": 9}, "level"),
                        ({"layer": "lambda_f", "direction": 45}, "direction"),
                        ({"layer": "dtm", "direction": 90}, "direction"),
                        ({"layer": "dtm", "bbox": [X0 + 10, Y0, X0, Y0 + 10]}, "bbox")]:
        r = http.post("/exports", json={"job": job.id, "kind": "cog", **body}, headers=H_(SUBMIT))
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == field, (body, r.text)
    r = http.post("/exports", json={"job": job.id, "kind": "tiff"}, headers=H_(SUBMIT))
    assert r.status_code == 422 and "kind" in r.json()["errors"][0]["field"]
    assert http.post("/exports", json={"job": "nojob"}, headers=H_(SUBMIT)).status_code == 404
    running = store.create_job({"output": str(out)}, output=str(out))
    store.claim(running.id)
    r = http.post("/exports", json={"job": running.id}, headers=H_(SUBMIT))
    assert r.status_code == 409 and "only a finished job" in r.json()["message"]
    assert http.get("/exports/nope", headers=H_(READ)).status_code == 404
    assert http.get("/exports", headers=H_(READ)).json()["exports"] == []


def test_a_failed_export_says_why_and_records_survive_a_restart(env, tmp_path):
    from pointmill.service.export_api import ExportRequest, ExportRunner

    svc, job = env["svc"], env["job"]
    seen = {}

    def boom(mosaic, req, out_dir):
        import threading

        seen["thread"] = threading.current_thread().name
        raise RuntimeError("disk full")

    runner = ExportRunner(svc, tmp_path / "ex", runner=boom)
    rec = runner.submit(ExportRequest(job=job.id))
    runner.close()
    assert runner.get(rec.id).state == "failed" and runner.get(rec.id).error == "RuntimeError: disk full"
    assert seen["thread"].startswith("pointmill-export")  # never the caller's thread
    from pointmill.service.errors import JobStateError

    with pytest.raises(JobStateError, match="disk full"):
        runner.file(rec.id)

    # a record left 'running' by a killed service is failed on the next start, with the reason
    import json

    p = tmp_path / "ex" / rec.id / "export.json"
    d = json.loads(p.read_text())
    d.update(state="running", error=None)
    p.write_text(json.dumps(d))
    again = ExportRunner(svc, tmp_path / "ex")
    r2 = again.get(rec.id)
    assert r2.state == "failed" and "stopped before it finished" in r2.error
    again.close()
