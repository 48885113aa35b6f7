"""The HTTP API (FastAPI). Routes are built by small factories over a :class:`Service` and
mounted by :func:`create_app`; each factory can be tested on a bare ``FastAPI()``.

Every error the service raises on purpose maps to an HTTP status in one table,
:data:`ERROR_STATUS`, and is answered as ``{"error": TYPE, "message": ..., "errors": [...]}``
where ``errors`` lists ``{"field", "message"}`` for an invalid spec (422).
"""
from __future__ import annotations

import json
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from pydantic import BaseModel
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException as StarletteHTTPException

from pointmill.catalog.errors import OptionError, PointmillError

from .auth import SCOPES, Principal
from .errors import (AuthError, ClusterError, JobNotFoundError, JobStateError, OutputBusyError, PayloadTooLargeError,
                     ScheduleError, ScopeError)
from .machine import ChunkState, JobState
from .export_api import ExportNotFoundError
from .spec import KNOWN_PRODUCTS, JobSpec, SpecError
from .tiles import TileError

API_VERSION = "1"

# The one place that decides HTTP status codes (first match wins).
ERROR_STATUS: list[tuple[type[BaseException], int]] = [
    (SpecError, 422),
    (OptionError, 422),
    (ScheduleError, 422),
    (AuthError, 401),
    (ScopeError, 403),
    (JobNotFoundError, 404),
    (TileError, 404),
    (ExportNotFoundError, 404),
    (OutputBusyError, 409),
    (JobStateError, 409),
    (PayloadTooLargeError, 413),
    (ClusterError, 503),
    (PointmillError, 400),
]


def status_for(exc: BaseException) -> int:
    for typ, code in ERROR_STATUS:
        if isinstance(exc, typ):
            return code
    return 500


def error_body(exc: BaseException) -> dict:
    body: dict[str, Any] = {"error": type(exc).__name__, "message": str(exc)}
    if isinstance(exc, SpecError):
        body["errors"] = [{"field": f, "message": m} for f, m in exc.errors]
    elif isinstance(exc, OptionError):
        body["errors"] = [{"field": exc.field, "message": exc.message}]
    return body


class ErrorItem(BaseModel):
    field: str
    message: str


class ErrorBody(BaseModel):
    """Every error the API answers: its type, a message, and for 422 every bad field."""

    error: str
    message: str
    errors: list[ErrorItem] | None = None


_DESCRIPTIONS = {
    400: "a request pointmill cannot carry out",
    401: "missing or invalid bearer token",
    403: "the token lacks the scope (or, to cancel, is neither the job's owner nor 'admin')",
    404: "no such job",
    409: "the job's state does not allow it, or another active job writes the same output",
    413: "request body over max_request_bytes",
    422: "invalid request: every bad field is named in 'errors'",
    503: "the service is not healthy, or the Dask cluster cannot be reached",
}


def error_responses(*codes: int) -> dict:
    """OpenAPI ``responses=`` for these error codes, all answered as :class:`ErrorBody`; 401 and
    413 are added to every route (auth and the body limit apply to all)."""
    return {c: {"model": ErrorBody, "description": _DESCRIPTIONS[c]} for c in sorted({*codes, 413})}


def _pointmill_error(request: Request, exc: PointmillError):
    code = status_for(exc)
    headers = {"WWW-Authenticate": "Bearer"} if code == 401 else None
    return JSONResponse(error_body(exc), status_code=code, headers=headers)


def _http_error(request: Request, exc: StarletteHTTPException):
    """Starlette's own errors (unknown path, method not allowed) in the API's error shape. A 405
    lists every method of the path in ``Allow`` (Starlette names only the first route's)."""
    headers = dict(exc.headers or {})
    if exc.status_code == 400 and "parsing the body" in str(exc.detail):
        # FastAPI could not decode a model-typed body (not UTF-8, not JSON): the same 422 as POST /jobs
        return _pointmill_error(request, SpecError([("<body>", "not UTF-8 JSON")], "request"))
    if exc.status_code == 405:
        import re

        methods = set()
        for template, ops in request.app.openapi().get("paths", {}).items():
            pattern = "^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)) + "$"
            if re.match(pattern, request.url.path):
                methods |= {m.upper() for m in ops}
        if methods:
            headers = {k: v for k, v in headers.items() if k.lower() != "allow"}
            headers["Allow"] = ", ".join(sorted(methods))
    name = {404: "NotFound", 405: "MethodNotAllowed"}.get(exc.status_code, "HTTPError")
    return JSONResponse({"error": name, "message": str(exc.detail)}, status_code=exc.status_code,
                        headers=headers or None)


def _validation_error(request: Request, exc: RequestValidationError):
    errors = [(".".join(str(p) for p in e["loc"]), e["msg"]) for e in exc.errors()]
    return _pointmill_error(request, SpecError(errors, "request"))


def _no_constant(name: str):
    raise ValueError(f"{name} is not valid JSON (numbers must be finite)")


