"""Reading a chunk's points: one end of the pipeline where I/O happens (the other: ``writer``).

Each file feeding a chunk is read by the first point source (:data:`SOURCES`) that is
available and accepts it, inside the chunk's buffered box carried into the file's CRS by
the job's planned operation; its points are then transformed with that operation and made
local to the tile's south-west corner (float64). Small files are kept decoded in a
per-process LRU, so neighbouring chunks on one worker do not decode them again.
"""
from __future__ import annotations

import logging
import threading
from collections import OrderedDict

import numpy as np

from pointmill.catalog.plan import ChunkTask, FileRef
from pointmill.errors import CRSError, UnreadableFileError

from .chunk import PointChunk
from .las import LasSource
from .scratch import read_block, read_positions
from .source import FIELDS, LOST_KINDS, FilePoints, PointSource, in_box

log = logging.getLogger(__name__)


def _sources() -> tuple[PointSource, ...]:
    out = []
    try:
        from .copc import CopcSource

        out.append(CopcSource())
    except ImportError:  # a laspy without COPC support: COPC files are read as the LAZ files they are
        log.debug("COPC reading unavailable; COPC files are streamed whole")
    out.append(LasSource())
    return tuple(out)


#: The point sources, in order of preference; the first available one that accepts a file reads it.
SOURCES: tuple[PointSource, ...] = _sources()


def source_for(ref: FileRef, sources=None) -> PointSource:
    """The first of ``sources`` (default :data:`SOURCES`) that is available here and accepts ``ref``."""
    for s in SOURCES if sources is None else sources:
        if s.is_available() and s.accepts(ref):
            return s
    raise UnreadableFileError(ref.path, "no point source available for this file "
                                        f"(tried {', '.join(s.name for s in (SOURCES if sources is None else sources))})")


class FileCache:
    """A byte-bounded LRU of decoded files, keyed by (path, fingerprint). Thread-safe."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple[str, str], FilePoints] = OrderedDict()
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

    def put(self, key, item: FilePoints):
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


CACHE = FileCache(256 << 20)  # decoded small files; the scratch store spares most re-decoding

_SAME: dict[tuple[str, str], bool] = {}


def _same_crs(a: str, b: str) -> bool:
    key = (a, b)
    if key not in _SAME:
        from pyproj import CRS

        _SAME[key] = CRS.from_user_input(a).equals(CRS.from_user_input(b), ignore_axis_order=True)
    return _SAME[key]


def read_file_points(ref: FileRef, box, mosaic_crs: str, plan=None, *, cache: FileCache | None = CACHE,
                     cache_whole: bool = True, sources=None) -> tuple[FilePoints | None, int]:
    """Points of one file inside the buffered ``box`` (mosaic CRS), in the mosaic CRS (absolute).

    ``plan`` is the :class:`~pointmill.catalog.transform.TransformPlan` chosen for the file's CRS
    when the job was prepared (None or a no-op plan: the file is in the mosaic CRS). The points
    are selected with the inverse of that very operation and transformed with it; nothing is
    planned here. Returns (points or None when the file misses the box, points decoded).
    """
    from pointmill.catalog.transform import apply_transform

    if plan is None and not _same_crs(ref.crs_wkt, mosaic_crs):
        raise CRSError(f"{ref.path}: no transformation was planned from its CRS to the mosaic CRS "
                       f"(the job's context lists one per source CRS)")
    if plan is not None and plan.noop:  # e.g. a compound CRS into its own horizontal part
        plan = None
    try:
        nb = box if plan is None else plan.source_bounds(box)
    except CRSError as exc:
        raise CRSError(f"{ref.path}: {exc}") from None
    fb = ref.bounds
    if fb[3] < nb[0] or fb[0] > nb[2] or fb[4] < nb[1] or fb[1] > nb[3]:
        return None, 0
    key = (ref.path, ref.fingerprint)
    n_read = 0
    pts = cache.get(key) if cache is not None else None
    if pts is None:
        source = source_for(ref, sources)
        # whole files are cached only when small next to the cache; a big file is read
        # for each chunk, so memory stays bounded by the chunk
        whole = (source.cacheable and cache is not None and cache_whole
                 and ref.point_count * 40 <= cache.max_bytes // 4)
        pts, n_read = source.read(ref.path, None if whole else nb)
        if whole:
            cache.put(key, pts)
    pts = pts.select(in_box(pts.x, pts.y, nb))
    if plan is not None:
        try:
            pts.x, pts.y, pts.z = apply_transform(plan, pts.x, pts.y, pts.z)
        except CRSError as exc:
            raise CRSError(f"{ref.path}: {exc}") from None
        placed = np.isfinite(pts.x) & np.isfinite(pts.y) & np.isfinite(pts.z)
        n_bad = int(len(placed) - placed.sum())
        pts = pts.select(in_box(pts.x, pts.y, box) & placed)
        if n_bad:  # PROJ gives inf outside an operation's domain: counted, not silently dropped
            pts.lost["not_transformable"] = pts.lost.get("not_transformable", 0) + n_bad
    return pts, n_read


def lost_entries(path: str, lost: dict) -> list[dict]:
    """Report entries (path, kind, points, reason) of one file's lost points."""
    return [{"path": str(path), "kind": k, "points": int(n), "reason": f"{int(n):,} {LOST_KINDS.get(k, k)}"}
            for k, n in sorted(lost.items()) if n]


