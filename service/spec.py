"""The job spec: one validated model shared by job files (TOML), the HTTP API and the client.

A bad spec is refused as a whole, before any work starts, with every bad field named.
"""
from __future__ import annotations

import difflib
import functools
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator, model_validator

from pointmill.catalog.errors import OptionError, PointmillError

BASE_PRODUCTS = ("dsm", "dtm", "chm")
KNOWN_PRODUCTS = BASE_PRODUCTS + ("morphology",)  # the builtin stages that store layers
SHORTHAND = ("noise", "ground", "dsm", "dtm", "morphology")  # [table] = that stage's options


class SpecError(PointmillError, ValueError):
    """An invalid job spec. ``errors`` lists (field, message) pairs, every one of them."""

    def __init__(self, errors: list[tuple[str, str]], source: str | None = None):
        self.errors = errors
        self.source = source
        where = f"{source}: " if source else ""
        lines = "\n".join(f"  {f}: {m}" for f, m in errors)
        super().__init__(f"{where}invalid job spec ({len(errors)} error{'s' * (len(errors) != 1)}):\n{lines}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class HelmertSpec(_Strict):
    """``[[helmert]]``: a user 7-parameter Helmert from the files in ``source`` to the mosaic CRS.

    Translations in metres, rotations in arc-seconds, scale in ppm; the rotation
    convention must be stated (EPSG 9606 position vector, or 9607 coordinate frame).
    """

    source: str = Field(..., description="CRS of the files this applies to, e.g. EPSG:4326")
    tx: float = 0.0
    ty: float = 0.0
    tz: float = 0.0
    rx: float = 0.0
    ry: float = 0.0
    rz: float = 0.0
    s: float = 0.0
    convention: Literal["position_vector", "coordinate_frame"]

    @field_validator("source")
    @classmethod
    def _src(cls, v):
        from pyproj import CRS
        from pyproj.exceptions import CRSError as PyprojCRSError

        try:
            CRS.from_user_input(v)
        except PyprojCRSError as exc:
            raise ValueError(unknown_crs(v, exc)) from None
        return v

    def params(self) -> dict:
        return self.model_dump(exclude={"source"})


def _stage_item(v):
    from pointmill.workers.stages import make_stage

    return make_stage(v)


StageItem = Annotated[Any, BeforeValidator(_stage_item)]


def shorthand_stages(products, tables: dict) -> list:
    """The stages ``products`` need, in pipeline order, with the options of ``tables`` (``{type: Stage}``):
    noise (unless disabled), the ground filter when a DTM is needed, the DSM and the DTM when a product
    needs them, then the CHM, morphology and any other product stage (with its defaults)."""
    from pointmill.workers.stages import make_stage

    want = set(products)
    need_dsm = bool({"dsm", "chm", "morphology"} & want)
    need_dtm = bool({"dtm", "chm", "morphology"} & want)

    def get(t):
        return tables.get(t) or make_stage({"type": t})

    out = [get("noise")]
    if need_dtm:
        out.append(get("ground"))
    if need_dsm:
        out.append(get("dsm"))
    if need_dtm:
        out.append(get("dtm"))
    if "chm" in want:
        out.append(get("chm"))
    if "morphology" in want:
        out.append(get("morphology"))
    out.extend(make_stage({"type": p}) for p in products if p not in KNOWN_PRODUCTS)
    return out


MAX_DEPTH = 32  # nesting of a job spec (tables, lists); a real one is 4 deep
MAX_MAGNITUDE = 1e15  # no option or coordinate means a larger number (metres, counts, degrees)


def bad_values(data, max_depth: int = MAX_DEPTH) -> list[tuple[str, str]]:
    """Non-finite or absurdly large numbers, text with NUL, and nesting deeper than ``max_depth``,
    anywhere in ``data``.

    Iterative, so that a hostile document cannot exhaust the stack; each is (field, message).
    """
    out: list[tuple[str, str]] = []
    stack = [("", data, 0)]
    while stack and len(out) < 20:
        path, v, depth = stack.pop()
        if isinstance(v, str) and "\x00" in v:
            out.append((path or "<spec>", "text with a NUL character"))
        elif isinstance(v, float) and not math.isfinite(v):
            out.append((path or "<spec>", f"{v} is not a finite number"))
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) > MAX_MAGNITUDE:
            shown = (f"{v:.6g}" if isinstance(v, float) else str(v) if abs(v) < 10**24
                     else f"an integer of about {int(v.bit_length() * 0.30103)} digits")
            out.append((path or "<spec>", f"{shown} is out of range (|x| ≤ {MAX_MAGNITUDE:g})"))
        elif isinstance(v, (dict, list, tuple)):
            if depth >= max_depth:
                out.append((path or "<spec>", f"nested more than {max_depth} levels deep"))
                continue
            items = v.items() if isinstance(v, dict) else enumerate(v)
            for k, x in items:
                k = str(k).replace("\x00", "\\0")
                stack.append((f"{path}.{k}" if path else k, x, depth + 1))
    return out


