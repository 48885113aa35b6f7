"""Exports through the API: ``POST /exports`` queues an export of a finished job's mosaic, a
worker thread of the service runs it (never the request's thread), and its files are
fetched from ``GET /exports/{id}/files/{name}``.

Each export lives in its own folder under the service's ``exports_dir``, with its record
(``export.json``) beside its files, so records and files outlive a restart; an export that
was queued or running when the service stopped is recorded as failed, with that reason.

The export itself is :func:`run_export`, the one place that calls the export library
(:func:`service.export.export`).
"""
from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pointmill.catalog.errors import OptionError, PointmillError


log = logging.getLogger(__name__)

KINDS = ("cog", "footprints", "morphology", "umep", "quicklook")
STATES = ("queued", "running", "succeeded", "failed")


class ExportNotFoundError(PointmillError, LookupError):
    def __init__(self, what: str):
        super().__init__(what)


class ExportRequest(BaseModel):
    """What to export from the mosaic of job ``job`` (the options of :data:`service.export.EXPORT_KINDS`)."""

    model_config = ConfigDict(extra="forbid")
    job: str = Field(..., description="id of a job that succeeded (or ended partial)")
    kind: Literal["cog", "footprints", "morphology", "umep", "quicklook"] = Field(
        "cog", description="cog: one layer as a Cloud-Optimized GeoTIFF; footprints: building footprints; "
                           "morphology: the morphology grid as polygons; umep: UMEP tables and their grid layer; "
                           "quicklook: a PNG")
    layer: str | None = Field(None, description="cog: any layer, base or morphology grid (default dtm)")
    level: int = Field(0, ge=0, description="cog, morphology: overview level (0 = full resolution)")
    bbox: list[float] | None = Field(None, min_length=4, max_length=4,
                                     description="cog: xmin, ymin, xmax, ymax in the mosaic CRS (default: all)")
    direction: float | None = Field(None, description="cog of a per-direction layer: one wind direction (degrees); "
                                                      "default: one band per direction")
    filled: Literal["mask", "nodata", "keep"] | None = Field(
        None, description="cog of the DTM: filled cells as a mask band (default), as nodata, or kept")
    format: Literal["gpkg", "fgb", "parquet"] = Field(
        "gpkg", description="footprints, morphology: GeoPackage, FlatGeobuf or GeoParquet; umep: its grid layer")
    min_area: float | None = Field(None, ge=0, description="footprints: smallest building kept (m², default 4)")
    simplify: float | None = Field(None, gt=0, description="footprints: outline simplification tolerance (m)")
    method: Literal["kanda", "macdonald"] = Field("kanda", description="umep: roughness method")
    max_size: int | None = Field(None, ge=64, le=10_000, description="quicklook: longest side (px)")
    title: str | None = Field(None, max_length=200, description="quicklook: title")
    stac: bool = Field(True, description="cog, footprints, morphology: a STAC item beside the file")


@dataclass
class ExportRecord:
    id: str
    job: str
    kind: str
    request: dict
    state: str = "queued"
    owner: str | None = None
    created_at: float = 0.0
    started_at: float | None = None
    finished_at: float | None = None
    files: list[dict] = field(default_factory=list)
    error: str | None = None

    def view(self) -> dict:
        d = asdict(self)
        d["files"] = [{**f, "href": f"/exports/{self.id}/files/{f['name']}"} for f in self.files]
        return d


