"""The service's settings: one pydantic ``BaseSettings`` with the ``POINTMILL_`` prefix.

Priority, highest first: keyword arguments, environment variables (``POINTMILL_PORT=9000``,
``POINTMILL_SCHEDULER=tcp://...``), the service config file (TOML, named by ``--config``
or ``POINTMILL_CONFIG``), the defaults below. The config file holds the same keys at its
top level, plus ``[[tokens]]`` and ``[[schedules]]`` tables::

    store = "/var/lib/pointmill/service.sqlite"   # or "postgresql://user@host/db"
    scheduler = "tcp://dask-scheduler:8786"
    port = 8000
    input_roots = ["/data/lidar"]        # catalogues, LiDAR files and grids are read only under these
    output_roots = ["/data/mosaics"]     # mosaics are written only under these

    [limits]
    max_area = 1e12                      # m²

    [[tokens]]
    name = "ci"
    hash = "sha256$3f1c...$9a0b..."
    scopes = ["read", "submit"]

    [[schedules]]
    name = "nightly"
    cron = "0 2 * * *"
    job = "jobs/city.toml"          # relative to the config file
    rescan = ["/data/lidar"]        # rescan the job's catalogue first
    incremental = true              # then process only the tiles that changed
    missed = "run_once"             # or "skip"
"""
from __future__ import annotations

import contextvars
import tomllib
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, InitSettingsSource, SettingsConfigDict

from .auth import TokenEntry, load_tokens_file
from .confine import Roots, default_root
from .schedules import ScheduleSpec
from .spec import Limits, SpecError, errors_of

_FILE_VALUES: contextvars.ContextVar[dict] = contextvars.ContextVar("pointmill_config_file_values", default={})


class ServiceLimits(Limits):
    """The service's limits: tighter defaults than the library's (:data:`service.spec.LIBRARY_LIMITS`).

    Enough for a national job (10^6 km², 4·10^12 cells: France at 0.4 m) on tiles a worker can hold.
    """

    max_area: float = Field(1e12, gt=0, description="largest area (m², of the job's bounding box)")
    max_cells: float = Field(4e12, gt=0, description="most raster cells per job (the mosaic's shape)")
    max_tile: float = Field(10_000.0, gt=0, description="largest tile (m)")
    min_cell: float = Field(0.05, gt=0, description="smallest cell (m)")
    max_cell: float = Field(1000.0, gt=0, description="largest cell (m)")
    max_tile_cells: int = Field(10_000, ge=1, description="most cells along a tile's side (tile / cell)")
    max_points_per_chunk: float = Field(2e8, gt=0, description=(
        "most points one chunk (tile + buffer) may read, estimated from the catalogue's point densities"))


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="POINTMILL_", extra="forbid")

    host: str = Field("127.0.0.1", description="address the HTTP API listens on")
    port: int = Field(8000, ge=0, le=65535, description="port of the HTTP API (0: any free port)")
    store: str = Field("pointmill-service.sqlite", description=(
        "job store: a SQLite path (or sqlite:///PATH), a PostgreSQL URL (postgresql://USER@HOST:PORT/DB), "
        "or :memory:"))
    scheduler: str | None = Field(None, description="Dask scheduler to join (tcp://HOST:PORT); default a LocalCluster")
    n_workers: int | None = Field(None, ge=1, description="LocalCluster worker processes (default: one per core)")
    max_in_flight: int | None = Field(None, ge=1, description="chunks in flight per job (default 2 per worker thread)")
    max_attempts: int = Field(3, ge=1, le=20, description="attempts per chunk before it is recorded as failed")
    retry_delay: float = Field(2.0, ge=0, description="backoff before the 2nd attempt (s); doubles each time")
    concurrent_jobs: int = Field(1, ge=1, le=16, description="jobs run at the same time")
    poll_interval: float = Field(1.0, gt=0, description="how often idle job runners look for queued jobs (s)")
    max_request_bytes: int = Field(1_000_000, ge=1024, description="largest accepted request body")
    auth: bool = Field(True, description="require bearer tokens (turn off only on a trusted loopback)")
    tokens_file: str | None = Field(None, description=(
        "JSON file of hashed tokens ('pointmill token NAME'), read again whenever it changes"))
    tokens: list[TokenEntry] = Field(default_factory=list, description="hashed tokens (config file)")
    schedules: list[ScheduleSpec] = Field(default_factory=list, description="cron schedules (config file)")
    misfire_grace: float = Field(60.0, ge=0, description="a run this late (s) is on time; later it was missed")
    log_level: str = Field("info", description="uvicorn log level")
    exports_dir: str | None = Field(None, description="folder of API exports (default: '<store>.exports' beside "
                                                      "the store; a temporary folder for an in-memory store)")
    tile_cache_mb: int = Field(128, ge=0, description="memory for cached map tiles (MiB)")
    input_roots: list[str] = Field(default_factory=lambda: [default_root()], description=(
        "folders (or URL prefixes) under which job catalogues, their LiDAR files and grid_dir must lie; "
        "default: the folder the service was started in"))
    output_roots: list[str] = Field(default_factory=lambda: [default_root()], description=(
        "folders (or URL prefixes) under which mosaics may be written; default: the folder the service was "
        "started in"))
    dashboard: bool = Field(False, description="serve the Dask dashboard of the service's own LocalCluster")
    dashboard_port: int = Field(8787, ge=0, le=65535, description="its port, on the service's host address")
    limits: ServiceLimits = Field(default_factory=ServiceLimits, description="largest job accepted")

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        return (init_settings, env_settings, InitSettingsSource(settings_cls, init_kwargs=_FILE_VALUES.get()))

    def roots(self) -> Roots:
        return Roots.of(self.input_roots, self.output_roots)

    def all_tokens(self) -> list[TokenEntry]:
        out = list(self.tokens)
        if self.tokens_file:
            out += load_tokens_file(self.tokens_file)
        return out


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The config file's values, with relative paths resolved against its folder."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise SpecError([("<config>", f"service config {p} does not exist")], str(p)) from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError([("<config>", str(exc))], str(p)) from None
    base = p.resolve().parent

    def rel(v: str) -> str:
        return v if ("://" in v or v == ":memory:" or Path(v).is_absolute()) else str(base / v)

    for key in ("store", "tokens_file", "exports_dir"):
        if isinstance(data.get(key), str):
            data[key] = rel(data[key])
    for key in ("input_roots", "output_roots"):
        if isinstance(data.get(key), list):
            data[key] = [rel(x) if isinstance(x, str) else x for x in data[key]]
    for s in data.get("schedules", []) or []:
        if isinstance(s, dict) and isinstance(s.get("job"), str):
            s["job"] = rel(s["job"])
        if isinstance(s, dict) and isinstance(s.get("rescan"), list):
            s["rescan"] = [rel(x) if isinstance(x, str) else x for x in s["rescan"]]
    return data


def load_settings(config_file: str | Path | None = None, **overrides) -> Settings:
    """Settings from ``overrides`` > environment > ``config_file`` (or ``$POINTMILL_CONFIG``) > defaults.

    Raises :class:`SpecError` naming every bad key.
    """
    import os

    config_file = config_file or os.environ.get("POINTMILL_CONFIG")
    values = read_config_file(config_file) if config_file else {}
    token = _FILE_VALUES.set(values)
    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        raise SpecError(errors_of(exc), str(config_file) if config_file else "settings") from None
    finally:
        _FILE_VALUES.reset(token)
