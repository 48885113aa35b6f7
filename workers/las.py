"""LAS and LAZ files through laspy's ``chunk_iterator``: memory bounded by the chunk read, not the file.

LAZ is decoded by the first available of lazrs (single-threaded: parallelism comes from running
one chunk per core) and LASzip, laspy's own backends. A LAZ chunk table is checked before the
native decoder sees it, since a garbled one can make it abort the whole worker process.
"""
from __future__ import annotations

import os
import struct

import laspy
import numpy as np

from pointmill.errors import UnreadableFileError

from .source import FilePoints, PointSource

READ_CHUNK = 1_000_000  # points per chunk_iterator step
LAZ_BACKENDS = (laspy.LazBackend.Lazrs, laspy.LazBackend.Laszip)  # in order of preference


def laz_backend():
    """The first available LAZ backend of :data:`LAZ_BACKENDS` (None: laspy's own choice)."""
    for backend in LAZ_BACKENDS:
        if backend.is_available():
            return backend
    return None


def check_laz_chunk_table(path: str, header: laspy.LasHeader) -> None:
    """Refuse a LAZ file whose chunk table is implausible, before the decoder sees it.

    A garbled chunk table can make the native decoder try to allocate tens of GB and abort
    the whole worker process, which no Python exception handler can catch.
    """
    size = os.path.getsize(path)
    start = header.offset_to_point_data
    with open(path, "rb") as f:
        f.seek(start)
        raw = f.read(8)
        if len(raw) < 8:
            raise UnreadableFileError(path, "truncated: no LAZ chunk table offset after the header")
        (table,) = struct.unpack("<q", raw)
        if table == -1:  # written at the end by streaming writers
            f.seek(size - 8)
            (table,) = struct.unpack("<q", f.read(8))
        if not (start + 8 <= table <= size - 8):
            raise UnreadableFileError(path, f"corrupt LAZ: chunk table offset {table} outside the file ({size} bytes)")
        f.seek(table)
        version, n_chunks = struct.unpack("<II", f.read(8))
    n_points = int(header.point_count)
    if version != 0 or n_chunks < 1 or n_chunks > max(1, n_points):
        raise UnreadableFileError(path, f"corrupt LAZ: chunk table says {n_chunks} chunks (version {version}) "
                                        f"for {n_points} points")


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
        parts, n_read = [], 0
        for part, n in self.parts(path, box):
            n_read += n
            if len(part):
                parts.append(part)
        return FilePoints.concat(parts), n_read

    def parts(self, path: str, box=None):
        """The file streamed: (points kept of one ``chunk_iterator`` step, points decoded in it)."""
        try:
            with laspy.open(path, laz_backend=laz_backend()) as reader:
                if reader.header.are_points_compressed:
                    if not laspy.LazBackend.detect_available():
                        raise UnreadableFileError(path, "LAZ file, but no LAZ backend is installed "
                                                        "(pip install 'laspy[lazrs]')")
                    check_laz_chunk_table(path, reader.header)
                for pts in reader.chunk_iterator(READ_CHUNK):
                    yield (FilePoints.kept(pts.x, pts.y, pts.z, pts.classification, pts.return_number,
                                           pts.number_of_returns, _withheld(pts), box), len(pts))
        except UnreadableFileError:
            raise
        except (OSError, ValueError, RuntimeError, laspy.errors.LaspyException) as exc:
            raise UnreadableFileError(path, f"cannot decode points: {type(exc).__name__}: {exc}") from exc