def read_chunk(task: ChunkTask, mosaic_crs: str, *, transforms=None, cache: FileCache | None = CACHE,
               sources=None, bins=None, window=None, skip=None, positions: bool = False,
               within=None) -> tuple[PointChunk, dict]:
    """Every point of ``task``'s buffered box from all its files, as a local-coordinate :class:`PointChunk`.

    ``transforms`` maps each source CRS (a file's ``crs_wkt``) to the plan chosen for it when
    the job was prepared. ``window`` (key, buffered box, box; one of ``task.windows()``) reads
    one sub-window instead of the whole tile. ``bins`` maps file ids to what the scratch store's
    bin task returned for them (:mod:`workers.scratch`): those files are read from their blocks,
    not decoded again. A file that cannot be decoded (:class:`UnreadableFileError`, or its bin
    task failed), and every file of ``skip`` ({path: reason}), is left out and listed in the
    statistics' ``skipped`` as (path, reason), so that one bad file never costs the chunk; a file
    whose points cannot be transformed raises :class:`CRSError` naming it. Returns the chunk and
    read statistics (points read, per-file operation applied, skipped files, ``lost``: one entry
    per file whose decoded points were partly left out, :data:`~workers.source.LOST_KINDS`).
    With ``positions``, the statistics' ``positions`` is (file id, position in the file) per point
    of the chunk (int64 arrays, −1 for points not read from a block that records them). ``within``
    (a box in the mosaic CRS) keeps only the points inside it (closed).
    """
    if window is None:
        bounds, tile_bounds, wkey = task.bounds, task.tile_bounds, task.key
    else:
        wkey, bounds, tile_bounds = window[0], window[1], window[2]
    ox, oy = tile_bounds[0], tile_bounds[1]
    plans = dict(transforms or {})
    parts = []
    ids = []  # with positions: per part, (file id, positions or None)
    stats = {"points_read": 0, "transforms": {}, "skipped": [], "from_scratch": 0, "lost": []}
    skip = skip or {}
    for ref in task.files:
        if ref.path in skip:
            stats["skipped"].append((ref.path, skip[ref.path]))
            continue
        plan = plans.get(ref.crs_wkt)
        binned = bins.get(ref.id) if bins else None
        if binned is not None and binned.get("ok") and wkey not in binned.get("windows", ()):
            binned = None  # binned for other windows only (e.g. this chunk was thought done): read it here
        if binned is not None and not binned.get("ok"):
            stats["skipped"].append((ref.path, binned.get("error") or "its bin task failed"))
            continue
        pts = None
        pos = None
        if binned is not None:
            try:
                pts = read_block(binned, wkey, ref.path, contiguous=False)  # copied once, below
                if positions:
                    pos = read_positions(binned, wkey, len(pts))
            except UnreadableFileError as exc:
                # the block is a cache of the file's points, not the file: gone (an earlier attempt of
                # this chunk dropped it after writing, then its worker died) or short, it is read again
                log.info("%s: read directly (%s)", ref.path, exc)
                pts = None
            else:
                stats["from_scratch"] += len(pts)
                pts.lost = dict(binned.get("lost") or {})
        if pts is None:
            try:
                pts, n_read = read_file_points(ref, bounds, mosaic_crs, plan, cache=cache, sources=sources)
            except UnreadableFileError as exc:
                stats["skipped"].append((ref.path, str(exc)))
                continue
            stats["points_read"] += n_read
        if plan is not None and not plan.noop:
            stats["transforms"][ref.path] = plan.pipeline
        if pts is not None and pts.lost:
            stats["lost"].extend(lost_entries(ref.path, pts.lost))
        if pts is not None and len(pts) and within is not None:
            m = in_box(pts.x, pts.y, within)
            pts = pts.select(m)
            pos = None if pos is None else pos[m]
        if pts is not None and len(pts):
            parts.append(pts)
            ids.append((ref.id, pos))
    if positions:
        n_all = sum(len(p) for p in parts)
        fid, fpos = np.full(n_all, -1, np.int64), np.full(n_all, -1, np.int64)
        at = 0
        for p, (i, pos) in zip(parts, ids):
            if pos is not None:
                fid[at:at + len(p)] = i
                fpos[at:at + len(p)] = pos
            at += len(p)
        stats["positions"] = (fid, fpos)
    if not parts:
        return PointChunk.empty((ox, oy), bounds, tile_bounds, mosaic_crs), stats
    # one copy of each field: the blocks' fields are strided views of their records
    cat = {f: np.concatenate([getattr(p, f) for p in parts]) if len(parts) > 1 else getattr(parts[0], f)
           for f in FIELDS[2:]}
    cat = {f: np.ascontiguousarray(v) for f, v in cat.items()}
    x = _local(parts, "x", ox)  # new arrays: local float64 offsets from the tile corner
    y = _local(parts, "y", oy)
    chunk = PointChunk(x, y, cat["z"], cat["classification"], cat["return_number"], cat["number_of_returns"],
                       (ox, oy), bounds, tile_bounds, mosaic_crs)
    return chunk, stats


def _local(parts, f: str, o: float) -> np.ndarray:
    """Field ``f`` of every part, minus ``o``, into one new array (the same values as concatenating
    first: each element is one float64 subtraction)."""
    n = sum(len(p) for p in parts)
    out = np.empty(n, np.float64)
    at = 0
    for p in parts:
        v = getattr(p, f)
        np.subtract(v, o, out=out[at:at + len(v)])
        at += len(v)
    return out
