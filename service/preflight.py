"""Refusals that keep a job's area sane, decided from the catalogue before any work starts.

A mosaic whose area is taken from the data (no ``area``) spans the bounding box of every
usable file, so one stray file far away makes a planet-sized, almost empty mosaic. Refused,
each with the groups of files and how to pick one:

- files in groups **far apart** (more than :data:`GROUP_GAP` between groups);
- an area **mostly empty**: under :data:`MIN_COVERED` of its tiles meet a file;
- files that reach the mosaic CRS only through a **ballpark** horizontal operation
  (PROJ knows no datum shift: positions can be metres to kilometres off), whatever the area.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from .spec import SpecError

GROUP_GAP = 10_000.0  # m between the footprints of two groups of files
MIN_COVERED = 0.01  # least fraction of the area's tiles that must meet a file
MAX_LISTED = 8

HOW_TO_PICK = ("pick one: give its area (--area XMIN YMIN XMAX YMAX with pointmill run --input, "
               "area = [xmin, ymin, xmax, ymax] in a job file), choose the mosaic CRS (--crs, crs = ...), "
               "or process each group as a job of its own (--input with that group's files)")


@dataclass
class FileGroup:
    """Files whose footprints lie within :data:`GROUP_GAP` of one another (single linkage)."""

    paths: list[str]
    crs: Counter  # label -> files
    points: int
    box: tuple[float, float, float, float]  # in the mosaic CRS
    lonlat: tuple[float, float] | None = None  # centre

    def line(self, i: int, mosaic_crs: str | None = None) -> str:
        x0, y0, x1, y1 = self.box
        crs = ", ".join(f"{c}" + (f" ({n})" if len(self.crs) > 1 else "") for c, n in self.crs.most_common())
        where = f", around {_lonlat_text(self.lonlat)}" if self.lonlat else ""
        names = ", ".join(p.rsplit("/", 1)[-1] for p in self.paths[:2]) + (", ..." if len(self.paths) > 2 else "")
        own = ""
        if mosaic_crs and len(self.crs) == 1 and next(iter(self.crs)) != mosaic_crs:
            own = f" (or in its own CRS: --crs {next(iter(self.crs))})"
        return (f"    {i}. {len(self.paths)} file{'s' * (len(self.paths) != 1)} ({names}), {self.points:,} points, "
                f"in {crs}{where}: area {_box_text(self.box)}{own}")


def _box_text(b) -> str:
    return "[" + ", ".join(f"{v:.0f}" for v in b) + "]"


def _lonlat_text(ll) -> str:
    lon, lat = ll
    return f"{abs(lon):.2f}°{'E' if lon >= 0 else 'W'} {abs(lat):.2f}°{'N' if lat >= 0 else 'S'}"


def footprint_groups(records, boxes: np.ndarray, gap: float = GROUP_GAP) -> list[FileGroup]:
    """Groups of ``records`` (boxes: (n, 4) in the mosaic CRS) closer than ``gap``, largest first."""
    import shapely
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from pointmill.catalog.crs import crs_label

    ok = np.isfinite(boxes).all(axis=1)
    idx = np.nonzero(ok)[0]
    if not len(idx):
        return []
    b = boxes[idx]
    geoms = shapely.box(b[:, 0], b[:, 1], b[:, 2], b[:, 3])
    tree = shapely.STRtree(geoms)
    left, right = tree.query(shapely.buffer(geoms, gap, cap_style="square", join_style="mitre"),
                             predicate="intersects")
    n = len(idx)
    graph = coo_matrix((np.ones(len(left), np.int8), (left, right)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    labels_crs: dict[str, str] = {}
    groups = []
    for g in np.unique(labels):
        members = idx[labels == g]
        crs = Counter()
        for i in members:
            wkt = records[i].effective_crs
            if wkt not in labels_crs:
                try:
                    from pyproj import CRS

                    labels_crs[wkt] = crs_label(CRS.from_user_input(wkt))
                except Exception:  # noqa: BLE001
                    labels_crs[wkt] = "an unnamed CRS"
            crs[labels_crs[wkt]] += 1
        gb = boxes[members]
        groups.append(FileGroup(paths=sorted(records[i].path for i in members), crs=crs,
                                points=int(sum(records[i].point_count or 0 for i in members)),
                                box=(float(gb[:, 0].min()), float(gb[:, 1].min()), float(gb[:, 2].max()),
                                     float(gb[:, 3].max()))))
    groups.sort(key=lambda g: (-g.points, g.box))
    return groups


def covered_fraction(boxes: np.ndarray, layout) -> float:
    """Fraction of ``layout``'s tiles that meet at least one of ``boxes`` (mosaic CRS)."""
    from pointmill.catalog.plan import _tile_ranges

    boxes = boxes[np.isfinite(boxes).all(axis=1)]
    if not len(boxes):
        return 0.0
    ti0, tj0, nx, ny = _tile_ranges(boxes, layout, 0.0)
    n = nx * ny
    rep = np.repeat(np.arange(len(n)), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    width = layout.ti1 - layout.ti0 + 1
    ids = (tj0[rep] + k // nx[rep] - layout.tj0) * width + (ti0[rep] + k % nx[rep] - layout.ti0)
    return len(np.unique(ids)) / float(layout.ntiles_x * layout.ntiles_y)


def _place(groups: list[FileGroup], crs: str) -> None:
    from pyproj import Transformer

    tr = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    for g in groups:
        x0, y0, x1, y1 = g.box
        lon, lat = tr.transform((x0 + x1) / 2, (y0 + y1) / 2)
        if np.isfinite(lon) and np.isfinite(lat):
            g.lonlat = (float(lon), float(lat))


def _label(crs: str) -> str:
    from pyproj import CRS

    from pointmill.catalog.crs import crs_label

    try:
        return crs_label(CRS.from_user_input(crs))
    except Exception:  # noqa: BLE001
        return str(crs)


def check_data_extent(catalog, spec, grid) -> None:
    """Refuse (SpecError naming ``area``) a job whose area, taken from the data, would hold files far
    apart or be mostly empty; the message lists the groups of files and how to pick one."""
    from pointmill.catalog.grid import MosaicLayout
    from pointmill.catalog.plan import file_boxes_in

    records = list(catalog.files("ok"))
    if len(records) < 2:
        return
    boxes = file_boxes_in(records, spec.crs)
    ok = np.isfinite(boxes).all(axis=1)
    if not ok.any():
        return
    b = boxes[ok]
    extent = (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max()))
    w, h = extent[2] - extent[0], extent[3] - extent[1]
    far = max(w, h) > GROUP_GAP
    groups = footprint_groups(records, boxes) if far else []
    layout = MosaicLayout.covering(grid, extent) if w > 0 and h > 0 else None
    frac = covered_fraction(b, layout) if layout is not None else 1.0
    if len(groups) <= 1 and frac >= MIN_COVERED:
        return
    if not groups:
        groups = footprint_groups(records, boxes)
    _place(groups[:MAX_LISTED], spec.crs)
    size = f"{w / 1000:,.1f} km × {h / 1000:,.1f} km"
    if len(groups) > 1:
        why = (f"the catalogue's usable files lie in {len(groups)} groups far apart (more than "
               f"{GROUP_GAP / 1000:g} km between groups), so a mosaic over all of them would span {size} in "
               f"{spec.crs}, {100 * frac:.2g} % of it with data")
    else:
        why = (f"a mosaic over the catalogue's usable files would span {size} in {spec.crs}, and only "
               f"{100 * frac:.2g} % of its tiles would hold data (at least {100 * MIN_COVERED:g} % is needed)")
    lines = [g.line(i + 1, _label(spec.crs)) for i, g in enumerate(groups[:MAX_LISTED])]
    if len(groups) > MAX_LISTED:
        lines.append(f"    ... and {len(groups) - MAX_LISTED} more groups")
    raise SpecError([("area", why + ":\n" + "\n".join(lines) + "\n  " + HOW_TO_PICK)])


def check_transforms(transforms: dict, records, mosaic_crs: str) -> None:
    """Refuse (SpecError naming ``crs``) a job that would move files by a ballpark horizontal operation."""
    from pyproj import CRS

    from pointmill.catalog.crs import crs_label

    errors = []
    for src, tp in transforms.items():
        if "ballpark" not in (tp.description or "").lower():
            continue
        files = sorted(r.path for r in records if r.effective_crs == src)
        try:
            label = crs_label(CRS.from_user_input(src))
        except Exception:  # noqa: BLE001
            label = "their CRS"
        names = ", ".join(p.rsplit("/", 1)[-1] for p in files[:3]) + (", ..." if len(files) > 3 else "")
        errors.append(("crs", f"{len(files)} file{'s' * (len(files) != 1)} ({names}) in {label} can reach "
                              f"{mosaic_crs} only by PROJ's ballpark operation {tp.description!r}: no datum shift "
                              f"is known between the two, so positions can be metres to kilometres off. Process "
                              f"them as a job of their own in their CRS (--crs {label}, crs = '{label}'), give a "
                              f"[[helmert]] for {label}, or leave them out of this job's area"))
    if errors:
        raise SpecError(errors)
