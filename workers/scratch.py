"""A job's scratch store: every input file decoded once, its points binned into the windows that need them.

A file that feeds several chunks (or sub-windows) is decoded by one *bin* task
(:func:`bin_file`), which streams it, keeps exactly the points each window's reader would
select (the same withheld/noise drop, the same box tests in the same float arithmetic, the
planned transformation applied once), and appends them, in file order, to one block per
window: raw little-endian records of :data:`RECORD` (27 bytes a point) and, for a job with a noise
pre-pass (:mod:`workers.noise_prepass`), each point's position in the file's decoded stream
(``.idx``, int64: what identifies a point across windows). A chunk then reads its
blocks (:func:`read_block`) instead of decoding the file again, so the points it gets, and their
order, are those a direct read gives. A chunk removes its blocks once its tile is written; the
driver removes the store when the job ends.
"""
from __future__ import annotations

import os
import shutil
import time
import uuid
from dataclasses import dataclass

import numba
import numpy as np

from pointmill.errors import UnreadableFileError

from .source import FIELDS, FilePoints

RECORD = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("classification", "u1"),
                   ("return_number", "u1"), ("number_of_returns", "u1")])


@dataclass(frozen=True)
class BinTask:
    """Bin one file into ``windows``: (window key, box (xmin, ymin, xmax, ymax) in the mosaic CRS)."""

    ref: object  # catalog.plan.FileRef
    windows: tuple
    root: str  # the job's scratch folder
    index: bool = False  # also write each point's position in the file (``.idx`` beside each block)

    @property
    def key(self) -> str:
        return f"f{self.ref.id}"


@numba.njit(cache=True, nogil=True)
def _assign(x, y, nx, ny, boxes, nboxes):
    """Per window w (boxes[w], nboxes[w]: its box in the mosaic and in the file's CRS, closed), the
    indices of the points inside both, in increasing order: (indices, window starts)."""
    n = x.shape[0]
    nw = boxes.shape[0]
    counts = np.zeros(nw + 1, np.int64)
    for i in range(n):
        for w in range(nw):
            if (x[i] >= boxes[w, 0] and x[i] <= boxes[w, 2] and y[i] >= boxes[w, 1] and y[i] <= boxes[w, 3]
                    and nx[i] >= nboxes[w, 0] and nx[i] <= nboxes[w, 2] and ny[i] >= nboxes[w, 1]
                    and ny[i] <= nboxes[w, 3]):
                counts[w + 1] += 1
    for w in range(nw):
        counts[w + 1] += counts[w]
    pos = counts[:-1].copy()
    idx = np.empty(counts[nw], np.int64)
    for i in range(n):
        for w in range(nw):
            if (x[i] >= boxes[w, 0] and x[i] <= boxes[w, 2] and y[i] >= boxes[w, 1] and y[i] <= boxes[w, 3]
                    and nx[i] >= nboxes[w, 0] and nx[i] <= nboxes[w, 2] and ny[i] >= nboxes[w, 1]
                    and ny[i] <= nboxes[w, 3]):
                idx[pos[w]] = i
                pos[w] += 1
    return idx, counts


def _native_boxes(plan, boxes: np.ndarray) -> np.ndarray:
    """Each window's box carried into the file's CRS, as the direct reader does (unbounded without a plan)."""
    if plan is None:
        out = np.empty_like(boxes)
        out[:, :2], out[:, 2:] = -np.inf, np.inf
        return out
    return np.array([plan.source_bounds(tuple(b)) for b in boxes], np.float64)


