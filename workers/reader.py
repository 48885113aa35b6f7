"""Reading a chunk's points: the first of the two ends where pointmill does I/O.

For each file that feeds a chunk, the buffered box (mosaic CRS) is carried into the
file's own CRS with densified edges, the file is streamed with laspy's
``chunk_iterator`` (memory bounded by the chunk, not by the file; COPC files are read
through their octree so only the intersecting nodes are fetched), points outside the
box, withheld points and points classed as noise (7, 18) are dropped, the rest is
reprojected into the mosaic CRS when the file's CRS differs, and coordinates are made
local to the tile's south-west corner, in float64.

Decoded files are kept in a small per-process LRU cache so that neighbouring chunks
processed by the same worker do not decode the same LAZ file again.
"""
from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass

import laspy
import numpy as np

from pointmill.errors import CRSError, UnreadableFileError
from pointmill.catalog.plan import ChunkTask, FileRef

from .chunk import CLASS_HIGH_NOISE, CLASS_NOISE, PointChunk

log = logging.getLogger(__name__)

DROP_CLASSES = (CLASS_NOISE, CLASS_HIGH_NOISE)
READ_CHUNK = 1_000_000


@dataclass
class _Decoded:
    """Points of one file kept after the withheld/noise drop, in the file's own CRS."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    classification: np.ndarray
    return_number: np.ndarray
    number_of_returns: np.ndarray

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.x, self.y, self.z, self.classification, self.return_number,
                                      self.number_of_returns))

    def select(self, m):
        return _Decoded(self.x[m], self.y[m], self.z[m], self.classification[m], self.return_number[m],
                        self.number_of_returns[m])


class FileCache:
    """A byte-bounded LRU of decoded files, keyed by (path, fingerprint). Thread-safe."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple[str, str], _Decoded] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key):
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
                self.hits += 1
            else:
                self.misses += 1
            return item

    def put(self, key, item: _Decoded):
        n = item.nbytes
        if n > self.max_bytes:
            return
        with self._lock:
            if key in self._items:
                return
            self._items[key] = item
            self._bytes += n
            while self._bytes > self.max_bytes and self._items:
                _, old = self._items.popitem(last=False)
                self._bytes -= old.nbytes

    def clear(self):
        with self._lock:
            self._items.clear()
            self._bytes = 0


CACHE = FileCache(1 << 30)


def _box_mask(x, y, box):
    return (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])


def _keep(points) -> np.ndarray:
    cls = np.asarray(points.classification)
    keep = ~np.isin(cls, DROP_CLASSES)
    try:
        keep &= ~np.asarray(points.withheld, dtype=bool)
    except (AttributeError, ValueError):
        pass
    return keep


def _laz_backend():
    """Single-threaded lazrs: parallelism comes from running many chunks at once, one per core."""
    return laspy.LazBackend.Lazrs if laspy.LazBackend.Lazrs.is_available() else None


def check_laz_chunk_table(path: str, header: laspy.LasHeader) -> None:
    """Refuse a LAZ file whose chunk table is implausible, before the decoder sees it.

    A garbled chunk table can make the native decoder try to allocate tens of GB and abort
    the whole worker process, which no Python exception handler can catch.
    """
    import os
    import struct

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


def _decode_selected(path: str, native_box, whole: bool) -> tuple[_Decoded, int]:
    """Stream ``path`` and keep the points inside ``native_box`` (all of them when ``whole``)."""
    parts = []
    n_read = 0
    try:
        with laspy.open(path, laz_backend=_laz_backend()) as reader:
            if reader.header.are_points_compressed:
                check_laz_chunk_table(path, reader.header)
            for pts in reader.chunk_iterator(READ_CHUNK):
                n_read += len(pts)
                x = np.asarray(pts.x, dtype=np.float64)
                y = np.asarray(pts.y, dtype=np.float64)
                m = _keep(pts)
                if not whole:
                    m &= _box_mask(x, y, native_box)
                if not m.any():
                    continue
                parts.append(_Decoded(
                    x[m], y[m], np.asarray(pts.z, dtype=np.float64)[m],
                    np.asarray(pts.classification, dtype=np.uint8)[m],
                    np.asarray(pts.return_number, dtype=np.uint8)[m],
                    np.asarray(pts.number_of_returns, dtype=np.uint8)[m],
                ))
    except UnreadableFileError:
        raise
    except (OSError, ValueError, RuntimeError, laspy.errors.LaspyException) as exc:
        raise UnreadableFileError(path, f"cannot decode points: {type(exc).__name__}: {exc}") from exc
    if not parts:
        e = np.empty(0)
        u = np.empty(0, np.uint8)
        return _Decoded(e, e.copy(), e.copy(), u, u.copy(), u.copy()), n_read
    return _Decoded(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                      ("x", "y", "z", "classification", "return_number", "number_of_returns"))), n_read


