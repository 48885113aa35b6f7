"""What a LAS/LAZ header promises, checked before any point is decoded, and a file's content fingerprint.

:func:`header_problems` (scales, offsets, bounds: can the header's integers hold its own
bounds?) and :func:`storage_problems` (does the file hold the points the header claims: the
record bytes of a LAS file, the chunk table of a LAZ file) are the scan's cheap checks; the
point sources run them again before decoding (a catalogue may predate them). Each returns the
reasons, in words, that quarantine the file.

:func:`content_fingerprint` identifies a file's *points*, not its name or header dates: see
its docstring for what "content" is and why sampling it is enough to find candidates.
"""
from __future__ import annotations

import hashlib
import math
import os
import struct

from pointmill.errors import UnreadableFileError

__all__ = ["vlr_table_problems", "header_problems", "storage_problems", "check_laz_chunk_table", "content_fingerprint",
           "content_hash", "MAX_COORDINATE"]

_INT32 = (-(2 ** 31), 2 ** 31 - 1)
#: no CRS puts a place on Earth this far from its origin (projected metres are < 4e7, US feet < 1.4e8)
MAX_COORDINATE = 1e9
_SAMPLE_EDGE = 65536  # bytes hashed at each end of the point data
_SAMPLE_BLOCKS = 16  # blocks sampled in between
_SAMPLE_BLOCK = 4096


def vlr_table_problems(path, size: int | None = None) -> list[str]:
    """Why the raw header's VLR counts cannot be true (empty: they can), read before laspy parses it.

    laspy reads as many VLRs (54-byte headers at least) and, in LAS 1.4, EVLRs (60 bytes at
    least) as the header counts, past the end of the file: a count of 10⁹ in a 300-byte file
    made it build empty records for minutes, using up tens of GB, before failing.
    """
    size = os.path.getsize(path) if size is None else int(size)
    with open(path, "rb") as f:
        raw = f.read(375)
    if len(raw) < 104 or raw[:4] != b"LASF":
        return []  # laspy says what is wrong with it
    header_size, = struct.unpack_from("<H", raw, 94)
    n_vlrs, = struct.unpack_from("<I", raw, 100)
    out = []
    if n_vlrs and n_vlrs * 54 > size - header_size:
        out.append(f"the header counts {n_vlrs} VLRs, but the {size}-byte file has room for "
                   f"{max(0, size - header_size) // 54} after its {header_size}-byte header")
    if raw[25] >= 4 and len(raw) >= 247:
        start, n_evlrs = struct.unpack_from("<QI", raw, 235)
        if n_evlrs and n_evlrs * 60 > size - min(start, size):
            out.append(f"the header counts {n_evlrs} EVLRs from byte {start}, but the file ends at byte {size}")
    return out


def header_problems(header) -> list[str]:
    """Why the header's scales, offsets and bounds cannot describe real points (empty: they can).

    A zero or non-finite scale, a non-finite offset or bound, inverted bounds, bounds that the
    32-bit integer records cannot reach from the offset (an x offset of 1e12 with bounds near
    500000), and coordinates farther out than any place on Earth (:data:`MAX_COORDINATE`).
    """
    out = []
    scales, offsets = [float(v) for v in header.scales], [float(v) for v in header.offsets]
    mins, maxs = [float(v) for v in header.mins], [float(v) for v in header.maxs]
    for k, axis in enumerate("xyz"):
        s, o = scales[k], offsets[k]
        if not math.isfinite(s) or s == 0:
            out.append(f"{axis} scale is {s:g}: the points' {axis} cannot be decoded")
        if not math.isfinite(o):
            out.append(f"{axis} offset is {o:g}: every decoded {axis} would be {o:g}")
    if out:
        return out
    if not all(math.isfinite(v) for v in mins + maxs):
        return [f"header bounds are not finite: min {mins}, max {maxs}"]
    if int(header.point_count) == 0:
        return out
    for k, axis in enumerate("xyz"):
        s, o = scales[k], offsets[k]
        if mins[k] > maxs[k]:
            out.append(f"header bounds are inverted: {axis} min {mins[k]:.10g} > max {maxs[k]:.10g}")
            continue
        lo, hi = sorted((o + s * _INT32[0], o + s * _INT32[1]))
        tol = abs(s)
        if mins[k] < lo - tol or maxs[k] > hi + tol:
            out.append(f"{axis} offset {o:.10g} with scale {s:g} can only encode {axis} in {lo:.10g}..{hi:.10g}, "
                       f"but the header's bounds are {mins[k]:.10g}..{maxs[k]:.10g}: no point can lie where the "
                       f"header says")
        elif axis != "z" and max(abs(mins[k]), abs(maxs[k])) > MAX_COORDINATE:
            out.append(f"{axis} reaches {max(abs(mins[k]), abs(maxs[k])):.6g}, farther from the origin than any "
                       f"place on Earth in any CRS")
    return out