# -- the export library, behind one function ------------------------------------------------------------
def library_call(mosaic, req: ExportRequest, out_dir: Path) -> tuple[str, Path, dict]:
    """(kind, output path, options) of :func:`service.export.export` for ``req``, checked against the
    mosaic (``mosaic``: a :class:`~workers.mosaic.Mosaic`): 422 naming the field for what cannot be done."""
    kind = req.kind
    if kind == "cog":
        layer = req.layer or "dtm"
        if layer not in mosaic.layers:
            raise OptionError("layer", f"the mosaic has no layer {layer!r} (it has: {', '.join(sorted(mosaic.layers))})")
        nlev = len(mosaic.levels(layer))
        if req.level >= nlev:
            raise OptionError("level", f"layer {layer!r} has levels 0..{nlev - 1}")
        opts: dict = {"layer": layer, "level": req.level, "stac": req.stac}
        if req.bbox is not None:
            x0, y0, x1, y1 = req.bbox
            if not (x1 > x0 and y1 > y0):
                raise OptionError("bbox", f"an empty box {req.bbox}: xmin < xmax and ymin < ymax")
            opts["bbox"] = list(req.bbox)
        if req.direction is not None:
            if len(mosaic.layers[layer].dims) != 3:
                raise OptionError("direction", f"layer {layer!r} has no wind directions")
            d = np.asarray(mosaic.directions, float)
            diff = np.abs((d - req.direction + 180.0) % 360.0 - 180.0)
            if diff.min() > 1e-6:
                raise OptionError("direction", f"no wind direction {req.direction:g}° (the mosaic has: "
                                               f"{', '.join(f'{v:g}' for v in d)})")
            opts["direction"] = int(np.argmin(diff))
        if req.filled is not None:
            opts["filled"] = req.filled
        name = layer + (f"_level{req.level}" if req.level else "") + (
            f"_{req.direction:g}deg" if req.direction is not None else "")
        return kind, out_dir / f"{name}.tif", opts
    if kind == "footprints":
        if "building_height" not in mosaic.layers:
            raise OptionError("kind", "the mosaic has no building_height layer: run the job with 'morphology'")
        opts = {"stac": req.stac}
        if req.min_area is not None:
            opts["min_area"] = req.min_area
        if req.simplify is not None:
            opts["simplify"] = req.simplify
        return kind, out_dir / f"footprints.{req.format}", opts
    if kind in ("morphology", "umep"):
        if "morphology" not in mosaic.grids:
            raise OptionError("kind", "the mosaic has no morphology grid: run the job with 'morphology'")
        if kind == "umep":
            return kind, out_dir / "umep", {"method": req.method, "grid": req.format}
        nlev = len(mosaic.grids["morphology"])
        if req.level >= nlev:
            raise OptionError("level", f"the morphology grid has levels 0..{nlev - 1}")
        return kind, out_dir / f"morphology.{req.format}", {"level": req.level, "stac": req.stac}
    if kind == "quicklook":
        opts = {k: v for k, v in (("max_size", req.max_size), ("title", req.title)) if v is not None}
        return kind, out_dir / "quicklook.png", opts
    raise OptionError("kind", f"unknown export {kind!r}")  # pragma: no cover - the model refuses it


def check_export(mosaic: str, req: ExportRequest) -> None:
    """Refuse, before queuing, what the export library would refuse (naming the field)."""
    from pointmill.workers.mosaic import Mosaic

    library_call(Mosaic.open(mosaic), req, Path("."))


def run_export(mosaic: str, req: ExportRequest, out_dir: Path) -> list[Path]:
    """Write the export into ``out_dir`` with :func:`service.export.export`; its files, the main one first."""
    from pointmill.workers.mosaic import Mosaic

    from .export import export

    out_dir.mkdir(parents=True, exist_ok=True)
    kind, out, opts = library_call(Mosaic.open(mosaic), req, out_dir)
    return [Path(p) for p in export(mosaic, kind, out, **opts)]