def bin_file(task: BinTask, mosaic_crs: str, transforms=(), sources=None) -> dict:
    """Decode ``task.ref`` once and write each window's points to its block.

    Returns ``{"ok": True, "dir": folder of the blocks, "windows": the window keys binned, "counts":
    {window key: points (none: no point)}, "points_read":
    points decoded, "lost": the file's lost points by kind (:data:`~workers.source.LOST_KINDS`), "seconds"}``; raises :class:`~pointmill.errors.UnreadableFileError` (or
    :class:`~pointmill.errors.CRSError`) naming the file, leaving no blocks behind.
    """
    from pointmill.catalog.transform import apply_transform

    from .reader import _same_crs, source_for

    t0 = time.perf_counter()
    ref = task.ref
    plan = dict(transforms or {}).get(ref.crs_wkt)
    if plan is None and not _same_crs(ref.crs_wkt, mosaic_crs):
        from pointmill.errors import CRSError

        raise CRSError(f"{ref.path}: no transformation was planned from its CRS to the mosaic CRS")
    if plan is not None and plan.noop:
        plan = None
    keys = [k for k, _ in task.windows]
    boxes = np.array([b for _, b in task.windows], np.float64).reshape(-1, 4)
    nboxes = _native_boxes(plan, boxes)
    folder = os.path.join(task.root, f"{task.key}-{uuid.uuid4().hex[:8]}")  # one folder per attempt
    os.makedirs(folder, exist_ok=True)
    counts = np.zeros(len(keys), np.int64)
    n_read = 0
    lost: dict = {}
    files = [None] * len(keys)
    ifiles = [None] * len(keys)
    base = 0  # position in the file's decoded stream of the current part's first point
    try:
        source = source_for(ref, sources)
        for part, n in source.parts(ref.path, None):
            n_read += n
            for k, c in (part.lost or {}).items():
                lost[k] = lost.get(k, 0) + int(c)
            if not len(part):
                continue
            part_base, base = base, base + len(part)
            kept = None  # positions in the part of the points kept (None: all)
            nx, ny = part.x, part.y
            x, y, z = nx, ny, part.z
            if plan is not None:
                # only the points some window's reader would transform are transformed (any other
                # point may lie where the operation is undefined, and a direct read never touches it)
                near = np.zeros(len(part), bool)
                for b in nboxes:
                    near |= (nx >= b[0]) & (nx <= b[2]) & (ny >= b[1]) & (ny <= b[3])
                if not near.any():
                    continue
                kept = np.nonzero(near)[0]
                part = part.select(near)
                nx, ny = part.x.copy(), part.y.copy()
                x, y, z = apply_transform(plan, part.x, part.y, part.z)
            idx, starts = _assign(x, y, nx, ny, boxes, nboxes)
            arrays = {"x": x, "y": y, "z": z, "classification": part.classification,
                      "return_number": part.return_number, "number_of_returns": part.number_of_returns}
            for w in np.nonzero(np.diff(starts))[0]:
                sel = idx[starts[w]:starts[w + 1]]
                rec = np.empty(len(sel), RECORD)
                for f in FIELDS:
                    rec[f] = arrays[f][sel]
                if files[w] is None:
                    files[w] = open(os.path.join(folder, _block_name(keys[w])), "wb")
                files[w].write(rec.tobytes())
                if task.index:
                    if ifiles[w] is None:
                        ifiles[w] = open(os.path.join(folder, _index_name(keys[w])), "wb")
                    pos = (sel if kept is None else kept[sel]).astype("<i8") + part_base
                    ifiles[w].write(pos.tobytes())
                counts[w] += len(sel)
    except BaseException:
        for f in files + ifiles:
            if f is not None:
                f.close()
        shutil.rmtree(folder, ignore_errors=True)
        raise
    for f in files + ifiles:
        if f is not None:
            f.close()
    return {"ok": True, "dir": folder, "windows": keys, "index": bool(task.index), "counts": {k: int(c) for k, c in zip(keys, counts) if c},
            "points_read": int(n_read), "lost": lost, "seconds": time.perf_counter() - t0}


def _block_name(key: str) -> str:
    return f"{key}.pts"


def _index_name(key: str) -> str:
    return f"{key}.idx"


def run_bin(task: BinTask, mosaic_crs: str, transforms=()) -> dict:
    """:func:`bin_file` as a Dask task: never raises; a file that cannot be read gives
    ``{"ok": False, "path", "error", "error_type"}``."""
    try:
        return bin_file(task, mosaic_crs, transforms)
    except Exception as exc:  # noqa: BLE001 - the driver quarantines the file, the chunks go on without it
        return {"ok": False, "path": task.ref.path, "error": f"{type(exc).__name__}: {exc}",
                "error_type": type(exc).__name__}


def read_block(result: dict, key: str, path: str, contiguous: bool = True) -> FilePoints:
    """The points a bin task wrote for window ``key`` (``result``: what :func:`bin_file` returned);
    ``contiguous=False``: their fields as strided views of the records (for a caller that copies them
    anyway, as :func:`~workers.reader.read_chunk` concatenating the files does)."""
    n = int(result["counts"].get(key, 0))
    if n == 0:
        return FilePoints.empty()
    fn = os.path.join(result["dir"], _block_name(key))
    try:
        rec = np.fromfile(fn, RECORD)
    except OSError as exc:
        raise UnreadableFileError(path, f"its scratch block {fn} cannot be read: {exc}") from exc
    if len(rec) != n:
        raise UnreadableFileError(path, f"its scratch block {fn} holds {len(rec)} points, {n} were written")
    return FilePoints(*((np.ascontiguousarray(rec[f]) if contiguous else rec[f]) for f in FIELDS))


def read_positions(result: dict, key: str, n: int) -> np.ndarray | None:
    """The positions in the file of the ``n`` points of window ``key``'s block (None when the bin
    task wrote none, or they cannot be read: those points are then not identified)."""
    if not result.get("index"):
        return None
    if n == 0:
        return np.empty(0, np.int64)
    try:
        pos = np.fromfile(os.path.join(result["dir"], _index_name(key)), "<i8")
    except OSError:
        return None
    return pos if len(pos) == n else None


def drop_block(result: dict, key: str) -> None:
    """Remove window ``key``'s block (once its chunk is written)."""
    if result and result.get("counts", {}).get(key):
        for name in (_block_name(key), _index_name(key)):
            try:
                os.remove(os.path.join(result["dir"], name))
            except FileNotFoundError:
                pass


def block_bytes(result: dict, keys=None) -> int:
    """Bytes of the blocks of ``keys`` (default: all) of a bin result."""
    counts = (result or {}).get("counts", {})
    return RECORD.itemsize * sum(c for k, c in counts.items() if keys is None or k in keys)
