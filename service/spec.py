"""The job spec: one validated model shared by job files (TOML), the HTTP API and the client.

A bad spec is refused as a whole, before any work starts, with every bad field named.
"""
from __future__ import annotations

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
    """``[dtm]``: linear interpolation in a Delaunay TIN of the ground points."""

    max_edge: float | None = Field(None, gt=0, description="drop triangles with an edge longer than this (m)")
    fill: Literal["nearest", "none"] = Field(
        "nearest", description="cells outside the TIN: nearest ground value, or left NaN")
    thin: float = Field(1.0, ge=0, le=1, description=(
        "keep at most one ground point per square of thin × cell (the one nearest its centre) in the TIN; "
        "0 keeps every ground point"))

    @field_validator("thin")
    @classmethod
    def _thin(cls, v):
        if v > 0 and abs(1 / v - round(1 / v)) > 1e-9:
            raise ValueError("thin must be 0 or 1/k for a whole k (1, 0.5, 0.25...), so squares tile the cell")
        return v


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
            raise ValueError(f"unknown CRS {v!r}: {exc}") from None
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
    buffer: float | None = Field(None, ge=0, description="chunk buffer in metres; default derived from the stages")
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
        from pyproj import CRS
        from pyproj.exceptions import CRSError as PyprojCRSError

        try:
            crs = CRS.from_user_input(v)
        except PyprojCRSError as exc:
            raise ValueError(f"unknown CRS {v!r}: {exc}") from None
        horiz = crs.sub_crs_list[0] if crs.is_compound else crs
        if not horiz.is_projected:
            raise ValueError(f"mosaic CRS {v!r} is not projected; pointmill grids are in metres")
        unit = horiz.axis_info[0].unit_name
        if unit not in ("metre", "meter"):
            raise ValueError(f"mosaic CRS {v!r} has units {unit!r}; a metre-based CRS is required")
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
            raise ValueError(f"unknown product(s) {bad}; known: {list(KNOWN_PRODUCTS)}")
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
            raise ValueError(f"{'.'.join(map(str, err['loc']))}: {err['msg']}") from None
        return v

    @field_validator("morphology")
    @classmethod
    def _morphology(cls, v):
        from pointmill.workers.morphology import MorphologyParams

        try:
            MorphologyParams(**v)
        except ValidationError as exc:
            err = exc.errors()[0]
            raise ValueError(f"{'.'.join(map(str, err['loc']))}: {err['msg']}") from None
        return v

    @model_validator(mode="after")
    def _grid(self):
        n = self.tile / self.cell
        if not (math.isfinite(n) and n >= 1 - 1e-9) or abs(n - round(n)) > 1e-9 * max(1.0, n):
            raise ValueError(f"tile ({self.tile} m) must be a whole multiple of cell ({self.cell} m)")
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

    def derived_buffer(self) -> float:
        """The buffer the stages need: the widest neighbourhood any of them uses, plus margin."""
        needs = [
            self.ground.params().neighbourhood(),
            self.noise_params().neighbourhood(),
            (self.dsm.fill_holes + 2) * self.cell,
            self.dtm.max_edge or 0.0,
            10.0,
        ]
        if "morphology" in self.products:
            needs.append(self.morphology_params().neighbourhood(self.cell))
        b = max(needs)
        return math.ceil(b / self.cell) * self.cell

    def effective_buffer(self) -> float:
        b = self.derived_buffer() if self.buffer is None else self.buffer
        return math.ceil(b / self.cell - 1e-9) * self.cell

    @classmethod
    def from_toml(cls, path: str | Path) -> "JobSpec":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise SpecError([("<file>", f"job file {path} does not exist")], str(path)) from None
        except tomllib.TOMLDecodeError as exc:
            raise SpecError([("<toml>", str(exc))], str(path)) from None
        base = path.parent
        for key in ("catalog", "output"):
            if isinstance(data.get(key), str) and not Path(data[key]).is_absolute() and "://" not in data[key]:
                data[key] = str((base / data[key]).resolve())
        return cls.parse(data, source=str(path))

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
            raise SpecError(errors_of(exc), source) from None
        except RecursionError:
            raise SpecError([("<spec>", "nested too deep")], source) from None
        except ArithmeticError as exc:  # a validator's arithmetic on an extreme (tiny) number
            raise SpecError([("<spec>", f"a number is out of range: {exc}")], source) from None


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