# -- the runner -----------------------------------------------------------------------------------------------
class ExportRunner:
    def __init__(self, service, root: str | Path | None, *, workers: int = 1, runner=None, checker=None):
        """``root``: the exports folder (None: a temporary folder, made at the first export)."""
        self.service = service
        self._root = Path(root) if root else None
        self.runner = runner or run_export
        self.checker = checker or check_export
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="pointmill-export")
        self._lock = threading.Lock()
        self._records: dict[str, ExportRecord] = {}
        self._load()

    @property
    def root(self) -> Path:
        if self._root is None:
            import tempfile

            self._root = Path(tempfile.mkdtemp(prefix="pointmill-exports-"))
        return self._root

    def _load(self) -> None:
        if self._root is None or not self._root.exists():
            return
        for p in sorted(self.root.glob("*/export.json")):
            try:
                rec = ExportRecord(**json.loads(p.read_text()))
            except Exception as exc:  # noqa: BLE001 - one bad record must not stop the service
                log.warning("ignoring export record %s: %s", p, exc)
                continue
            if rec.state in ("queued", "running"):
                rec.state, rec.error, rec.finished_at = "failed", "the service stopped before it finished", time.time()
                self._save(rec)
            self._records[rec.id] = rec

    def _save(self, rec: ExportRecord) -> None:
        d = self.root / rec.id
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / "export.json.tmp"
        tmp.write_text(json.dumps(asdict(rec), indent=2))
        tmp.replace(d / "export.json")

    def submit(self, req: ExportRequest, owner: str | None = None) -> ExportRecord:
        job = self.service.store.get_job(req.job)
        if not job.state.wrote_mosaic:
            from .errors import JobStateError

            raise JobStateError(f"job {job.id} is {job.state.value}: only a finished job's mosaic is exported")
        if not Path(job.output).exists():
            raise ExportNotFoundError(f"job {job.id}'s mosaic {job.output} is gone")
        self.checker(job.output, req)
        rec = ExportRecord(id=time.strftime("%Y%m%d-%H%M%S-", time.gmtime()) + uuid.uuid4().hex[:8], job=job.id,
                           kind=req.kind, request=req.model_dump(), owner=owner, created_at=time.time())
        with self._lock:
            self._records[rec.id] = rec
            self._save(rec)
        self._pool.submit(self._run, rec.id, job.output, req)
        return rec

    def _run(self, export_id: str, mosaic: str, req: ExportRequest) -> None:
        rec = self._records[export_id]
        rec.state, rec.started_at = "running", time.time()
        self._save(rec)
        files_dir = self.root / export_id / "files"
        try:
            paths = self.runner(mosaic, req, files_dir)
            rec.files = [{"name": str(Path(p).relative_to(files_dir)), "size": Path(p).stat().st_size}
                         for p in paths if Path(p).is_file()]
            rec.state = "succeeded"
        except Exception as exc:  # noqa: BLE001 - recorded, shown by GET /exports/{id}
            log.exception("export %s failed", export_id)
            rec.state, rec.error = "failed", f"{type(exc).__name__}: {exc}"
        rec.finished_at = time.time()
        self._save(rec)

    def get(self, export_id: str) -> ExportRecord:
        rec = self._records.get(export_id)
        if rec is None:
            raise ExportNotFoundError(f"no export {export_id!r}")
        return rec

    def list(self, limit: int = 100) -> list[ExportRecord]:
        return sorted(self._records.values(), key=lambda r: r.created_at, reverse=True)[:limit]

    def file(self, export_id: str, name: str | None = None) -> Path:
        rec = self.get(export_id)
        if rec.state != "succeeded":
            from .errors import JobStateError

            raise JobStateError(f"export {export_id} is {rec.state}" + (f": {rec.error}" if rec.error else ""))
        names = [f["name"] for f in rec.files]
        if name is None:
            name = names[0]
        if name not in names:  # only the files the export wrote: no path ever comes from the request
            raise ExportNotFoundError(f"export {export_id} has no file {name!r} (it has: {', '.join(names)})")
        return self.root / export_id / "files" / name

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=False)


def exports_router(service, runner: ExportRunner):
    from fastapi import APIRouter, Depends, Query
    from fastapi.responses import FileResponse

    from .api import error_responses, scope_dependency
    from .auth import Principal

    r = APIRouter(tags=["exports"])
    read = scope_dependency(service, "read")
    submit = scope_dependency(service, "submit")

    @r.post("/exports", status_code=202, summary="Export a finished job's mosaic (runs in the background)",
            responses=error_responses(401, 403, 404, 409, 422))
    def post_export(req: ExportRequest, who: Principal = Depends(submit)):
        return runner.submit(req, owner=who.name).view()

    @r.get("/exports", summary="Exports, newest first", responses=error_responses(401, 403, 422))
    def list_exports(limit: int = Query(100, ge=1, le=10_000), who: Principal = Depends(read)):
        return {"exports": [e.view() for e in runner.list(limit)]}

    @r.get("/exports/{export_id}", summary="An export: state, files, error", responses=error_responses(401, 403, 404))
    def get_export(export_id: str, who: Principal = Depends(read)):
        return runner.get(export_id).view()

    @r.get("/exports/{export_id}/file", summary="The export's main file", response_class=FileResponse,
           responses=error_responses(401, 403, 404, 409))
    def get_main_file(export_id: str, who: Principal = Depends(read)):
        p = runner.file(export_id)
        return FileResponse(p, filename=p.name)

    @r.get("/exports/{export_id}/files/{name:path}", summary="One file of the export", response_class=FileResponse,
           responses=error_responses(401, 403, 404, 409))
    def get_file(export_id: str, name: str, who: Principal = Depends(read)):
        p = runner.file(export_id, name)
        return FileResponse(p, filename=Path(name).name)

    return r
