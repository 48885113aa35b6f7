"""Point sources: the one small interface behind which LiDAR files are read, and what it returns.

A :class:`PointSource` reads the points of one file that fall in a box of the file's own CRS.
``workers.reader`` asks the sources in order (:data:`workers.reader.SOURCES`) and uses the first
that ``is_available()`` here and ``accepts()`` the file, as laspy does with its LAZ backends.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .chunk import CLASS_HIGH_NOISE, CLASS_NOISE

DROP_CLASSES = (CLASS_NOISE, CLASS_HIGH_NOISE)
FIELDS = ("x", "y", "z", "classification", "return_number", "number_of_returns")


@dataclass
class FilePoints:
    """Points of one file kept after the withheld/noise drop, in the file's own CRS (absolute float64).

    ``lost`` counts the points that were decoded but left out because they contradict the
    file's header or could not be placed (kind -> points; see :data:`LOST_KINDS`): they are
    reported per file, never dropped silently.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    classification: np.ndarray
    return_number: np.ndarray
    number_of_returns: np.ndarray
    lost: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.x)

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, f).nbytes for f in FIELDS)

    def select(self, m) -> "FilePoints":
        return FilePoints(*(getattr(self, f)[m] for f in FIELDS), lost=dict(self.lost))

    @classmethod
    def empty(cls) -> "FilePoints":
        e, u = np.empty(0), np.empty(0, np.uint8)
        return cls(e, e.copy(), e.copy(), u, u.copy(), u.copy())

    @classmethod
    def concat(cls, parts: list["FilePoints"]) -> "FilePoints":
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        lost: dict = {}
        for p in parts:
            for k, n in p.lost.items():
                lost[k] = lost.get(k, 0) + n
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in FIELDS), lost=lost)

    @classmethod
    def kept(cls, x, y, z, classification, return_number, number_of_returns, withheld=None,
             box=None, valid=None) -> "FilePoints":
        """The points that are neither withheld nor classed noise (7, 18), and inside ``box`` when
        given (and ``valid``: see :func:`header_consistent`)."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        cls_ = np.asarray(classification, np.uint8)
        m = ~np.isin(cls_, DROP_CLASSES)
        if valid is not None:
            m &= valid
        if withheld is not None:
            m &= ~np.asarray(withheld, bool)
        if box is not None:
            m &= in_box(x, y, box)
        return cls(x[m], y[m], np.asarray(z, np.float64)[m], cls_[m], np.asarray(return_number, np.uint8)[m],
                   np.asarray(number_of_returns, np.uint8)[m])


#: why decoded points were left out: they lie outside the header's bounds (the planner, which
#: feeds files to chunks by those bounds, would give them to some chunks and not others), their
#: coordinates are not finite, or the planned transformation cannot carry them to the mosaic CRS
LOST_KINDS = {
    "outside_header_bounds": "points outside the file's header bounds (left out: chunks are fed by those bounds)",
    "not_finite": "points with non-finite coordinates",
    "not_transformable": "points the planned transformation cannot carry into the mosaic CRS",
}


def header_consistent(header, x, y, z) -> tuple[np.ndarray, dict]:
    """(mask of the points the header allows, lost counts): finite coordinates within the header's
    bounds, give or take one scale step."""
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    mins, maxs, scales = header.mins, header.maxs, np.abs(np.asarray(header.scales, np.float64))
    inside = finite.copy()
    for k, a in enumerate((x, y, z)):
        inside &= (a >= mins[k] - scales[k]) & (a <= maxs[k] + scales[k])
    lost = {}
    n_bad = int((~finite).sum())
    if n_bad:
        lost["not_finite"] = n_bad
    n_out = int((finite & ~inside).sum())
    if n_out:
        lost["outside_header_bounds"] = n_out
    return inside, lost


def add_lost(into: dict, more: dict) -> dict:
    for k, n in more.items():
        into[k] = into.get(k, 0) + int(n)
    return into


def in_box(x, y, box) -> np.ndarray:
    """Closed box test (xmin, ymin, xmax, ymax)."""
    return (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])


class PointSource:
    """Reads one kind of LiDAR file. Subclasses set ``name`` and implement the three methods."""

    name: ClassVar[str] = "?"
    #: whether whole files read by this source are worth keeping in the reader's file cache
    cacheable: ClassVar[bool] = False

    @classmethod
    def is_available(cls) -> bool:
        """Whether what this source needs is installed here."""
        raise NotImplementedError

    def accepts(self, ref) -> bool:
        """Whether this source can read the file of ``ref`` (a :class:`~pointmill.catalog.plan.FileRef`)."""
        raise NotImplementedError

    def read(self, path: str, box=None) -> tuple[FilePoints, int]:
        """(points inside ``box`` in the file's CRS, or every point when ``box`` is None; points decoded).

        Raises :class:`~pointmill.errors.UnreadableFileError` naming the file when it cannot be read.
        """
        raise NotImplementedError

    def parts(self, path: str, box=None):
        """The points of :meth:`read` in pieces, as (points, points decoded) pairs, so that a whole file
        can be streamed in bounded memory; sources that cannot stream yield one piece."""
        yield self.read(path, box)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"