def parse_json_body(raw: bytes):
    """A request body as JSON, or :class:`SpecError` naming ``<body>``: not UTF-8, not JSON, NaN or
    Infinity, or nested past the parser's recursion limit (the job spec then refuses anything
    nested more than :data:`service.spec.MAX_DEPTH` levels, without recursing)."""
    try:
        text = raw.decode("utf-8") if raw else "null"
    except UnicodeDecodeError as exc:
        raise SpecError([("<body>", f"not UTF-8 text: {exc.reason} at byte {exc.start}")], "request") from None
    try:
        return json.loads(text, parse_constant=_no_constant)
    except RecursionError:
        raise SpecError([("<body>", "JSON nested too deep")], "request") from None
    except ValueError as exc:  # JSONDecodeError is one
        raise SpecError([("<body>", f"not valid JSON: {exc}")], "request") from None


PRODUCTS = {
    "dsm": "digital surface model: the highest point per cell, small holes filled (float32, m)",
    "dtm": "digital terrain model: linear interpolation in a TIN of the ground points (float32, m)",
    "chm": "canopy height model: DSM - DTM, clamped at 0 (float32, m)",
    "morphology": "urban morphology layers (building footprints, heights, roughness...)",
}


# -- plumbing ----------------------------------------------------------------------------------
class BodyLimit:
    """Pure ASGI middleware: refuses bodies larger than ``limit`` bytes with 413, by their
    Content-Length and, for streamed bodies, as they arrive."""

    def __init__(self, app, limit: int):
        self.app = app
        self.limit = limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for name, value in scope.get("headers", []):
            if name == b"content-length" and value.isdigit() and int(value) > self.limit:
                return await self._refuse(send, int(value))
        seen = 0
        limit = self.limit

        async def counted():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise PayloadTooLargeError(f"request body over {limit} bytes")
            return msg

        return await self.app(scope, counted, send)

    async def _refuse(self, send, size):
        body = json.dumps(error_body(PayloadTooLargeError(
            f"request body of {size} bytes is over the limit of {self.limit}"))).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


_bearer = HTTPBearer(auto_error=False, description="a pointmill token (scopes: read, submit, admin)")


def scope_dependency(service, scope: str):
    def dep(creds: HTTPAuthorizationCredentials | None = Depends(_bearer), request: Request = None) -> Principal:
        if not service.settings.auth:
            return Principal("anonymous", frozenset(SCOPES))
        header = request.headers.get("authorization") if request is not None else None
        if creds is not None:
            header = f"Bearer {creds.credentials}"
        p = service.auth.authenticate(header)
        return service.auth.require(p, scope)

    return dep


def _inline_refs(schema: dict) -> dict:
    """A pydantic JSON schema with its ``$defs`` inlined, for the OpenAPI request body."""
    defs = schema.pop("$defs", {})

    def walk(node):
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                return walk(dict(defs[ref.split("/")[-1]]))
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


def job_view(service, job, *, detail: bool = True, max_errors: int = 50) -> dict:
    d = {
        "id": job.id, "name": job.name, "state": job.state.value, "output": job.output,
        "created_at": job.created_at, "started_at": job.started_at, "finished_at": job.finished_at,
        "owner": job.owner, "schedule": job.schedule, "runs": job.runs, "error": job.error,
        "cancel_requested": job.cancel_requested, "progress": job.progress,
    }
    if detail:
        led = service.store.ledger(job.id)
        d["chunks"] = led.counts()
        d["errors"] = [{"key": r.key, "error": r.error, "attempts": r.attempts, "worker": r.worker}
                       for r in led.chunks(ChunkState.FAILED, limit=max_errors)]
        d["spec"] = job.spec
    return d


# -- route factories -------------------------------------------------------------------------------
def jobs_router(service) -> APIRouter:
    r = APIRouter(tags=["jobs"])
    read = scope_dependency(service, "read")
    submit = scope_dependency(service, "submit")
    limit = service.settings.max_request_bytes

    try:
        body_schema = _inline_refs(JobSpec.model_json_schema())
    except Exception:  # noqa: BLE001 - the docs then show a free-form object
        body_schema = {"type": "object"}

    @r.post("/jobs", status_code=201, summary="Submit a job",
            openapi_extra={"requestBody": {"required": True,
                                           "content": {"application/json": {"schema": body_schema}}}},
            responses=error_responses(401, 403, 409, 422))
    async def submit_job(request: Request, who: Principal = Depends(submit)):
        raw = bytearray()
        async for chunk in request.stream():
            raw += chunk
            if len(raw) > limit:
                raise PayloadTooLargeError(f"request body over {limit} bytes")
        data = parse_json_body(bytes(raw))
        job = await run_in_threadpool(service.submit, data, owner=who.name)
        return job_view(service, job)

    @r.get("/jobs", summary="List jobs, newest first", responses=error_responses(401, 403, 422))
    def list_jobs(state: list[JobState] | None = Query(None), limit: int = Query(100, ge=1, le=10_000),
                  who: Principal = Depends(read)):
        jobs = service.store.list_jobs(state, limit=limit)
        return {"jobs": [job_view(service, j, detail=False) for j in jobs]}

    @r.get("/jobs/{job_id}", summary="A job: state, progress, chunks by state, points/s, time left, errors",
           responses=error_responses(401, 403, 404))
    def get_job(job_id: str, who: Principal = Depends(read)):
        return job_view(service, service.store.get_job(job_id))

    @r.post("/jobs/{job_id}/cancel", summary="Cancel a job (queued: at once; running: within seconds)",
            description="Only the job's owner (the token's name), or a token with the 'admin' scope.",
            responses=error_responses(401, 403, 404, 409))
    def cancel_job(job_id: str, who: Principal = Depends(submit)):
        return job_view(service, service.cancel(job_id, by=who))

    @r.get("/jobs/{job_id}/report", summary="The report of a finished job", responses=error_responses(401, 403, 404, 409))
    def get_report(job_id: str, who: Principal = Depends(read)):
        job = service.store.get_job(job_id)
        if job.report is None:
            raise JobStateError(f"job {job_id} is {job.state.value}; its report is written when it ends")
        return job.report

    @r.get("/jobs/{job_id}/chunks", summary="The job's chunk ledger", responses=error_responses(401, 403, 404, 422))
    def get_chunks(job_id: str, state: ChunkState | None = None, limit: int = Query(1000, ge=1, le=1_000_000),
                   who: Principal = Depends(read)):
        service.store.get_job(job_id)
        return {"chunks": [c.to_dict() for c in service.store.ledger(job_id).chunks(state, limit=limit)]}

    return r


