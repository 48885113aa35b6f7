"""Map tile speed: cold (rendered from the mosaic's overviews) and cached tiles, per zoom.

Builds a synthetic mosaic (EPSG:25832, ``--size`` x ``--size`` cells of 1 m in 500-cell
tiles, smooth DTM/DSM with no-data holes, overviews), registers it as a finished job of an
in-memory service, and asks for ``--tiles`` random tiles over the mosaic at each zoom from
the one that shows it whole to the one where a cell is several pixels: first through
:class:`service.viewer.Tiles` (render + cache, what the route calls), then the same tiles
again (cache hits), then over HTTP (FastAPI TestClient, auth included).

    python bench/bench_tiles.py [--size 4000] [--tiles 40] [--layer dtm] [--out DIR]
"""
from __future__ import annotations

import argparse
import math
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

X0, Y0 = 500000.0, 5700000.0
CRS = "EPSG:25832"


def build(path: Path, size: int, tile: int = 500) -> None:
    from pointmill.catalog.grid import MosaicLayout, TileGrid
    from pointmill.workers.overviews import update_overviews
    from pointmill.workers.writer import MosaicWriter, create_mosaic, mosaic_arrays

    layout = MosaicLayout.covering(TileGrid(float(tile), 1.0), (X0, Y0, X0 + size, Y0 + size))
    arrays = mosaic_arrays(layout, ["dsm", "dtm", "chm"])
    mid = create_mosaic(path, layout, CRS, arrays, overwrite=True)
    w = MosaicWriter(path, layout, mid)
    rng = np.random.default_rng(0)
    for ti, tj in layout.tiles():
        u = (ti * tile + np.arange(tile) + 0.5)[None, :]
        v = (tj * tile + np.arange(tile)[::-1] + 0.5)[:, None]
        dtm = (200 + 30 * np.sin(u / 700.0) * np.cos(v / 900.0) + 0.002 * u).astype(np.float32)
        dtm = np.broadcast_to(dtm, (tile, tile)).copy()
        hole = rng.random((tile // 50, tile // 50)) < 0.1  # 10 % of 50 m blocks without data
        dtm[np.kron(hole, np.ones((50, 50), bool))] = np.nan
        chm = np.clip(rng.gamma(0.3, 6.0, (tile, tile)), 0, 40).astype(np.float32)
        chm[np.isnan(dtm)] = np.nan
        filled = np.where(np.isnan(dtm), 255, (rng.random((tile, tile)) < 0.05)).astype(np.uint8)
        w.write_tile(ti, tj, {"dtm": dtm, "dsm": dtm + chm, "chm": chm, "dtm_filled": filled})
    update_overviews(str(path))


def tiles_at(z: int, bounds_ll, n: int, rng: random.Random) -> list[tuple[int, int, int]]:
    w, s, e, nn = bounds_ll

    def xy(lon, lat):
        k = 2 ** z
        return (int((lon + 180) / 360 * k), int((1 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2 * k))

    x0, y1 = xy(w, s)
    x1, y0 = xy(e, nn)
    allt = [(z, x, y) for x in range(x0, x1 + 1) for y in range(y0, y1 + 1)]
    rng.shuffle(allt)
    return allt[:n]


def pct(a, q):
    return float(np.percentile(np.asarray(a) * 1000, q))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4000, help="mosaic side in 1 m cells (default 4000)")
    ap.add_argument("--tiles", type=int, default=40, help="random tiles per zoom (default 40)")
    ap.add_argument("--layer", default="dtm")
    ap.add_argument("--out", help="keep the mosaic in this folder")
    args = ap.parse_args(argv)

    from fastapi.testclient import TestClient

    from pointmill.service import tiles as T
    from pointmill.service.api import create_app
    from pointmill.service.auth import hash_token
    from pointmill.service.config import load_settings
    from pointmill.service.machine import JobState
    from pointmill.service.server import Service
    from pointmill.service.store import MemoryStore

    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-tiles-"))
    root.mkdir(parents=True, exist_ok=True)
    path = root / "bench.zarr"
    t0 = time.perf_counter()
    build(path, args.size)
    print(f"mosaic {args.size} x {args.size} cells (1 m, 500-cell chunks) with overviews: "
          f"{time.perf_counter() - t0:.1f} s -> {path}")

    token = "pm_bench_tiles_0123456789abcdefghijklmnopqrs"
    store = MemoryStore()
    svc = Service(load_settings(None, store=":memory:", tokens=[{"name": "b", "hash": hash_token(token),
                                                                 "scopes": ["read"]}]), store=store)
    job = store.create_job({"output": str(path)}, output=str(path), name="bench")
    store.claim(job.id)
    store.set_state(job.id, JobState.SUCCEEDED)
    app = create_app(svc, manage=False)
    tl = app.state.tiles

    t0 = time.perf_counter()
    meta = tl.layers(job.id)
    print(f"first open of the mosaic + default ranges of {len(meta['layers'])} layers: "
          f"{(time.perf_counter() - t0) * 1000:.0f} ms")
    src = tl.source(str(path))
    nlev = src.nlevels("base")
    lat = (meta["bounds"][1] + meta["bounds"][3]) / 2
    zmin = max(0, int(math.floor(math.log2(2 * T.MERC_HALF * math.cos(math.radians(lat)) / args.size))))
    zooms = list(range(zmin, meta["maxzoom"] + 1))
    rng = random.Random(1)
    print(f"levels: {nlev} (cells {', '.join(f'{g.res:g}' for g in src.levels['base'])} m); zooms {zooms[0]}..{zooms[-1]}")
    print()
    print(f"{'zoom':>4} {'level':>5} {'tiles':>5} {'cold median':>12} {'cold p95':>9} {'cached median':>14} "
          f"{'cached p95':>11} {'HTTP cold median':>17} {'HTTP p95':>9}")
    all_cold, all_hit, all_http = [], [], []
    for z in zooms:
        ts = tiles_at(z, meta["bounds"], args.tiles, rng)
        cold, hit = [], []
        levels = set()
        for (zz, x, y) in ts:
            s = time.perf_counter()
            _, _, was_hit = tl.tile(job.id, args.layer, zz, x, y)
            cold.append(time.perf_counter() - s)
            assert not was_hit
            mx, my = T.tile_coords(src.crs_wkt, zz, x, y)
            levels.add(T.choose_level(T.local_pixel_size(mx, my), src.grids["base"].res, nlev))
        for (zz, x, y) in ts:
            s = time.perf_counter()
            _, _, was_hit = tl.tile(job.id, args.layer, zz, x, y)
            hit.append(time.perf_counter() - s)
            assert was_hit
        # HTTP: a colour map the cache has not seen, so every request renders
        http = []
        with TestClient(app) as c:
            for (zz, x, y) in ts:
                s = time.perf_counter()
                r = c.get(f"/tiles/{job.id}/{args.layer}/{zz}/{x}/{y}.png?cmap=magma",
                          headers={"Authorization": f"Bearer {token}"})
                http.append(time.perf_counter() - s)
                assert r.status_code == 200 and r.headers["x-cache"] == "miss"
        all_cold += cold
        all_hit += hit
        all_http += http
        print(f"{z:>4} {','.join(map(str, sorted(levels))):>5} {len(ts):>5} {pct(cold, 50):>10.1f}ms "
              f"{pct(cold, 95):>7.1f}ms {pct(hit, 50):>12.3f}ms {pct(hit, 95):>9.3f}ms {pct(http, 50):>15.1f}ms "
              f"{pct(http, 95):>7.1f}ms")
    print()
    print(f"all zooms: cold median {pct(all_cold, 50):.1f} ms, p95 {pct(all_cold, 95):.1f} ms; cached median "
          f"{pct(all_hit, 50):.3f} ms, p95 {pct(all_hit, 95):.3f} ms; over HTTP (cold) median "
          f"{pct(all_http, 50):.1f} ms, p95 {pct(all_http, 95):.1f} ms; {len(all_cold)} tiles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
