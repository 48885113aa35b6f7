"""The map viewer in a real browser: Debian's headless Chromium driven by selenium (Debian's
chromedriver; nothing is downloaded), against ``pointmill serve`` running a small synthetic job.

The page is opened before the job is submitted, so it must pick the job up and follow it to
its end without a reload. Then: every request the browser made went to the service (the page
works offline), the DTM layer draws coloured pixels where the mosaic has data and leaves the
background showing where it has none (the mosaic reaches 50 m east of the LiDAR) and outside
it, a click shows the DTM value of the clicked cell, and a screenshot is saved.
"""
from __future__ import annotations

import io
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

from pointmill.service.auth import hash_token

pytestmark = [pytest.mark.cluster, pytest.mark.timeout(600)]

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
TOKEN = "pm_browser_submit_and_read_0123456789abcdefgh"
READER = "pm_browser_read_only_0123456789abcdefghijklm"
X0, Y0 = 500000.0, 5700000.0
DATA = (X0, Y0, X0 + 100.0, Y0 + 100.0)      # where the LiDAR is
AREA = [X0, Y0, X0 + 150.0, Y0 + 100.0]      # the mosaic: 50 m more to the east, the last 25 m without data
BACKGROUND = (0xDD, 0xE3, 0xEA)              # the page's map background (viewer.js)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--enable-unsafe-swiftshader",
         "--window-size=1200,800"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(fn, timeout=120.0, poll=0.1, what="condition"):
    deadline = time.monotonic() + timeout
    while True:
        v = fn()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not reached in {timeout:.0f} s")
        time.sleep(poll)


@pytest.fixture(scope="module")
def browser_available():
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip("Debian's chromium and chromium-driver are not installed (apt-get install chromium "
                    "chromium-driver)")
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.skip("selenium is not installed (pip install -e '.[test]')")