def _points_end(header, size: int) -> int:
    """Where the point records (and, for LAZ, the chunk table) end: the first EVLR, or the end of the file."""
    start = int(header.offset_to_point_data)
    evlr = int(getattr(header, "start_of_first_evlr", 0) or 0)
    if int(getattr(header, "number_of_evlrs", 0) or 0) > 0 and start < evlr <= size:
        return evlr
    return size


def storage_problems(path, header, size: int | None = None) -> list[str]:
    """Why the file cannot hold the points its header claims (empty: it can).

    An uncompressed file needs ``point count × record length`` bytes after the header; a LAZ
    file a chunk table inside the file whose chunks cover exactly the compressed bytes and
    the header's point count (:func:`check_laz_chunk_table`).
    """
    size = os.path.getsize(path) if size is None else int(size)
    n = int(header.point_count)
    start = int(header.offset_to_point_data)
    if start > size:
        return [f"truncated: the points should start at byte {start:,}, the file has {size:,} bytes"]
    if n == 0:
        return []
    if header.are_points_compressed:
        try:
            check_laz_chunk_table(path, header, size)
        except UnreadableFileError as exc:
            return [exc.reason]
        return []
    rec = int(header.point_format.size)
    whole = (_points_end(header, size) - start) // rec if rec > 0 else 0
    if whole < n:
        return [f"the header claims {n:,} points but the file holds {whole:,} whole point records "
                f"({rec} bytes each): truncated, or a wrong point count"]
    return []


def _laszip_vlr(header):
    for v in header.vlrs:
        if getattr(v, "user_id", "") == "laszip encoded" and getattr(v, "record_id", None) == 22204:
            return v
    return None


def check_laz_chunk_table(path, header, size: int | None = None) -> None:
    """Refuse a LAZ file whose chunk table is implausible or does not match the file, before the decoder sees it.

    A garbled chunk table can make the native decoder try to allocate tens of GB and abort
    the whole worker process, which no Python exception handler can catch. A truncated file
    loses its table; a header claiming more points than were written disagrees with it.
    Raises :class:`~pointmill.errors.UnreadableFileError` naming the file.
    """
    path = os.fspath(path)
    size = os.path.getsize(path) if size is None else int(size)
    start = int(header.offset_to_point_data)
    n_points = int(header.point_count)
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
            raise UnreadableFileError(path, f"corrupt or truncated LAZ: chunk table offset {table} outside the file "
                                            f"({size} bytes)")
        f.seek(table)
        version, n_chunks = struct.unpack("<II", f.read(8))
        if version != 0 or n_chunks < 1 or n_chunks > max(1, n_points):
            raise UnreadableFileError(path, f"corrupt LAZ: chunk table says {n_chunks} chunks (version {version}) "
                                            f"for {n_points} points")
        got = _read_table(f, table, header, path)
    if got is None:  # no lazrs to decode the table with: the cheap checks above only
        return
    entries, variable, cs = got
    nbytes = sum(int(b) for _, b in entries)
    if start + 8 + nbytes != table:
        raise UnreadableFileError(path, f"corrupt LAZ: its chunk table covers {nbytes:,} bytes of points, the file "
                                        f"holds {table - start - 8:,}")
    if variable:  # each chunk's point count is in the table
        held = sum(int(p) for p, _ in entries)
        ok = held == n_points
    else:  # every chunk holds chunk_size points but the last
        held = cs * len(entries)
        ok = cs > 0 and cs * (len(entries) - 1) < n_points <= held
    if not ok:
        raise UnreadableFileError(path, f"the header claims {n_points:,} points but the LAZ chunk table holds "
                                        f"{'' if variable else 'at most '}{held:,} ({len(entries)} chunk{'s' * (len(entries) != 1)}): "
                                        f"truncated, or a wrong point count")