class Limits(BaseModel):
    """The largest job accepted, checked before any work starts; each refusal names its field.

    The library's defaults (:data:`LIBRARY_LIMITS`) are generous: they only stop jobs that
    cannot run at all. The service has its own, tighter, in its config (``[limits]``).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    max_area: float = Field(1e13, gt=0, description="largest area (m², of the job's bounding box)")
    max_cells: float = Field(1e14, gt=0, description="most raster cells per job (the mosaic's shape)")
    max_tile: float = Field(100_000.0, gt=0, description="largest tile (m)")
    min_cell: float = Field(0.01, gt=0, description="smallest cell (m)")
    max_cell: float = Field(10_000.0, gt=0, description="largest cell (m)")
    max_tile_cells: int = Field(32_768, ge=1, description="most cells along a tile's side (tile / cell)")
    max_points_per_chunk: float = Field(2e9, gt=0, description=(
        "most points one chunk (tile + buffer) may read, estimated from the catalogue's point densities"))

    def check_grid(self, tile: float, cell: float) -> list[tuple[str, str]]:
        errors = []
        if tile > self.max_tile:
            errors.append(("tile", f"tile {tile:g} m is over the limit of {self.max_tile:g} m"))
        if cell < self.min_cell:
            errors.append(("cell", f"cell {cell:g} m is under the limit of {self.min_cell:g} m"))
        if cell > self.max_cell:
            errors.append(("cell", f"cell {cell:g} m is over the limit of {self.max_cell:g} m"))
        if tile / cell > self.max_tile_cells:
            errors.append(("tile", f"a tile of {tile:g} m holds {tile / cell:,.0f} cells of {cell:g} m along its side; "
                                   f"the limit is {self.max_tile_cells:,} (use smaller tiles)"))
        return errors

    def check_extent(self, bounds, tile: float, cell: float, field: str = "area") -> list[tuple[str, str]]:
        """The job's bounding box ``bounds`` (mosaic CRS) against ``max_area`` and ``max_cells``
        (cells counted over the whole tiles the mosaic will hold)."""
        x0, y0, x1, y1 = (float(v) for v in bounds)
        errors = []
        area = (x1 - x0) * (y1 - y0)
        if area > self.max_area:
            errors.append((field, f"the area covers {area / 1e6:,.0f} km², over the limit of "
                                  f"{self.max_area / 1e6:,.0f} km²"))
        nx = (math.ceil(x1 / tile) - math.floor(x0 / tile)) * tile / cell
        ny = (math.ceil(y1 / tile) - math.floor(y0 / tile)) * tile / cell
        if nx * ny > self.max_cells:
            errors.append((field if area > self.max_area or field != "area" else "cell",
                           f"the mosaic would hold {nx * ny:.3g} cells of {cell:g} m, over the limit of "
                           f"{self.max_cells:.3g}"))
        return errors

    def check_points(self, points: float, where: str) -> list[tuple[str, str]]:
        if points > self.max_points_per_chunk:
            return [("tile", f"about {points:,.0f} points fall in one chunk ({where}), over the limit of "
                             f"{self.max_points_per_chunk:,.0f} per chunk; use smaller tiles")]
        return []


LIBRARY_LIMITS = Limits()


class JobSpec(_Strict):
    """One processing job: catalogue + area + grid + products + stage options → Zarr mosaic."""

    name: str | None = None
    catalog: str = Field(..., description="path of the catalogue (SQLite)")
    output: str = Field(..., description="path of the Zarr mosaic to write")
    zarr_format: Literal[2, 3] = Field(2, description=(
        "Zarr format of a new mosaic: 2 opens in GDAL >= 3.4 (QGIS) and xarray; 3 needs GDAL >= 3.11"))
    crs: str = Field(..., description="mosaic CRS, e.g. EPSG:2154; must be projected, in metres")
    area: list[float] | dict | None = Field(
        None, description="[xmin, ymin, xmax, ymax] in the mosaic CRS, or a GeoJSON Polygon; default: the catalogue's extent")
    tile: float = Field(500.0, gt=0, description="tile (and Zarr chunk) size in metres")
    cell: float = Field(1.0, gt=0, description="raster cell size in metres")
    buffer: float | None = Field(None, ge=0, description="chunk buffer in metres; default: what the stages need")
    allow_seams: bool = Field(False, description=(
        "accept a buffer smaller than the stages need (faster; chunks may then differ from a single run "
        "near their edges)"))
    products: list[str] | None = Field(None, description=(
        "the stages whose layers the mosaic stores (dsm, dtm, chm, morphology); default: dsm, dtm, chm, or with "
        "[[stages]] every stage that has layers"))
    stages: list[StageItem] | None = Field(None, description=(
        "the stages in order, PDAL-style: [[stages]] type = 'ground' method = 'smrf' ...; default: the stages "
        "the products need, with the options of the [noise], [ground], [dsm], [dtm] and [morphology] tables"))
    mode: Literal["full", "resume", "incremental", "replace"] = Field("full", description=(
        "full: write a new mosaic (refused when the output exists); resume: finish the mosaic, skipping tiles it "
        "holds as done from the same inputs and options; incremental: recompute the tiles changed since a scan; "
        "replace: delete the existing mosaic and write it anew"))
    changed_since: int | None = Field(None, description="scan id for mode = incremental")
    # shorthand: a table of one stage's options (normalised into ``stages``, which is what is stored)
    ground: Any = Field(None, exclude=True, description="[ground]: the ground stage's method, preset, parameters")
    noise: Any = Field(None, exclude=True, description="[noise]: the noise stage's options")
    dsm: Any = Field(None, exclude=True, description="[dsm]: the DSM stage's options")
    dtm: Any = Field(None, exclude=True, description="[dtm]: the DTM stage's options")
    morphology: Any = Field(None, exclude=True, description="[morphology]: the morphology stage's options")
    chunk_points: int = Field(5_000_000, ge=10_000, le=2_000_000_000, description=(
        "a chunk expected to read more points than this is processed in sub-windows of its tile, one after "
        "the other, so that a worker's memory stays bounded (the tile is still written once, and the same)"))
    grid_dir: str | None = Field(None, description="folder of PROJ grids (geoids) to use")
    helmert: list[HelmertSpec] = Field(default_factory=list,
                                       description="user Helmert transformations, per source CRS")

    def helmert_for(self, src_wkt: str) -> dict | None:
        """The user Helmert that applies to files in ``src_wkt``, if any."""
        from pyproj import CRS

        if not self.helmert:
            return None
        src = CRS.from_user_input(src_wkt)
        for h in self.helmert:
            if CRS.from_user_input(h.source) == src:
                return h.params()
        return None

    @model_validator(mode="before")
    @classmethod
    def _finite(cls, data):
        # NaN and Infinity are valid TOML (and Python's JSON); no job option means them
        bad = bad_values(data)
        if bad:
            raise ValueError("; ".join(f"{f}: {m}" for f, m in bad))
        return data

    def check_limits(self, limits: Limits | None = None) -> None:
        """Refuse (SpecError naming the fields) a job over ``limits`` (default :data:`LIBRARY_LIMITS`)
        as far as the spec alone tells; the catalogue's extent and densities are checked at planning."""
        limits = limits or LIBRARY_LIMITS
        errors = limits.check_grid(self.tile, self.cell)
        if isinstance(self.area, list):
            errors += limits.check_extent(self.area, self.tile, self.cell)
        elif isinstance(self.area, dict) and not isinstance(self.area.get("crs"), str):
            from shapely.geometry import shape

            try:
                errors += limits.check_extent(shape(self.area).bounds, self.tile, self.cell)
            except Exception as exc:  # noqa: BLE001 - shapely's errors for a malformed polygon
                errors.append(("area", f"not a valid GeoJSON geometry: {exc}"))
        if errors:
            raise SpecError(errors)

    @field_validator("crs")
    @classmethod
    def _crs(cls, v):
        problem = mosaic_crs_problem(v)
        if problem:
            raise ValueError(problem)
        return v

    @field_validator("area")
    @classmethod
    def _area(cls, v):
        if v is None:
            return v
        if isinstance(v, list):
            if len(v) != 4:
                raise ValueError("a bounding box is [xmin, ymin, xmax, ymax]")
            if not (v[2] > v[0] and v[3] > v[1]):
                raise ValueError(f"empty bounding box {v}")
            return [float(a) for a in v]
        if v.get("type") not in ("Polygon", "MultiPolygon"):
            raise ValueError("area must be a bounding box or a GeoJSON Polygon/MultiPolygon")
        from shapely.geometry import shape

        try:
            geom = shape(v)
        except Exception as exc:  # noqa: BLE001 - shapely says what is wrong with the coordinates
            raise ValueError(f"not a valid GeoJSON {v.get('type')}: {exc}") from None
        if geom.is_empty or not geom.area > 0:
            raise ValueError(f"the {v.get('type')} encloses no area")
        if "crs" in v and not isinstance(v["crs"], str):
            raise ValueError("area.crs names a CRS, e.g. 'EPSG:4326'")
        return v

    @field_validator("products")
    @classmethod
    def _products(cls, v):
        if v is None:
            return v
        from pointmill.workers.stages.registry import product_types

        known = product_types()
        bad = [p for p in v if p not in known]
        if bad:
            hints = [f"did you mean {m!r} for {p!r}?" for p in bad for m in difflib.get_close_matches(str(p), known, 1)]
            raise ValueError(f"unknown product(s) {bad}; known: {known}" + (f" ({' '.join(hints)})" if hints else ""))
        if not v:
            raise ValueError("no products requested")
        return list(dict.fromkeys(v))

    @field_validator("ground", "dsm", "dtm")
    @classmethod
    def _table(cls, v, info):
        """A shorthand table: that stage, validated (errors name ``ground.slope``, ``dtm.thin``)."""
        if v is None:
            return v
        if not isinstance(v, dict):
            raise ValueError(f"[{info.field_name}] is a table of the {info.field_name} stage's options")
        from pointmill.workers.stages import make_stage

        return make_stage({**v, "type": info.field_name})

    @field_validator("noise", "morphology")
    @classmethod
    def _table_one_error(cls, v, info):
        """As :meth:`_table`, reporting its first bad option under the table's name (``noise``)."""
        if v is None:
            return v
        if not isinstance(v, dict):
            raise ValueError(f"[{info.field_name}] is a table of the {info.field_name} stage's options")
        from pointmill.workers.stages import make_stage

        try:
            return make_stage({**v, "type": info.field_name})
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(map(str, err["loc"]))
            raise OptionError(f"{info.field_name}.{loc}" if loc else info.field_name,
                              err["msg"].removeprefix("Value error, ")) from None

    @model_validator(mode="after")
    def _normalise(self):
        """Both spellings of the stages, as one list: ``stages`` given, or made from ``products`` and the tables."""
        from pointmill.workers.stages import order_problems, stage_class

        tables = {t: getattr(self, t) for t in SHORTHAND if getattr(self, t) is not None}
        if self.stages is not None:
            if tables:
                t = next(iter(tables))
                raise OptionError(t, f"[{t}] is shorthand for a stage: with [[stages]], give its options in its "
                                     f"[[stages]] entry (type = '{t}')")
            stages = list(self.stages)
            problems = order_problems(stages)
            if problems:
                raise OptionError("stages", "; ".join(problems))
            types = [s.type for s in stages]
            storing = [t for t in types if stage_class(t).stores_layers()]
            if self.products is None:
                if not storing:
                    raise OptionError("stages", f"none of the stages {types} writes a layer")
                products = storing
            else:
                bad = [p for p in self.products if p not in types]
                if bad:
                    raise OptionError("products", f"{bad} {'is' if len(bad) == 1 else 'are'} not among the stages "
                                                  f"{types}")
                products = list(self.products)
        else:
            products = list(self.products) if self.products is not None else list(BASE_PRODUCTS)
            stages = shorthand_stages(products, tables)
            problems = order_problems(stages)
            if problems:
                raise OptionError("products", "; ".join(problems))
        stages = [s for s in stages if getattr(s, "enabled", True)]  # a disabled stage is no stage
        self.stages = stages
        self.products = [s.type for s in stages if s.type in products]  # in stage order
        for t in SHORTHAND:
            setattr(self, t, self.stage(t))
        return self

    @model_validator(mode="after")
    def _grid(self):
        problem = grid_problem(self.tile, self.cell)
        if problem:
            raise OptionError("tile", problem)
        for stage in self.stages:
            stage.check_grid(self.tile, self.cell)  # OptionError names the option (morphology.cell)
        return self

    # -- derived values -------------------------------------------------------------
    def stage(self, type_: str):
        """This job's stage of ``type_`` (a :class:`workers.stages.Stage`), or None."""
        return next((s for s in self.stages or () if s.type == type_), None)

    def noise_params(self):
        """The noise stage (disabled when the job has none)."""
        from pointmill.workers.stages import make_stage

        return self.stage("noise") or make_stage({"type": "noise", "enabled": False})

    def morphology_params(self):
        """The morphology stage (its defaults when the job has none)."""
        from pointmill.workers.stages import make_stage

        return self.stage("morphology") or make_stage({"type": "morphology"})

    def stage_reaches(self) -> dict[str, float]:
        """How far (m, in x and in y) each stage's result depends on its input (``neighbourhood()``).

        The stages chain (:mod:`workers.stages.plan`): the ground filter reads the noise
        verdicts, the DTM the ground classes, the morphology stage the DTM; so the chunk must
        hold the noise stage's reach beyond the ground filter's, and so on.
        """
        return {s.type: s.neighbourhood(self.cell) for s in self.stages}

    def required_buffer(self) -> float:
        """The smallest buffer with which every chunk equals a single run (whole cells)."""
        from pointmill.workers.stages import required_buffer

        return required_buffer(self.stages, self.cell)

    def derived_buffer(self) -> float:
        """The default buffer: what the stages need."""
        return self.required_buffer()

    def effective_buffer(self) -> float:
        b = self.derived_buffer() if self.buffer is None else self.buffer
        return math.ceil(b / self.cell - 1e-9) * self.cell

    @model_validator(mode="after")
    def _buffer(self):
        if self.buffer is not None:  # what a stage cannot run without, seams accepted or not
            hard = {s.type: s.min_buffer(self.cell) for s in self.stages}
            worst = max(hard, key=hard.get, default=None)
            if worst is not None and self.effective_buffer() < hard[worst] - 1e-9:
                raise OptionError("buffer", f"{self.buffer:g} m is less than the {hard[worst]:g} m the {worst} stage "
                                            f"cannot run without, even with allow_seams; give at least "
                                            f"buffer = {hard[worst]:g}")
        if self.buffer is not None and not self.allow_seams:
            need = self.required_buffer()
            if self.effective_buffer() < need - 1e-9:
                r = self.stage_reaches()
                parts = ", ".join(f"{k} {v:g} m" for k, v in r.items() if v)
                raise OptionError("buffer", f"{self.buffer:g} m is less than the {need:g} m the stages need "
                                            f"({parts}, chained); give at least buffer = {need:g}, leave it out, "
                                            f"or set allow_seams = true")
        return self

    @classmethod
    def from_toml(cls, path: str | Path) -> "JobSpec":
        return cls.parse(read_job_file(path), source=str(path))

    @classmethod
    def parse(cls, data: dict, source: str | None = None) -> "JobSpec":
        if not isinstance(data, dict):
            raise SpecError([("<spec>", f"a job spec is a table of options (an object), not {type(data).__name__}")],
                            source)
        bad = bad_values(data)
        if bad:
            raise SpecError(bad, source)
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise SpecError(all_errors(exc, data), source) from None
        except RecursionError:
            raise SpecError([("<spec>", "nested too deep")], source) from None
        except ArithmeticError as exc:  # a validator's arithmetic on an extreme (tiny) number
            raise SpecError([("<spec>", f"a number is out of range: {exc}")], source) from None


