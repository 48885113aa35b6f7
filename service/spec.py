"""The job spec: one validated model shared by job files (TOML), the HTTP API and the client.

A bad spec is refused as a whole, before any work starts, with every bad field named.
"""
from __future__ import annotations

import difflib
import functools
import math
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pointmill.catalog.errors import OptionError, PointmillError

BASE_PRODUCTS = ("dsm", "dtm", "chm")
KNOWN_PRODUCTS = BASE_PRODUCTS + ("morphology",)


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


class GroundSpec(BaseModel):
    """``[ground]``: ``method``, optional ``preset``, and any parameter of that method inline."""

    model_config = ConfigDict(extra="allow")
    method: str = "smrf"
    preset: str | None = None

    @model_validator(mode="after")
    def _check(self):
        self.params()  # raises OptionError (a ValueError) naming the parameter
        return self

    def overrides(self) -> dict[str, Any]:
        return dict(self.model_extra or {})

    def params(self):
        from pointmill.workers.ground import resolve

        return resolve(self.method, self.preset, self.overrides())


class DsmSpec(_Strict):
    """``[dsm]``: the highest point per cell; holes up to ``fill_holes`` cells wide are filled."""

    fill_holes: int = Field(3, ge=0, le=50, description="widest hole (in cells) filled from its neighbours")


class DtmSpec(_Strict):
    """``[dtm]``: linear interpolation in a Delaunay TIN of the ground points.

    A cell is interpolated inside a triangle whose circumscribed circle (which holds no
    ground point) is at most ``max_gap`` across; other cells within ``max_fill`` of a ground
    point (within ``max_gap``, for cells that hold returns) take the nearest one's height
    and are flagged in ``dtm_filled``; the rest are NaN. Both rules are local, so the DTM
    is the same in every tiling.
    """

    max_gap: float = Field(50.0, gt=0, le=1000, description=(
        "widest gap in the ground (m) the TIN interpolates across: only triangles whose circumcircle is at "
        "most this wide are used (so the DTM at a cell depends only on the ground within max_gap of it)"))
    max_edge: float | None = Field(None, gt=0, description="also drop triangles with an edge longer than this (m)")
    max_fill: float = Field(10.0, ge=0, le=1000, description=(
        "other cells within this distance (m) of a ground point take the nearest one's height (flagged in "
        "dtm_filled; cells that hold returns, such as a wide roof, within max_gap); further out the DTM is NaN"))
    fill: Literal["nearest", "none"] = Field(
        "nearest", description="cells outside the kept triangles: nearest ground value within max_fill, or left NaN")
    thin: float = Field(1.0, ge=0, le=1, description=(
        "keep at most one ground point per square of thin × cell (the one nearest its centre) in the TIN; "
        "0 keeps every ground point"))

    @field_validator("thin")
    @classmethod
    def _thin(cls, v):
        if v > 0 and abs(1 / v - round(1 / v)) > 1e-9:
            raise ValueError("thin must be 0 or 1/k for a whole k (1, 0.5, 0.25...), so squares tile the cell")
        return v

    def reach(self, cell: float) -> float:
        """How far (m) a DTM cell depends on the ground points."""
        from pointmill.workers.raster import dtm_reach

        return dtm_reach(self.max_gap, self.max_fill, cell, self.thin)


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
    products: list[str] = Field(default_factory=lambda: list(BASE_PRODUCTS))
    mode: Literal["full", "resume", "incremental", "replace"] = Field("full", description=(
        "full: write a new mosaic (refused when the output exists); resume: finish the mosaic, skipping tiles it "
        "holds as done from the same inputs and options; incremental: recompute the tiles changed since a scan; "
        "replace: delete the existing mosaic and write it anew"))
    changed_since: int | None = Field(None, description="scan id for mode = incremental")
    ground: GroundSpec = Field(default_factory=GroundSpec)
    noise: dict[str, Any] = Field(default_factory=dict)
    dsm: DsmSpec = Field(default_factory=DsmSpec)
    dtm: DtmSpec = Field(default_factory=DtmSpec)
    morphology: dict[str, Any] = Field(default_factory=dict)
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
        bad = [p for p in v if p not in KNOWN_PRODUCTS]
        if bad:
            hints = [f"did you mean {m!r} for {p!r}?" for p in bad for m in difflib.get_close_matches(str(p), KNOWN_PRODUCTS, 1)]
            raise ValueError(f"unknown product(s) {bad}; known: {list(KNOWN_PRODUCTS)}"
                             + (f" ({' '.join(hints)})" if hints else ""))
        if not v:
            raise ValueError("no products requested")
        return list(dict.fromkeys(v))

    @field_validator("noise")
    @classmethod
    def _noise(cls, v):
        from pointmill.workers.noise import NoiseParams

        try:
            NoiseParams(**v)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(map(str, err["loc"]))
            raise OptionError(f"noise.{loc}" if loc else "noise", err["msg"].removeprefix("Value error, ")) from None
        return v

    @field_validator("morphology")
    @classmethod
    def _morphology(cls, v):
        from pointmill.workers.morphology import MorphologyParams

        try:
            MorphologyParams(**v)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(map(str, err["loc"]))
            raise OptionError(f"morphology.{loc}" if loc else "morphology", err["msg"].removeprefix("Value error, ")) from None
        return v

    @model_validator(mode="after")
    def _grid(self):
        problem = grid_problem(self.tile, self.cell)
        if problem:
            raise OptionError("tile", problem)
        if "morphology" in self.products:
            self.morphology_params().check_grid(self.tile, self.cell)  # OptionError names morphology.cell
        return self

    # -- derived values -------------------------------------------------------------
    def noise_params(self):
        from pointmill.workers.noise import NoiseParams

        return NoiseParams(**self.noise)

    def morphology_params(self):
        from pointmill.workers.morphology import MorphologyParams

        return MorphologyParams(**self.morphology)

    def stage_reaches(self) -> dict[str, float]:
        """How far (m, in x and in y) each stage's result depends on its input points.

        The stages chain: the ground filter reads the noise verdicts, the DTM the ground
        classes, the morphology stage the DTM; so the chunk must hold the noise stage's
        reach beyond the ground filter's, and so on.
        """
        from pointmill.workers.raster import dsm_reach

        want_dtm = bool({"dtm", "chm", "morphology"} & set(self.products))
        out = {
            "noise": self.noise_params().neighbourhood(),
            "ground": self.ground.params().neighbourhood(),
            "dsm": dsm_reach(self.dsm.fill_holes, self.cell),
            "dtm": self.dtm.reach(self.cell) if want_dtm else 0.0,
        }
        if "morphology" in self.products:
            out["morphology"] = self.morphology_params().neighbourhood(self.cell) + 3 * self.cell
        return out

    def required_buffer(self) -> float:
        """The smallest buffer with which every chunk equals a single run (whole cells)."""
        r = self.stage_reaches()
        morph = r.get("morphology", 0.0)
        need = r["noise"] + max(r["dsm"], r["ground"] + r["dtm"] if r["dtm"] else 0.0) + morph
        return math.ceil(need / self.cell - 1e-9) * self.cell

    def derived_buffer(self) -> float:
        """The default buffer: what the stages need."""
        return self.required_buffer()

    def effective_buffer(self) -> float:
        b = self.derived_buffer() if self.buffer is None else self.buffer
        return math.ceil(b / self.cell - 1e-9) * self.cell

    @model_validator(mode="after")
    def _buffer(self):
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


