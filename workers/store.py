"""Where a mosaic lives: a local folder, or any fsspec URL (``s3://``, ``gs://``, ``memory://``...).

:func:`open_store` gives the one object every mosaic reader and writer goes through:

- :meth:`MosaicStore.zarr` — the Zarr store (``LocalStore`` for a path, ``FsspecStore`` for a URL);
- :meth:`MosaicStore.exists`, :meth:`MosaicStore.remove`;
- :meth:`MosaicStore.gdal` — the GDAL name of one array (``ZARR:"city.zarr":/dtm``, with
  ``/vsis3/`` etc. for object stores), so that the same mosaic opens in GDAL and QGIS.

Nothing else in pointmill builds Zarr stores from paths.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["MosaicStore", "open_store", "is_url"]

# fsspec protocol -> GDAL virtual file system prefix
_VSI = {"s3": "/vsis3/", "gs": "/vsigs/", "gcs": "/vsigs/", "az": "/vsiaz/", "abfs": "/vsiaz/",
        "http": "/vsicurl/http://", "https": "/vsicurl/https://", "memory": None, "file": ""}


def is_url(location) -> bool:
    return "://" in str(location)


@dataclass(frozen=True)
class MosaicStore:
    """The location of one mosaic (see the module docstring). Picklable: workers rebuild stores from it."""

    location: str
    storage_options: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    @property
    def is_local(self) -> bool:
        return not is_url(self.location) or self.location.startswith("file://")

    @property
    def path(self) -> Path:
        """The local folder (only for local stores)."""
        if not self.is_local:
            raise ValueError(f"{self.location} is not a local mosaic")
        return Path(self.location.removeprefix("file://"))

    def zarr(self, read_only: bool = False):
        """A Zarr store over the mosaic's root (it need not exist yet)."""
        from zarr.storage import FsspecStore, LocalStore

        if self.is_local:
            return LocalStore(str(self.path), read_only=read_only)
        return FsspecStore.from_url(self.location, storage_options=self.storage_options or None,
                                    read_only=read_only)

    def _fs(self):
        import fsspec

        fs, root = fsspec.core.url_to_fs(self.location, **(self.storage_options or {}))
        return fs, root

    def exists(self) -> bool:
        if self.is_local:
            return self.path.exists()
        fs, root = self._fs()
        return fs.exists(root)

    def remove(self) -> None:
        if self.is_local:
            if self.path.exists():
                shutil.rmtree(self.path)
            return
        fs, root = self._fs()
        if fs.exists(root):
            fs.rm(root, recursive=True)
        # fsspec file systems are shared per process and cache listings, Zarr's (asynchronous) one
        # apart from this one; s3fs forgets the removed prefix but not the listings below it, which
        # would then claim objects that are gone (a mosaic made again at the same URL would find its
        # old groups "existing")
        fs.invalidate_cache()
        self.zarr().fs.invalidate_cache()

    def gdal(self, array: str = "") -> str:
        """GDAL's name of ``array`` (a path inside the mosaic, e.g. ``"dtm"`` or ``"morphology/lambda_p"``)."""
        if self.is_local:
            root = str(self.path)
        else:
            scheme, rest = self.location.split("://", 1)
            prefix = _VSI.get(scheme)
            if prefix is None:
                raise ValueError(f"GDAL cannot read {scheme}:// mosaics")
            root = prefix + rest if not prefix.endswith("://") else prefix + rest
        name = f'ZARR:"{root}"'
        return f"{name}:/{array.strip('/')}" if array else name

    def __str__(self) -> str:
        return self.location


def open_store(location, storage_options: dict | None = None) -> MosaicStore:
    """The :class:`MosaicStore` of ``location`` (a path, a URL, or a MosaicStore)."""
    if isinstance(location, MosaicStore):
        return location
    loc = str(location)
    if not is_url(loc):
        loc = str(Path(loc))
    return MosaicStore(loc, dict(storage_options or {}))
