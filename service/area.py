"""A job's area, parsed in one place: a box in the mosaic CRS, or a GeoJSON polygon in any CRS.

Submission (``server.check_against_catalog``) and planning (``job.prepare_job``) both read
``spec.area`` through :func:`job_area`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .spec import SpecError


@dataclass(frozen=True)
class JobArea:
    """``spec.area`` as geometry: ``bbox`` in ``crs``; ``geometry`` is None for a plain box."""

    bbox: tuple[float, float, float, float]
    crs: str
    geometry: Any = None  # shapely geometry in ``crs``

    def in_crs(self, crs: str) -> "JobArea":
        """The same area in ``crs`` (a polygon's vertices transformed; a box stays a box)."""
        if _same(self.crs, crs):
            return JobArea(self.bbox, crs, self.geometry)
        tr = _transformer(self.crs, crs, self)
        if self.geometry is None:
            return JobArea(_finite(tr.transform_bounds(*self.bbox, densify_pts=21), self), crs)
        import numpy as np
        import shapely

        geom = shapely.transform(self.geometry, lambda c: np.column_stack(tr.transform(c[:, 0], c[:, 1])))
        return JobArea(_finite(geom.bounds, self), crs, geom)

    def lonlat_bounds(self) -> tuple[float, float, float, float]:
        """(west, south, east, north) in degrees, edges densified: what the catalogue's R*Tree is queried with."""
        tr = _transformer(self.crs, "EPSG:4326", self)
        return _finite(tr.transform_bounds(*self.bbox, densify_pts=21), self)

    def tiles(self, grid) -> set[tuple[int, int]] | None:
        """The tiles of ``grid`` (a :class:`~pointmill.catalog.grid.TileGrid` in this area's CRS) the polygon
        meets; None for a plain box (every tile of the covering layout)."""
        if self.geometry is None:
            return None
        from shapely.geometry import box

        from pointmill.catalog.grid import MosaicLayout

        layout = MosaicLayout.covering(grid, self.bbox)
        return {(ti, tj) for ti, tj in layout.tiles() if box(*grid.tile_bounds(ti, tj)).intersects(self.geometry)}

    def describe(self) -> str:
        return f"{[round(v, 6) for v in self.bbox]} ({self.crs})"


def job_area(spec) -> JobArea | None:
    """The area of ``spec`` (a :class:`~pointmill.service.spec.JobSpec`), or None for the catalogue's extent.

    A list is ``[xmin, ymin, xmax, ymax]`` in the mosaic CRS; a GeoJSON Polygon/MultiPolygon is in
    its ``crs`` member when it has one, otherwise in the mosaic CRS. Raises :class:`SpecError`
    naming ``area`` when the geometry cannot be read.
    """
    area = spec.area
    if area is None:
        return None
    if isinstance(area, (list, tuple)):
        return JobArea(tuple(float(v) for v in area), spec.crs)
    from shapely.geometry import shape

    crs = area.get("crs") if isinstance(area.get("crs"), str) else spec.crs
    try:
        geom = shape(area)
    except Exception as exc:  # noqa: BLE001 - shapely raises several types for bad GeoJSON
        raise SpecError([("area", f"not a readable GeoJSON geometry: {exc}")]) from None
    if geom.is_empty:
        raise SpecError([("area", "the GeoJSON geometry is empty")])
    return JobArea(tuple(float(v) for v in geom.bounds), crs, geom)


def _same(a: str, b: str) -> bool:
    if a == b:
        return True
    from pyproj import CRS

    try:
        return CRS.from_user_input(a).equals(CRS.from_user_input(b))
    except Exception:  # noqa: BLE001
        return False


def _transformer(src: str, dst: str, area: JobArea):
    from pyproj import Transformer

    try:
        return Transformer.from_crs(src, dst, always_xy=True)
    except Exception as exc:  # noqa: BLE001
        raise SpecError([("area", f"cannot carry the area {area.describe()} into {dst}: {exc}")]) from None


def _finite(bounds, area: JobArea) -> tuple[float, float, float, float]:
    import math

    b = tuple(float(v) for v in bounds)
    if not all(math.isfinite(v) for v in b):
        raise SpecError([("area", f"cannot place the area {area.describe()} on the globe")])
    return b