def products_router(service) -> APIRouter:
    r = APIRouter(tags=["products"])
    read = scope_dependency(service, "read")

    @r.get("/products", summary="Products pointmill makes, and the mosaics this service has written",
           responses=error_responses(401, 403))
    def products(who: Principal = Depends(read)):
        mosaics = []
        for j in service.store.list_jobs([s for s in JobState if s.wrote_mosaic], limit=1000):
            spec = j.spec or {}
            mosaics.append({"job": j.id, "name": j.name, "state": j.state.value, "output": j.output,
                            "products": spec.get("products"), "crs": spec.get("crs"), "cell": spec.get("cell"),
                            "tile": spec.get("tile"), "finished_at": j.finished_at})
        return {"products": [{"name": k, "description": PRODUCTS.get(k, "")} for k in KNOWN_PRODUCTS],
                "mosaics": mosaics}

    @r.get("/schedules", summary="Configured schedules, their last and next runs", responses=error_responses(401, 403))
    def schedules(who: Principal = Depends(read)):
        return {"schedules": service.scheduler.status()}

    return r


def health_router(service) -> APIRouter:
    r = APIRouter(tags=["service"])

    @r.get("/health", summary="Liveness of the service, its job runners and its scheduler (no token needed)",
           description="200 with status 'ok', or 503 with status 'degraded' and the problems named (a dead "
                       "runner or scheduler thread). Lists each schedule's last and next run, and as warnings "
                       "the schedules whose last fire failed.",
           responses={503: {"description": _DESCRIPTIONS[503]}})
    def health():
        h = service.health()
        h["api"] = API_VERSION
        return JSONResponse(h, status_code=200 if h["status"] == "ok" else 503)

    return r


def exports_dir(settings) -> str | None:
    """Where API exports go: ``exports_dir``, else ``<store>.exports`` beside a file store, else
    None (a temporary folder, made at the first export)."""
    from pathlib import Path

    if settings.exports_dir:
        return settings.exports_dir
    store = settings.store.removeprefix("sqlite:///")
    if store == ":memory:" or "://" in store:
        return None
    return str(Path(store).with_suffix(".exports"))


def create_app(service, *, manage: bool = True) -> FastAPI:
    """The API over ``service``; with ``manage`` the app starts and stops the service with itself.

    Besides the API: the map viewer at ``/viewer/`` and the API docs at ``/docs``, both served
    from files inside the package (no CDN).
    """
    from .export_api import ExportRunner, exports_router
    from .viewer import Tiles, docs_router, mount_static, viewer_router

    runner = ExportRunner(service, exports_dir(service.settings))

    @asynccontextmanager
    async def lifespan(app):
        if manage:
            service.start()
        try:
            yield
        finally:
            await run_in_threadpool(runner.close)
            if manage:
                await run_in_threadpool(service.stop)

    app = FastAPI(title="pointmill", version=API_VERSION, lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Seam-free DSM, DTM, CHM and urban morphology mosaics from airborne LiDAR, on Dask. "
                              "Send 'Authorization: Bearer <token>'; scopes: read, submit, admin. "
                              "The map viewer is at /viewer/.")
    app.state.tiles = Tiles(service, cache_bytes=service.settings.tile_cache_mb << 20)
    app.state.exports = runner
    app.add_exception_handler(PointmillError, _pointmill_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.include_router(health_router(service))
    app.include_router(jobs_router(service))
    app.include_router(products_router(service))
    app.include_router(exports_router(service, runner))
    app.include_router(viewer_router(service, app.state.tiles))
    app.include_router(docs_router(app))
    mount_static(app)
    app.add_middleware(BodyLimit, limit=service.settings.max_request_bytes)
    return app
