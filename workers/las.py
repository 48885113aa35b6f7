"""LAS and LAZ files through laspy's ``chunk_iterator``: memory bounded by the chunk read, not the file.

LAZ is decoded by the first available of lazrs (single-threaded: parallelism comes from running
one chunk per core) and LASzip, laspy's own backends. Before the decoder sees a file, its header
and storage are checked (:mod:`pointmill.catalog.checks`: a garbled LAZ chunk table can make the
native decoder abort the whole worker process); while decoding, every point is checked against
the header, and the points decoded must be the points the header claims.
"""
from __future__ import annotations

import laspy
import numpy as np

from pointmill.catalog.checks import check_laz_chunk_table, header_problems, storage_problems
from pointmill.errors import UnreadableFileError

from .source import FilePoints, PointSource, add_lost, header_consistent

__all__ = ["LasSource", "laz_backend", "check_laz_chunk_table", "check_before_decoding", "READ_CHUNK"]

READ_CHUNK = 1_000_000  # points per chunk_iterator step
LAZ_BACKENDS = (laspy.LazBackend.Lazrs, laspy.LazBackend.Laszip)  # in order of preference


def laz_backend():
    """The first available LAZ backend of :data:`LAZ_BACKENDS` (None: laspy's own choice)."""
    for backend in LAZ_BACKENDS:
        if backend.is_available():
            return backend
    return None


def check_before_decoding(path: str, header) -> None:
    """Raise :class:`UnreadableFileError` naming the file when its header cannot describe its points or
    the file cannot hold them (the scan's checks, again: the catalogue may predate them)."""
    problems = header_problems(header) or storage_problems(path, header)
    if problems:
        raise UnreadableFileError(path, "; ".join(problems))


def _withheld(points):
    try:
        return np.asarray(points.withheld, dtype=bool)
    except (AttributeError, ValueError):
        return None


class LasSource(PointSource):
    """Any LAS or LAZ file (COPC files too: they are LAZ 1.4), streamed from the start."""

    name = "las"
    cacheable = True

    @classmethod
    def is_available(cls) -> bool:
        return True  # laspy is a dependency; LAZ needs a backend, checked per file

    def accepts(self, ref) -> bool:
        return True

    def read(self, path: str, box=None) -> tuple[FilePoints, int]:
        parts, n_read, lost = [], 0, {}
        for part, n in self.parts(path, box):
            n_read += n
            add_lost(lost, part.lost)
            if len(part):
                parts.append(part)
        out = FilePoints.concat(parts) if parts else FilePoints.empty()
        out.lost = lost
        return out, n_read

    def parts(self, path: str, box=None):
        """The file streamed: (points kept of one ``chunk_iterator`` step, with their ``lost`` counts;
        points decoded in it). After the last step, the points decoded must be those the header
        claims, and some must be usable (else :class:`UnreadableFileError`)."""
        n_read = 0
        lost: dict = {}
        try:
            with laspy.open(path, laz_backend=laz_backend()) as reader:
                header = reader.header
                if header.are_points_compressed and not laspy.LazBackend.detect_available():
                    raise UnreadableFileError(path, "LAZ file, but no LAZ backend is installed "
                                                    "(pip install 'laspy[lazrs]')")
                check_before_decoding(path, header)
                claimed = int(header.point_count)
                pending = None  # one step held back, so that the last is yielded after the file's checks
                for pts in reader.chunk_iterator(READ_CHUNK):
                    n_read += len(pts)
                    x, y, z = (np.asarray(a, np.float64) for a in (pts.x, pts.y, pts.z))
                    valid, bad = header_consistent(header, x, y, z)
                    add_lost(lost, bad)
                    part = FilePoints.kept(x, y, z, pts.classification, pts.return_number,
                                           pts.number_of_returns, _withheld(pts), box, valid)
                    part.lost = dict(bad)
                    if pending is not None:
                        yield pending
                    pending = (part, len(pts))
        except UnreadableFileError:
            raise
        except (OSError, ValueError, RuntimeError, laspy.errors.LaspyException) as exc:
            raise UnreadableFileError(path, f"cannot decode points: {type(exc).__name__}: {exc}") from exc
        if n_read != claimed:
            raise UnreadableFileError(path, f"decoded {n_read:,} points, but the header claims {claimed:,}: "
                                            f"truncated, or a wrong point count")
        if n_read and sum(lost.values()) >= n_read:
            raise UnreadableFileError(path, f"none of its {n_read:,} points is usable: " + ", ".join(
                f"{n:,} {k.replace('_', ' ')}" for k, n in sorted(lost.items())))
        if pending is not None:
            yield pending
