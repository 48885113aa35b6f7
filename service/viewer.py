"""The web map viewer: its page and vendored JavaScript (served offline), the XYZ tile, layer and
point-query routes, and the offline API docs.

The page (``/viewer/``) and its static files need no token: they hold no data. Everything
they show comes from the API with the viewer's bearer token (scope ``read``). Tiles are
cached in memory per mosaic *version*: the state and progress of every job writing the
mosaic plus the mtime of its metadata, so a job that rewrites the mosaic, or a chunk that
lands while one runs, drops the mosaic's cached tiles.
"""
from __future__ import annotations

import hashlib
import math
import mimetypes
import threading
from functools import lru_cache
from importlib import resources
from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from pointmill.catalog.errors import OptionError

from . import tiles as T
from .auth import Principal
from .machine import JobState

MAPLIBRE = "maplibre-gl-6.22.0"
SWAGGER_UI = "swagger-ui-dist-5.36.0"
STATIC_DIR = Path(str(resources.files("pointmill.service") / "static"))

# layers the page lists first, in this order; the others follow alphabetically
LAYER_ORDER = ("dtm", "dsm", "chm", "dtm_filled", "building_height", "building_mask", "vegetation_mask", "lambda_p",
               "lambda_f", "lambda_f_mean", "zh_mean", "zh_max", "zh_std", "zd_kanda", "z0_kanda", "zd_macdonald",
               "z0_macdonald", "wall_area_index", "veg_fraction", "veg_height_mean", "z0_kanda_dir",
               "z0_macdonald_dir", "nodata_fraction")
POINT_LAYERS = ("dsm", "dtm", "chm", "lambda_p", "lambda_f_mean", "lambda_f")
VIEWER_CSP = ("default-src 'self'; img-src 'self' data: blob:; worker-src 'self' blob:; "
              "script-src 'self'; style-src 'self' 'unsafe-inline'; connect-src 'self'; object-src 'none'; "
              "frame-ancestors 'none'; base-uri 'none'")

mimetypes.add_type("text/javascript", ".mjs")


