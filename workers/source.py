"""Point sources: the one small interface behind which LiDAR files are read, and what it returns.

A :class:`PointSource` reads the points of one file that fall in a box of the file's own CRS.
``workers.reader`` asks the sources in order (:data:`workers.reader.SOURCES`) and uses the first
that ``is_available()`` here and ``accepts()`` the file, as laspy does with its LAZ backends.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .chunk import CLASS_HIGH_NOISE, CLASS_NOISE

DROP_CLASSES = (CLASS_NOISE, CLASS_HIGH_NOISE)
FIELDS = ("x", "y", "z", "classification", "return_number", "number_of_returns")


@dataclass
class FilePoints:
    """Points of one file kept after the withheld/noise drop, in the file's own CRS (absolute float64)."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    classification: np.ndarray
    return_number: np.ndarray
    number_of_returns: np.ndarray

    def __len__(self) -> int:
        return len(self.x)

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, f).nbytes for f in FIELDS)

    def select(self, m) -> "FilePoints":
        return FilePoints(*(getattr(self, f)[m] for f in FIELDS))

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
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in FIELDS))

    @classmethod
    def kept(cls, x, y, z, classification, return_number, number_of_returns, withheld=None,
             box=None) -> "FilePoints":
        """The points that are neither withheld nor classed noise (7, 18), and inside ``box`` when given."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        cls_ = np.asarray(classification, np.uint8)
        m = ~np.isin(cls_, DROP_CLASSES)
        if withheld is not None:
            m &= ~np.asarray(withheld, bool)
        if box is not None:
            m &= in_box(x, y, box)
        return cls(x[m], y[m], np.asarray(z, np.float64)[m], cls_[m], np.asarray(return_number, np.uint8)[m],
                   np.asarray(number_of_returns, np.uint8)[m])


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