def read_file_points(ref: FileRef, box, mosaic_crs: str, plan=None, *, cache: FileCache | None = CACHE,
                     cache_whole: bool = True):
    """Points of one file inside the buffered ``box`` (mosaic CRS), in the mosaic CRS (absolute).

    ``plan`` is the :class:`~pointmill.catalog.transform.TransformPlan` chosen for the file's CRS
    when the job was prepared (None or a no-op plan: the file is in the mosaic CRS). The points
    are selected with the inverse of that very operation and transformed with it; nothing is
    planned here. Returns (decoded points, number of points read from the file).
    """
    from pointmill.catalog.transform import apply_transform

    if plan is not None and plan.noop:
        plan = None
    if plan is None and not _same_crs(ref.crs_wkt, mosaic_crs):
        raise CRSError(f"{ref.path}: no transformation was planned from its CRS to the mosaic CRS "
                       f"(the job's context lists one per source CRS)")
    try:
        nb = box if plan is None else plan.source_bounds(box)
    except CRSError as exc:
        raise CRSError(f"{ref.path}: {exc}") from None
    fb = ref.bounds
    if fb[3] < nb[0] or fb[0] > nb[2] or fb[4] < nb[1] or fb[1] > nb[3]:
        return None, 0
    key = (ref.path, ref.fingerprint)
    n_read = 0
    dec = cache.get(key) if cache is not None else None
    if dec is None:
        copc = None
        if ref.is_copc:
            try:
                from .copc import read_copc_box
                copc = read_copc_box
            except ImportError:
                copc = None
        if copc is not None:
            arrays, n_read = _read_copc(copc, ref, nb)
            dec = arrays
        else:
            # whole files are cached only when small next to the cache; a big file is
            # streamed for each chunk, so memory stays bounded by the chunk
            whole = cache is not None and cache_whole and ref.point_count * 40 <= cache.max_bytes // 4
            dec, n_read = _decode_selected(ref.path, nb, whole)
            if whole:
                cache.put(key, dec)
    dec = dec.select(_box_mask(dec.x, dec.y, nb))
    if plan is not None:
        try:
            dec.x, dec.y, dec.z = apply_transform(plan, dec.x, dec.y, dec.z)
        except CRSError as exc:
            raise CRSError(f"{ref.path}: {exc}") from None
        dec = dec.select(_box_mask(dec.x, dec.y, box))
    return dec, n_read


_SAME: dict[tuple[str, str], bool] = {}


def _same_crs(a: str, b: str) -> bool:
    key = (a, b)
    if key not in _SAME:
        from pyproj import CRS

        _SAME[key] = CRS.from_user_input(a).equals(CRS.from_user_input(b), ignore_axis_order=True)
    return _SAME[key]


def _read_copc(read_copc_box, ref: FileRef, native_box):
    res = read_copc_box(ref.path, native_box)
    arrays = res["points"] if "points" in res else res
    x = np.asarray(arrays["x"], np.float64)
    y = np.asarray(arrays["y"], np.float64)
    cls = np.asarray(arrays["classification"], np.uint8)
    keep = ~np.isin(cls, DROP_CLASSES)
    if "withheld" in arrays:
        keep &= ~np.asarray(arrays["withheld"], bool)
    dec = _Decoded(x[keep], y[keep], np.asarray(arrays["z"], np.float64)[keep], cls[keep],
                   np.asarray(arrays["return_number"], np.uint8)[keep],
                   np.asarray(arrays["number_of_returns"], np.uint8)[keep])
    return dec, int(res.get("points_read", len(x)))


def read_chunk(task: ChunkTask, mosaic_crs: str, *, transforms=None, cache: FileCache | None = CACHE
               ) -> tuple[PointChunk, dict]:
    """Every point of ``task``'s buffered box from all its files, as a local-coordinate :class:`PointChunk`.

    ``transforms`` maps each source CRS (a file's ``crs_wkt``) to the plan chosen for it when
    the job was prepared. Raises :class:`UnreadableFileError` naming the file when one cannot be
    decoded, :class:`CRSError` naming it when its points cannot be transformed. Returns the chunk
    and read statistics (points read, per-file operation applied).
    """
    ox, oy = task.tile_bounds[0], task.tile_bounds[1]
    plans = dict(transforms or {})
    parts = []
    stats = {"points_read": 0, "transforms": {}}
    for ref in task.files:
        plan = plans.get(ref.crs_wkt)
        dec, n_read = read_file_points(ref, task.bounds, mosaic_crs, plan, cache=cache)
        stats["points_read"] += n_read
        if plan is not None and not plan.noop:
            stats["transforms"][ref.path] = plan.pipeline
        if dec is None or not len(dec.x):
            continue
        parts.append(dec)
    if not parts:
        return PointChunk.empty((ox, oy), task.bounds, task.tile_bounds, mosaic_crs), stats
    cat = {f: np.concatenate([getattr(p, f) for p in parts]) for f in
           ("x", "y", "z", "classification", "return_number", "number_of_returns")}
    x = cat["x"] - ox  # new arrays: local float64 offsets from the tile corner
    y = cat["y"] - oy
    chunk = PointChunk(x, y, cat["z"], cat["classification"], cat["return_number"], cat["number_of_returns"],
                       (ox, oy), task.bounds, task.tile_bounds, mosaic_crs)
    return chunk, stats