@pytest.fixture(scope="module")
def service(tmp_path_factory, browser_available):
    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.client import Client
    from pointmill.testing.synthetic import write_scene

    root = tmp_path_factory.mktemp("browser")
    write_scene(root / "laz", seed=5, bounds=DATA, density=8, tile=50)
    with Catalog(root / "cat.sqlite") as c:
        scan(c, [root / "laz"])
    port = free_port()
    cfg = root / "service.toml"
    cfg.write_text(f"""
store = "{root / 'service.sqlite'}"
host = "127.0.0.1"
port = {port}
n_workers = 2
max_in_flight = 2
poll_interval = 0.2
log_level = "warning"

[[tokens]]
name = "ops"
hash = "{hash_token(TOKEN)}"
scopes = ["read", "submit"]

[[tokens]]
name = "viewer"
hash = "{hash_token(READER)}"
scopes = ["read"]
""")
    log = open(root / "server.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "pointmill.service.cli", "serve", "--config", str(cfg)],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=root)
    url = f"http://127.0.0.1:{port}"
    client = Client(url, TOKEN, timeout=30)

    def up():
        if proc.poll() is not None:
            raise RuntimeError((root / "server.log").read_text())
        try:
            return client.health()["status"] == "ok"
        except Exception:  # noqa: BLE001 - not up yet
            return False

    wait_until(up, 90, 0.2, "the service")
    yield {"url": url, "client": client, "root": root}
    import os
    import signal

    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    client.close()
    log.close()


@pytest.fixture(scope="module")
def driver(browser_available, tmp_path_factory):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service as DriverService

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in FLAGS:
        opts.add_argument(f)
    opts.add_argument("--user-data-dir=" + tempfile.mkdtemp(dir=tmp_path_factory.mktemp("chromium")))
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    d = webdriver.Chrome(options=opts, service=DriverService(executable_path=CHROMEDRIVER))
    d.set_page_load_timeout(60)
    yield d
    d.quit()


def state(driver, expr):
    return driver.execute_script(f"const s = window.pointmillViewer; return s ? ({expr}) : null;")


def map_idle(driver):
    return driver.execute_script(
        "const s = window.pointmillViewer; return !!(s && s.map && s.map.getSource('product') && "
        "s.map.loaded() && s.map.areTilesLoaded() && s.tilesLoaded > 0);")


def screen_pixel(element, px, py) -> tuple[int, int, int]:
    from PIL import Image

    img = Image.open(io.BytesIO(element.screenshot_as_png)).convert("RGB")
    ratio = img.width / element.size["width"]
    return img.getpixel((int(px * ratio), int(py * ratio)))


def screen_rgb(driver, element, lon, lat) -> tuple[tuple[int, int, int], tuple[int, int]]:
    """The colour of the map at (lon, lat) in a screenshot of the map element, and its pixel."""
    px, py = driver.execute_script("const p = window.pointmillViewer.map.project([arguments[0], arguments[1]]);"
                                   "return [p.x, p.y];", lon, lat)
    return screen_pixel(element, px, py), (px, py)


def click_job(driver, job_id, attempts=5):
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.common.by import By

    for _ in range(attempts):
        try:
            driver.find_element(By.CSS_SELECTOR, f"#jobs li[data-job='{job_id}']").click()
            return
        except StaleElementReferenceException:  # redrawn by a poll in between
            time.sleep(0.1)
    raise AssertionError(f"could not click job {job_id}")


def test_viewer_in_headless_chromium(service, driver, tmp_path):
    from pyproj import Transformer
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    url, client, root = service["url"], service["client"], service["root"]
    to_ll = Transformer.from_crs("EPSG:25832", "EPSG:4326", always_xy=True)

    # 1. the page opens with a read-only token in the fragment (never sent to the server)
    driver.get(f"{url}/viewer/#token={READER}")
    wait_until(lambda: state(driver, "s.ready"), 180, what="the map")
    driver.execute_script("window.__sameDocument = true;")
    wait_until(lambda: "no jobs yet" in driver.find_element(By.ID, "jobs").text, 90, what="the empty job list")
    assert driver.execute_script("return location.hash.includes('token')") is False
    assert driver.execute_script("return localStorage.getItem('pointmill.token')") == READER

    # 2. a job is submitted: the page lists it and follows its state to the end, without a reload
    spec = {"catalog": str(root / "cat.sqlite"), "output": str(root / "city.zarr"), "crs": "EPSG:25832",
            "area": AREA, "tile": 25.0, "cell": 1.0, "buffer": 28.0, "allow_seams": True, "name": "browser-city",
            "products": ["dsm", "dtm", "chm", "morphology"], "morphology": {"cell": 25.0, "directions": 4}}
    job = client.submit(spec)
    seen = set()
    t_submit = time.monotonic()

    def finished():  # the list is redrawn at each poll: read it in one script
        s = driver.execute_script("const li = document.querySelector(`#jobs li[data-job='${arguments[0]}']`);"
                                  "return li ? li.dataset.state : null;", job.id)
        seen.add(s)
        return s in ("succeeded", "partial", "failed", "cancelled")

    wait_until(finished, 400, 0.1, "the job's end in the page")
    took = time.monotonic() - t_submit
    st = job.status()
    assert st.state == "succeeded", (st.state, st.data.get("error"), st.data.get("errors", [])[:2])
    assert seen & {"queued", "running"}, (seen, f"the job took {took:.1f} s")  # shown while it ran, then its end
    assert "succeeded" in seen
    assert driver.execute_script("return window.__sameDocument === true")  # no reload
    text = driver.execute_script("return document.querySelector(`#jobs li[data-job='${arguments[0]}']`).innerText",
                                 job.id)
    assert "browser-city" in text and "succeeded" in text and f"{st.progress['total']}/{st.progress['total']}" in text

    # 3. the DTM, opaque and without hillshade, so that what is drawn is the tile's own colour
    click_job(driver, job.id)
    wait_until(lambda: state(driver, "s.meta && s.meta.state === 'succeeded' && s.layer === 'dtm'"), 120,
               what="the DTM layer")
    driver.find_element(By.ID, "hillshade").click()
    driver.execute_script("const o = document.getElementById('opacity'); o.value = 1;"
                          "o.dispatchEvent(new Event('input'));")
    from selenium.webdriver.support.ui import Select

    Select(driver.find_element(By.ID, "cmap-select")).select_by_value("viridis")
    wait_until(lambda: state(driver, "s.cmap") == "viridis", 60, what="the colour map")
    wait_until(lambda: map_idle(driver), 180, 0.2, "the tiles")
    time.sleep(0.5)
    assert state(driver, "s.map.getPaintProperty('product', 'raster-opacity')") == 1
    assert state(driver, "s.map.getLayer('hillshade') === undefined")
    assert state(driver, "s.errors") == []

    import zarr

    g = zarr.open_group(str(root / "city.zarr"), mode="r")
    dtm = np.asarray(g["dtm"][:])
    # the chunks east of x0 + 125 m meet no file: no data (the DTM is filled up to there, flagged)
    assert np.isfinite(dtm[:, :95]).mean() > 0.99 and np.isnan(dtm[:, 125:]).all()
    canvas = driver.find_element(By.ID, "map")
    data_rgb, _ = screen_rgb(driver, canvas, *to_ll.transform(X0 + 50.5, Y0 + 49.5))  # centre of cell (50, 50)
    empty_rgb, _ = screen_rgb(driver, canvas, *to_ll.transform(X0 + 140, Y0 + 50))   # in the mosaic, no data
    _, (sx, sy) = screen_rgb(driver, canvas, *to_ll.transform(X0 + 75, Y0))            # the south edge
    below = (sy + canvas.size["height"]) / 2                                             # below it, on screen
    assert below - sy > 8
    outside_rgb = screen_pixel(canvas, sx, below)
    import matplotlib

    vmin, vmax = state(driver, "[s.vmin, s.vmax]")
    import httpx

    meta = httpx.get(f"{url}/tiles/{job.id}", headers={"Authorization": f"Bearer {READER}"}).json()
    served = {la["name"]: la for la in meta["layers"]}["dtm"]
    assert (vmin, vmax) == (served["vmin"], served["vmax"])  # the finished mosaic's range, not an early one
    assert np.nanpercentile(dtm, 1) < vmin < vmax < np.nanpercentile(dtm, 99.9)
    t = (float(dtm[50, 50]) - vmin) / (vmax - vmin)
    assert 0.0 < t < 1.0
    want = matplotlib.colormaps["viridis"](min(max(t, 0.0), 1.0), bytes=True)[:3]
    assert max(abs(int(a) - int(b)) for a, b in zip(data_rgb, want)) <= 3, (data_rgb, want)   # the cell's colour
    assert max(abs(a - b) for a, b in zip(data_rgb, BACKGROUND)) > 40, data_rgb
    assert max(abs(a - b) for a, b in zip(empty_rgb, BACKGROUND)) <= 3, empty_rgb
    assert max(abs(a - b) for a, b in zip(outside_rgb, BACKGROUND)) <= 3, outside_rgb
    # and the tiles the page loaded are the service's own: opaque over data, transparent without it
    requests = [json.loads(e["message"])["message"] for e in driver.get_log("performance")]
    urls = {m["params"]["request"]["url"] for m in requests if m["method"] == "Network.requestWillBeSent"}
    net = [u for u in urls if u.split(":", 1)[0] in ("http", "https", "ws", "wss")]  # not chrome:// data: blob:
    assert net and all(u.startswith(url + "/") for u in net), sorted(u for u in net if not u.startswith(url))
    assert any("/tiles/" + job.id + "/dtm/" in u for u in urls)

    # 4. a click shows the values at the clicked point
    lon, lat = to_ll.transform(X0 + 40.5, Y0 + 60.5)
    px, py = driver.execute_script("const p = window.pointmillViewer.map.project([arguments[0], arguments[1]]);"
                                   "return [p.x, p.y];", lon, lat)
    w, h = canvas.size["width"], canvas.size["height"]
    ActionChains(driver).move_to_element_with_offset(canvas, int(px - w / 2), int(py - h / 2)).click().perform()
    wait_until(lambda: state(driver, "s.point"), 90, what="the point query")
    p = state(driver, "s.point")
    to_m = Transformer.from_crs("EPSG:4326", "EPSG:25832", always_xy=True)
    x, y = to_m.transform(p["lon"], p["lat"])
    assert abs(x - (X0 + 40.5)) < 1.0 and abs(y - (Y0 + 60.5)) < 1.0  # where we clicked, within a pixel or two
    row, col = int((Y0 + 100 - y) // 1.0), int((x - X0) // 1.0)
    assert p["dtm"] == pytest.approx(float(dtm[row, col]))
    cell = driver.find_element(By.CSS_SELECTOR, "#point-info td[data-key='DTM']").text
    assert cell == f"{float(dtm[row, col]):.2f} m"
    popup = driver.find_element(By.CSS_SELECTOR, ".maplibregl-popup-content").text
    assert "DTM" in popup and cell in popup and "λp" in popup and "CHM" in popup

    # 5. the screenshot, as a test artefact (hillshade back on, as a user sees it)
    driver.find_element(By.ID, "hillshade").click()
    driver.execute_script("const o = document.getElementById('opacity'); o.value = 0.7;"
                          "o.dispatchEvent(new Event('input'));")
    wait_until(lambda: map_idle(driver), 180, 0.2, "the tiles")
    assert state(driver, "s.map.getStyle().layers.map((l) => l.id).join(',')") == \
        "background,hillshade,product,footprint"  # the colours over the hillshade
    time.sleep(0.5)
    shot = tmp_path / "viewer.png"
    driver.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000
    print(f"\nviewer screenshot: {shot}")

    # 6. the same finished job exported through the API: its morphology grid as a GeoPackage
    import sqlite3

    from pointmill.workers.mosaic import Mosaic

    ops = {"Authorization": f"Bearer {TOKEN}"}
    r = httpx.post(f"{url}/exports", json={"job": job.id, "kind": "morphology", "format": "gpkg"}, headers=ops)
    assert r.status_code == 202, r.text
    eid = r.json()["id"]
    e = wait_until(lambda: (lambda d: d if d["state"] in ("succeeded", "failed") else None)(
        httpx.get(f"{url}/exports/{eid}", headers=ops).json()), 120, 0.2, "the export")
    assert e["state"] == "succeeded", e
    gpkg = tmp_path / "morphology.gpkg"
    gpkg.write_bytes(httpx.get(f"{url}/exports/{eid}/file", headers=ops).content)
    m = Mosaic.open(str(root / "city.zarr"))
    lp = m.read("lambda_p").data
    with sqlite3.connect(gpkg) as db:
        rows = db.execute("SELECT row, col, lambda_p FROM morphology").fetchall()
    assert rows and all(lp[r, c] == pytest.approx(v) for r, c, v in rows if v is not None)
    assert {(r, c) for r, c, _ in rows} >= {tuple(rc) for rc in np.argwhere(np.isfinite(lp))}