def _field_names(section: str, data: dict) -> list[str]:
    """The option names valid at ``section`` ('' for the top level of a job spec)."""
    models = {"": JobSpec, "dsm": DsmSpec, "dtm": DtmSpec, "helmert": HelmertSpec}
    if section in models:
        return list(models[section].model_fields)
    try:
        if section == "noise":
            from pointmill.workers.noise import NoiseParams

            return list(NoiseParams.model_fields)
        if section == "morphology":
            from pointmill.workers.morphology import MorphologyParams

            return list(MorphologyParams.model_fields)
        if section == "ground":
            from pointmill.workers.ground.registry import METHODS, _load_builtin

            _load_builtin()
            g = data.get("ground") if isinstance(data.get("ground"), dict) else {}
            m = METHODS.get(g.get("method", "smrf"))
            return ["method", "preset"] + (list(m.params.model_fields) if m is not None else [])
    except Exception:  # noqa: BLE001 - no suggestion rather than an error about the suggestion
        return []
    return []


def did_you_mean(word: str, choices) -> str:
    """`` (did you mean 'products'?)`` for a near miss, else ''."""
    m = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=0.6)
    return f"; did you mean {m[0]!r}?" if m else ""


def _explain(field: str, msg: str, data: dict) -> tuple[str, str]:
    parts = field.split(".")
    if msg.startswith("Extra inputs are not permitted"):
        section = parts[0] if len(parts) > 1 else ""
        if section == "helmert":
            parts = [parts[0], parts[-1]]
        names = _field_names(section, data)
        hint = did_you_mean(parts[-1], names)
        known = "" if hint or not names else f"; known: {', '.join(names)}"
        return field, f"unknown option {parts[-1]!r}{hint}{known}"
    if field == "ground.method" and msg.startswith("unknown ground method"):
        g = data.get("ground") if isinstance(data.get("ground"), dict) else {}
        return field, msg + did_you_mean(g.get("method", ""), ["smrf", "pmf", "csf", "ptin", "existing"])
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