def stages_of(data: dict) -> tuple[list, list[str]]:
    """The normalised stages and products of a spec's table (either spelling; e.g. a mosaic's stored
    ``pointmill:spec``); raises :class:`SpecError` when they are not valid."""
    keys = {k: data[k] for k in ("stages", "products", *SHORTHAND) if data.get(k) is not None}
    grid = {k: data[k] for k in ("tile", "cell") if k in data}
    spec = JobSpec.parse({"catalog": "-", "output": "-", "crs": "EPSG:3857", **grid, **keys})
    return list(spec.stages), list(spec.products)


def read_job_file(path: str | Path) -> dict:
    """A job file's table, with ``catalog`` and ``output`` resolved against the file's folder."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SpecError([("<file>", f"job file {path} does not exist")], str(path)) from None
    except IsADirectoryError:
        raise SpecError([("<file>", f"{path} is a folder, not a job file (TOML)")], str(path)) from None
    except UnicodeDecodeError:
        raise SpecError([("<file>", f"{path} is not a text file; a job file is TOML")], str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError([("<toml>", str(exc))], str(path)) from None
    base = path.parent
    for key in ("catalog", "output"):
        if isinstance(data.get(key), str) and not Path(data[key]).is_absolute() and "://" not in data[key]:
            data[key] = str((base / data[key]).resolve())
    return data


def errors_of(exc: ValidationError) -> list[tuple[str, str]]:
    out = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<spec>"
        msg = err["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        ctx = err.get("ctx", {}).get("error")
        if isinstance(ctx, OptionError):
            loc, msg = ctx.field, ctx.message
        out.append((loc, msg))
    return out


@functools.lru_cache(maxsize=512)
def mosaic_crs_problem(text: str) -> str | None:
    """Why ``text`` cannot be a mosaic CRS (unknown, not projected, not in metres), or None. Cached:
    PROJ takes milliseconds to look a CRS up, tens of them to say it does not know one."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError as PyprojCRSError

    try:
        crs = CRS.from_user_input(text)
    except PyprojCRSError as exc:
        return unknown_crs(text, exc)
    horiz = crs.sub_crs_list[0] if crs.is_compound else crs
    if not horiz.is_projected:
        return f"mosaic CRS {text!r} is not projected; pointmill grids are in metres"
    unit = horiz.axis_info[0].unit_name
    if unit not in ("metre", "meter"):
        return f"mosaic CRS {text!r} has units {unit!r}; a metre-based CRS is required"
    return None


