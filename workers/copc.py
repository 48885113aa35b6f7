"""COPC files: only the octree nodes that meet a box are fetched and decoded (laspy's ``CopcReader``).

:func:`read_copc_box` also counts the bytes read (benchmarks report the read fraction);
:class:`CopcSource` is the reader's COPC source. Test files: :func:`pointmill.testing.copc.write_copc`.
"""
from __future__ import annotations

import io
import os

import laspy
import numpy as np
from laspy.copc import Bounds, CopcReader

from pointmill.errors import UnreadableFileError

from .las import check_before_decoding
from .source import FilePoints, PointSource, header_consistent

__all__ = ["read_copc_box", "copc_node_count", "CountingFile", "CopcSource"]

_FIELDS = ("classification", "return_number", "number_of_returns")
# layers to decompress (LAS 1.4 layered formats 6-10 can skip the others): x, y, returns, z, class, flags
_NEEDED = (laspy.DecompressionSelection.XY_RETURNS_CHANNEL | laspy.DecompressionSelection.Z
           | laspy.DecompressionSelection.CLASSIFICATION | laspy.DecompressionSelection.FLAGS)


class CountingFile(io.RawIOBase):
    """A read-only file wrapper that counts the bytes read through it (and the read calls)."""

    def __init__(self, path):
        super().__init__()
        self._f = open(path, "rb", buffering=0)
        self.bytes_read = 0
        self.reads = 0

    def readable(self):
        return True

    def seekable(self):
        return True

    def seek(self, pos, whence=io.SEEK_SET):
        return self._f.seek(pos, whence)

    def tell(self):
        return self._f.tell()

    def read(self, n=-1):
        data = self._f.read(n)
        self.bytes_read += len(data)
        self.reads += 1
        return data

    def readinto(self, b):
        n = self._f.readinto(b)
        self.bytes_read += n or 0
        self.reads += 1
        return n

    def close(self):
        self._f.close()
        super().close()


def _bounds2d(bounds_native):
    b = [float(v) for v in bounds_native]
    if len(b) == 6:
        return b[0], b[1], b[3], b[4]
    if len(b) == 4:
        return tuple(b)
    raise ValueError(f"bounds must have 4 or 6 values, got {len(b)}")


def read_copc_box(path, bounds_native, *, resolution: float | None = None, fields=_FIELDS,
                  decompression: laspy.DecompressionSelection | None = None) -> dict:
    """Points of a COPC file inside ``bounds_native`` (xmin, ymin, xmax, ymax in the file's CRS).

    Only the octree nodes intersecting the box are read, and only the layers holding x, y, z,
    returns, classification and flags are decompressed (pass ``decompression`` for more fields). ``resolution`` (file units) stops at
    the octree level giving that point spacing (None: full resolution). Returns
    ``{"points": {"x", "y", "z" (float64, absolute), "withheld" (bool), *fields}, "points_read":
    points decoded, "nodes_read", "bytes_read": bytes read from the file, "file_size", "lost": points
    decoded but left out as inconsistent with the header, by kind}``.
    Raises UnreadableFileError naming the file when it is not a readable COPC file.
    """
    xmin, ymin, xmax, ymax = _bounds2d(bounds_native)
    path = os.fspath(path)
    size = os.path.getsize(path)
    sel = decompression if decompression is not None else _NEEDED
    stream = CountingFile(path)
    try:
        with CopcReader(stream, close_fd=False, decompression_selection=sel) as reader:
            check_before_decoding(path, reader.header)
            q = Bounds(mins=np.array([xmin, ymin]), maxs=np.array([xmax, ymax]))
            level = None
            if resolution is not None:
                from math import ceil, log2

                level_max = max(1, ceil(log2(reader.copc_info.spacing / resolution)) + 1)
                level = range(0, level_max)
            nodes, pts = _query_nodes(reader, q, level)
            # strict box test in float64 (laspy's own filter works on rounded integer bounds)
            x = np.asarray(pts.x, dtype=np.float64)
            y = np.asarray(pts.y, dtype=np.float64)
            z = np.asarray(pts.z, dtype=np.float64)
            valid, lost = header_consistent(reader.header, x, y, z)  # counted, never silently dropped
            keep = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax) & valid
            out = {"x": x[keep], "y": y[keep], "z": z[keep]}
            names = set(pts.point_format.dimension_names)
            out["withheld"] = (np.asarray(pts["withheld"], dtype=bool)[keep] if "withheld" in names
                               else np.zeros(int(keep.sum()), bool))
            for f in fields:
                out[f] = np.asarray(pts[f])[keep]
            return {"points": out, "points_read": int(len(x)), "nodes_read": len(nodes),
                    "bytes_read": stream.bytes_read, "file_size": size, "lost": lost}
    except UnreadableFileError:
        raise
    except Exception as exc:
        raise UnreadableFileError(path, f"COPC read failed: {type(exc).__name__}: {exc}") from exc
    finally:
        stream.close()


def _query_nodes(reader: CopcReader, q: Bounds, level):
    """(nodes read, points decoded of those nodes); falls back to the public query() API."""
    try:
        from laspy.copc import load_octree_for_query

        b3 = q.ensure_3d(reader.header.mins, reader.header.maxs)
        nodes = load_octree_for_query(reader.source, reader.copc_info, reader.root_page, query_bounds=b3,
                                      level_range=level)
        return nodes, reader._fetch_and_decompress_points_of_nodes(nodes)
    except (ImportError, AttributeError, TypeError):  # laspy internals moved: public API, node count unknown
        pts = reader.query(bounds=q, level=level)
        return [], pts


def copc_node_count(path) -> tuple[int, int]:
    """(number of octree nodes with points, total points) of a COPC file, from its hierarchy."""
    from laspy.copc import load_octree_for_query

    with CopcReader.open(os.fspath(path)) as reader:
        nodes = load_octree_for_query(reader.source, reader.copc_info, reader.root_page, query_bounds=None,
                                      level_range=None)
        return len(nodes), int(sum(n.point_count for n in nodes))


class CopcSource(PointSource):
    """COPC files (``is_copc`` in the catalogue), read node by node: only what meets the box."""

    name = "copc"
    cacheable = False  # each chunk reads its own nodes; keeping whole files would defeat that

    @classmethod
    def is_available(cls) -> bool:
        return bool(laspy.LazBackend.detect_available())  # COPC points are LAZ-compressed

    def accepts(self, ref) -> bool:
        return bool(getattr(ref, "is_copc", False))

    def read(self, path: str, box=None) -> tuple[FilePoints, int]:
        if box is None:
            with CopcReader.open(os.fspath(path)) as r:
                h = r.header
                box = (h.mins[0], h.mins[1], h.maxs[0], h.maxs[1])
        res = read_copc_box(path, box)
        a = res["points"]
        pts = FilePoints.kept(a["x"], a["y"], a["z"], a["classification"], a["return_number"],
                              a["number_of_returns"], a.get("withheld"))
        pts.lost = dict(res.get("lost") or {})
        return pts, int(res["points_read"])