class Tiles:
    """The viewer's state over a service: opened mosaics, versions, colour ranges, the tile cache."""

    def __init__(self, service, *, cache_bytes: int = 128 << 20, version_ttl: float = 1.0):
        self.service = service
        self.cache = T.TileCache(cache_bytes)
        self.sources = T.SourceCache()
        self.version = T.TTLMemo(self._version, version_ttl)
        self._ranges: dict = {}
        self._lock = threading.Lock()

    # a mosaic and its version
    def output_of(self, job_id: str) -> tuple[object, str]:
        from .store import normalise_output

        job = self.service.store.get_job(job_id)
        return job, normalise_output(job.output)

    def _version(self, output: str) -> str:
        from .store import normalise_output

        parts = []
        for j in self.service.store.list_jobs(limit=200):
            if j.state is JobState.QUEUED or normalise_output(j.output) != output:
                continue
            p = j.progress or {}
            parts.append((j.id, j.state.value, p.get("done"), p.get("failed"), j.finished_at))
        key = repr((sorted(parts, key=repr), T._stamp(output)))
        return hashlib.sha1(key.encode()).hexdigest()[:16]

    def source(self, output: str) -> T.MosaicSource:
        return self.sources.get(output)

    def layer_range(self, output: str, version: str, src: T.MosaicSource, layer: str) -> tuple[float, float]:
        key = (output, version, layer)
        r = self._ranges.get(key)
        if r is None:
            r = T.layer_range(src, layer)
            with self._lock:
                if len(self._ranges) > 1024:
                    self._ranges.clear()
                self._ranges[key] = r
        return r

    def style(self, output, version, src, product: str, cmap, vmin, vmax, direction) -> T.Style | None:
        layer = product[: -len(T.HILLSHADE)] if product.endswith(T.HILLSHADE) else product
        lay = src.layer(layer)
        if product.endswith(T.HILLSHADE):
            return T.Style("Greys_r", 0.0, 1.0)
        dcmap, _, _ = T.default_style(lay)
        cmap = cmap or dcmap
        T.colormap_lut(cmap)  # OptionError naming cmap
        lo, hi = (vmin, vmax)
        if lo is None or hi is None:
            dlo, dhi = self.layer_range(output, version, src, layer)
            lo = dlo if lo is None else lo
            hi = dhi if hi is None else hi
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise OptionError("vmax", f"the colour range must have vmin < vmax (got {lo:g}, {hi:g})")
        if lay.per_direction and direction is None:
            raise OptionError("direction", f"layer {layer!r} has one band per wind direction: add "
                                           f"?direction=DEGREES (one of {', '.join(f'{v:g}' for v in src.directions)})")
        d = src.direction_index(direction) if lay.per_direction else None
        return T.Style(cmap, float(lo), float(hi), d)

    def tile(self, job_id: str, product: str, z: int, x: int, y: int, *, cmap=None, vmin=None, vmax=None,
             direction=None) -> tuple[bytes, str, bool]:
        """(PNG, version, cache hit) of one tile."""
        T.check_tile(z, x, y)
        _, output = self.output_of(job_id)
        version = self.version(output)
        self.cache.set_version(output, version)
        src = self.source(output)
        style = self.style(output, version, src, product, cmap, vmin, vmax, direction)
        key = (output, version, product, z, x, y, style.key() if style else None)
        png = self.cache.get(key)
        if png is not None:
            return png, version, True
        png = T.render_tile(src, product, z, x, y, style)
        self.cache.put(key, png)
        return png, version, False

    def layers(self, job_id: str) -> dict:
        """The job's map: its extent, zoom range and every layer with its default style."""
        from pyproj import CRS

        job, output = self.output_of(job_id)
        version = self.version(output)
        src = self.source(output)
        g = src.grids["base"]
        tr = T.transformer(src.crs_wkt, "EPSG:4326")
        w, s, e, n = tr.transform_bounds(*g.bounds, densify_pts=21)
        lat = max(min(abs(s), abs(n)), 0.0)
        maxzoom = int(min(T.MAX_ZOOM, math.ceil(math.log2(2 * T.MERC_HALF / T.TILE * math.cos(math.radians(lat))
                                                           / g.res)) + 2))
        names = sorted(src.layers, key=lambda k: (LAYER_ORDER.index(k) if k in LAYER_ORDER else len(LAYER_ORDER), k))
        out = []
        for name in names:
            lay = src.layers[name]
            cmap, _, _ = T.default_style(lay)
            lo, hi = self.layer_range(output, version, src, name)
            d = {"name": name, "grid": lay.grid, "long_name": lay.long_name, "units": lay.units,
                 "cell": src.grids[lay.grid].res, "levels": src.nlevels(lay.grid),
                 "directions": [float(v) for v in src.directions] if lay.per_direction else None,
                 "hillshade": lay.grid == "base" and lay.flags is None and name in ("dsm", "dtm"),
                 "tiles": f"/tiles/{job.id}/{name}/{{z}}/{{x}}/{{y}}.png"}
            if lay.flags is not None:
                colours = T.FLAG_COLOURS.get(name, T._DEFAULT_FLAG_COLOURS)
                d["kind"] = "flags"
                d["flags"] = [{"value": v, "label": lab, "color": "#%02x%02x%02x" % colours.get(v, (0, 0, 0, 0))[:3]}
                              for v, lab in lay.flags.items()]
            else:
                d.update(kind="continuous", cmap=cmap, vmin=lo, vmax=hi)
            out.append(d)
        try:
            crs_name = f"EPSG:{src.epsg}" if src.epsg else CRS.from_user_input(src.crs_wkt).name
        except Exception:  # noqa: BLE001
            crs_name = "?"
        return {"job": job.id, "name": job.name, "state": job.state.value, "output": output, "crs": crs_name,
                "version": version, "bounds": [w, s, e, n], "center": [(w + e) / 2, (s + n) / 2],
                "minzoom": 0, "maxzoom": maxzoom, "layers": out,
                "colormaps": {c: T.colormap_stops(c) for c in T.COLORMAPS}}

    def point(self, job_id: str, *, lon=None, lat=None, x=None, y=None) -> dict:
        job, output = self.output_of(job_id)
        src = self.source(output)
        if x is None or y is None:
            if lon is None or lat is None:
                raise OptionError("lon", "give lon and lat (degrees), or x and y in the mosaic CRS")
            x, y = T.transformer("EPSG:4326", src.crs_wkt).transform(lon, lat)
        elif lon is None or lat is None:
            lon, lat = T.transformer(src.crs_wkt, "EPSG:4326").transform(x, y)
        pv = T.point_values(src, float(x), float(y))
        d = {"job": job.id, "lon": lon, "lat": lat, "x": float(x), "y": float(y),
             "crs": f"EPSG:{src.epsg}" if src.epsg else src.crs_wkt, "inside": bool(pv["cells"])}
        for k in POINT_LAYERS:
            if k in pv["values"]:
                d[k] = pv["values"][k]
        d["values"] = pv["values"]
        d["cells"] = pv["cells"]
        return d