# -- every error in one round, named so that a user can act on it ------------------------------
def unknown_crs(text, exc=None) -> str:
    """``unknown CRS 'EPSG:99999' (PROJ: crs not found)``: what PROJ said, without its internals."""
    why = str(exc or "").strip()
    if "proj_create:" in why:
        why = why.rsplit("proj_create:", 1)[1].strip(" )")
        why = why.split(":")[0].strip() or why
    why = why.splitlines()[0][:120] if why else ""
    return f"unknown CRS {str(text)[:120]!r}" + (f" (PROJ: {why})" if why else "") + "; e.g. EPSG:2154"


def grid_problem(tile, cell) -> str | None:
    """Why ``tile`` and ``cell`` (metres) do not make a grid, or None."""
    n = tile / cell
    if not (math.isfinite(n) and n >= 1 - 1e-9) or abs(n - round(n)) > 1e-9 * max(1.0, n):
        return f"tile ({tile:g} m) must be a whole multiple of cell ({cell:g} m)"
    return None


def _number(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0 else None


def cross_field_errors(data: dict, known: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """Checks between fields that pydantic skips once any field is invalid (the model validator runs
    only on a valid model): reported in the same round as the field errors."""
    fields = {f.split(".")[0] for f, _ in known}
    out = []
    tile = _number(data.get("tile", 500.0))
    cell = _number(data.get("cell", 1.0))
    if tile is not None and cell is not None and not fields & {"tile", "cell"}:
        problem = grid_problem(tile, cell)
        if problem:
            out.append(("tile", problem))
    return out


def _field_names(section: str, data: dict, entry: dict | None = None) -> list[str]:
    """The option names valid at ``section`` ('' for the top level of a job spec; a stage's table,
    or ``stages`` with ``entry`` the [[stages]] entry)."""
    models = {"": JobSpec, "helmert": HelmertSpec}
    if section in models:
        return list(models[section].model_fields)
    try:
        from pointmill.workers.stages import stage_class, stage_types

        if section == "stages":
            kind = (entry or {}).get("type")
            if kind not in stage_types():
                return []
            options = entry
        elif section in SHORTHAND:
            kind = section
            options = data.get(section) if isinstance(data.get(section), dict) else {}
        else:
            return []
        if kind == "ground":
            from pointmill.workers.ground.registry import METHODS, _load_builtin

            _load_builtin()
            m = METHODS.get(options.get("method", "smrf"))
            return ["method", "preset"] + (list(m.params.model_fields) if m is not None else [])
        return [f for f in stage_class(kind).model_fields if f != "type"] + (["type"] if section == "stages" else [])
    except Exception:  # noqa: BLE001 - no suggestion rather than an error about the suggestion
        return []


def did_you_mean(word: str, choices) -> str:
    """`` (did you mean 'products'?)`` for a near miss, else ''."""
    m = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=0.6)
    return f"; did you mean {m[0]!r}?" if m else ""


def _explain(field: str, msg: str, data: dict) -> tuple[str, str]:
    parts = field.split(".")
    if msg.startswith("Extra inputs are not permitted"):
        section = parts[0] if len(parts) > 1 else ""
        entry = None
        if section == "helmert":
            parts = [parts[0], parts[-1]]
        if section == "stages" and len(parts) > 2 and parts[1].isdigit() and isinstance(data.get("stages"), list):
            i = int(parts[1])
            entry = data["stages"][i] if i < len(data["stages"]) and isinstance(data["stages"][i], dict) else None
        names = _field_names(section, data, entry)
        hint = did_you_mean(parts[-1], names)
        known = "" if hint or not names else f"; known: {', '.join(names)}"
        return field, f"unknown option {parts[-1]!r}{hint}{known}"
    if field == "ground.method" and msg.startswith("unknown ground method"):
        g = data.get("ground") if isinstance(data.get("ground"), dict) else {}
        return field, msg + did_you_mean(g.get("method", ""), ["smrf", "pmf", "csf", "ptin", "existing", "auto"])
    return field, msg


def all_errors(exc: ValidationError, data: dict) -> list[tuple[str, str]]:
    """Every error of ``data`` in one round: pydantic's, the cross-field checks it skipped, each
    explained (an unknown option with the near miss it probably meant)."""
    errors = errors_of(exc)
    if isinstance(data, dict):
        errors += cross_field_errors(data, errors)
        errors = [_explain(f, m, data) for f, m in errors]
    return errors


def with_flags(err: SpecError, flags: dict[str, str], source: str | None = None) -> SpecError:
    """``err`` with its fields named as command-line flags (``cell`` -> ``--cell``)."""
    out = []
    for f, m in err.errors:
        head, _, rest = f.partition(".")
        out.append((flags.get(f, flags.get(head, f) + (f".{rest}" if rest and head in flags else "")), m))
    return SpecError(out, source if source is not None else err.source)


# the [dsm] and [dtm] tables' models are the stages themselves
from pointmill.workers.stages.dsm import DsmStage as DsmSpec  # noqa: E402, F401
from pointmill.workers.stages.dtm import DtmStage as DtmSpec  # noqa: E402, F401