def _read_table(f, table: int, header, path):
    """([(points, bytes)] of each chunk, variable-size chunks?, chunk size) from lazrs, or None
    without lazrs or a LASzip VLR."""
    try:
        import lazrs
    except ImportError:  # pragma: no cover - lazrs is a dependency (laspy[lazrs])
        return None
    vlr = _laszip_vlr(header)
    if vlr is None:
        return None
    data = vlr.record_data_bytes() if callable(getattr(vlr, "record_data_bytes", None)) else vlr.record_data
    f.seek(table)
    try:
        lv = lazrs.LazVlr(bytes(data))
        entries = [tuple(e) for e in lazrs.read_chunk_table_only(f, lv)]
        return entries, bool(lv.uses_variable_size_chunks()), int(lv.chunk_size())
    except Exception as exc:  # noqa: BLE001 - lazrs raises its own error type
        raise UnreadableFileError(path, f"corrupt LAZ chunk table: {exc}") from None


def _content_region(header, size: int) -> tuple[int, int]:
    """Byte range of a file's point records: after the header and VLRs (and, for LAZ, after the
    8-byte chunk-table offset, an absolute position that moves with the VLRs), up to the EVLRs."""
    start = int(header.offset_to_point_data) + (8 if header.are_points_compressed else 0)
    return start, max(start, _points_end(header, size))


def _content_key(header) -> bytes:
    s = [float(v) for v in header.scales]
    o = [float(v) for v in header.offsets]
    return (f"{int(header.point_format.id)}:{int(header.point_format.size)}:{int(header.point_count)}:"
            f"{s!r}:{o!r}:{int(bool(header.are_points_compressed))}").encode()


def content_fingerprint(path, header, size: int | None = None) -> str:
    """A cheap fingerprint of a file's points: the same for two copies, whatever their names,
    header dates, software strings or VLRs (CRS tags included).

    *Content* is the point records: their format, count, scales and offsets, and the bytes of
    the records themselves (compressed as they are, for LAZ). Hashing every byte of every file
    would make a scan read the whole archive; this hashes the first and last 64 KiB of the
    records and 16 blocks of 4 KiB spread evenly between them (at most 192 KiB per file). Two
    files with the same fingerprint are only *candidates*: :func:`content_hash` of the whole
    records confirms them before one is set aside, so a false match costs a read, never data.
    Re-encoded copies (LAS ↔ LAZ, another LASzip version) are not exact duplicates and differ.
    """
    path = os.fspath(path)
    size = os.path.getsize(path) if size is None else int(size)
    a, b = _content_region(header, size)
    h = hashlib.sha1(_content_key(header))
    n = b - a
    with open(path, "rb") as f:
        if n <= 2 * _SAMPLE_EDGE + _SAMPLE_BLOCKS * _SAMPLE_BLOCK:
            f.seek(a)
            h.update(f.read(n))
        else:
            f.seek(a)
            h.update(f.read(_SAMPLE_EDGE))
            inner = n - 2 * _SAMPLE_EDGE - _SAMPLE_BLOCK
            for i in range(_SAMPLE_BLOCKS):
                f.seek(a + _SAMPLE_EDGE + inner * i // max(1, _SAMPLE_BLOCKS - 1))
                h.update(f.read(_SAMPLE_BLOCK))
            f.seek(b - _SAMPLE_EDGE)
            h.update(f.read(_SAMPLE_EDGE))
    return h.hexdigest()


def content_hash(path, header=None, size: int | None = None) -> str:
    """SHA-1 of every byte of a file's point records (with :func:`content_fingerprint`'s key), streamed."""
    import laspy

    path = os.fspath(path)
    if header is None:
        with laspy.open(path) as r:
            header = r.header
    size = os.path.getsize(path) if size is None else int(size)
    a, b = _content_region(header, size)
    h = hashlib.sha1(_content_key(header))
    with open(path, "rb") as f:
        f.seek(a)
        left = b - a
        while left > 0:
            block = f.read(min(left, 1 << 22))
            if not block:
                break
            h.update(block)
            left -= len(block)
    return h.hexdigest()