def viewer_router(service, tiles: Tiles) -> APIRouter:
    from .api import error_responses, scope_dependency

    r = APIRouter()
    read = scope_dependency(service, "read")

    @r.get("/", include_in_schema=False)
    def root():
        return RedirectResponse("/viewer/")

    @r.get("/viewer", include_in_schema=False)
    def viewer_noslash():
        return RedirectResponse("/viewer/")

    @r.get("/viewer/", include_in_schema=False)
    def viewer_page():
        html = (STATIC_DIR / "viewer" / "index.html").read_text()
        return HTMLResponse(html, headers={"Content-Security-Policy": VIEWER_CSP, "Cache-Control": "no-cache",
                                           "Referrer-Policy": "no-referrer"})

    @r.get("/tiles/{job_id}", tags=["map"], summary="The job's map layers: extent, zoom range, default styles",
           responses=error_responses(401, 403, 404, 409))
    def get_layers(job_id: str, who: Principal = Depends(read)):
        return tiles.layers(job_id)

    @r.get("/tiles/{job_id}/{product}/{z}/{x}/{y}.png", tags=["map"], response_class=Response,
           summary="An XYZ tile (256 px, Web Mercator) of a layer, or of '<dsm|dtm>_hillshade'",
           responses={200: {"content": {"image/png": {}}}, **error_responses(401, 403, 404, 409, 422)})
    def get_tile(job_id: str, product: str, z: int, x: int, y: int,
                 cmap: str | None = Query(None, description="a matplotlib colour map (default: the layer's)"),
                 vmin: float | None = Query(None), vmax: float | None = Query(None),
                 direction: float | None = Query(None, description="wind direction (degrees) of per-direction layers"),
                 v: str | None = Query(None, description="the mosaic version the page last saw (cache key only)"),
                 who: Principal = Depends(read)):
        png, version, hit = tiles.tile(job_id, product, z, x, y, cmap=cmap, vmin=vmin, vmax=vmax,
                                       direction=direction)
        cc = "private, max-age=3600" if v == version else "private, no-cache"
        return Response(png, media_type="image/png",
                        headers={"Cache-Control": cc, "X-Mosaic-Version": version, "X-Cache": "hit" if hit else "miss"})

    @r.get("/point/{job_id}", tags=["map"], summary="Every layer's value at a point (DSM, DTM, CHM, λp, λf...)",
           responses=error_responses(401, 403, 404, 409, 422))
    def get_point(job_id: str, lon: float | None = Query(None, ge=-180, le=180),
                  lat: float | None = Query(None, ge=-90, le=90),
                  x: float | None = Query(None, description="x in the mosaic CRS (instead of lon/lat)"),
                  y: float | None = Query(None), who: Principal = Depends(read)):
        return tiles.point(job_id, lon=lon, lat=lat, x=x, y=y)

    return r


def mount_static(app: FastAPI) -> None:
    from fastapi.staticfiles import StaticFiles

    app.mount("/static", StaticFiles(directory=str(STATIC_DIR)), name="static")


def docs_router(app: FastAPI) -> APIRouter:
    """Swagger UI from the vendored swagger-ui-dist (FastAPI's default loads it from a CDN)."""
    from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html

    r = APIRouter()
    base = f"/static/vendor/{SWAGGER_UI}"

    @r.get("/docs", include_in_schema=False)
    def docs(request: Request):
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title} - API",
                                   swagger_js_url=f"{base}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{base}/swagger-ui.css",
                                   swagger_favicon_url=f"{base}/favicon-32x32.png",
                                   oauth2_redirect_url="/docs/oauth2-redirect",
                                   swagger_ui_parameters={"validatorUrl": None, "persistAuthorization": True})

    @r.get("/docs/oauth2-redirect", include_in_schema=False)
    def oauth2_redirect():
        return get_swagger_ui_oauth2_redirect_html()

    return r


@lru_cache(maxsize=1)
def vendored_files() -> list[str]:
    """Paths (relative to the static folder) of every vendored file, for the packaging test."""
    return sorted(str(p.relative_to(STATIC_DIR)) for p in (STATIC_DIR / "vendor").rglob("*") if p.is_file())
