"""A COPC 1.0 writer for tests and benchmarks (laspy only reads COPC)."""
from __future__ import annotations

import laspy
import numpy as np

_ENTRY = "<4iQii"  # hierarchy entry: d, x, y, z, offset, byte size, point count


def _fill_ancestors(keys, depth: int) -> None:
    """Make every ancestor of an occupied node occupied: readers walk the octree from the root and
    never reach a node whose parent is missing. One point of the fullest child moves up into each
    empty parent (it lies inside the parent's cube); repeated until nothing is orphaned.
    ``keys`` = [level, ix, iy, iz] arrays, modified in place."""
    level, ix, iy, iz = keys

    def code(a, b, c):
        return (a.astype(np.int64) << 42) | (b.astype(np.int64) << 21) | c.astype(np.int64)

    for _ in range(4 * depth + 4):
        moved = False
        for d in range(depth, 0, -1):
            child = np.nonzero(level == d)[0]
            if not len(child):
                continue
            pcode = code(ix[child] >> 1, iy[child] >> 1, iz[child] >> 1)
            at_parent = np.nonzero(level == d - 1)[0]
            occupied = np.unique(code(ix[at_parent], iy[at_parent], iz[at_parent]))
            missing = np.nonzero(~np.isin(pcode, occupied))[0]
            if not len(missing):
                continue
            ccode = code(ix[child[missing]], iy[child[missing]], iz[child[missing]])
            _, inv, cnt = np.unique(ccode, return_inverse=True, return_counts=True)
            order = np.lexsort((-cnt[inv], pcode[missing]))  # per parent, points of its fullest child first
            pm = pcode[missing][order]
            first = order[np.r_[True, pm[1:] != pm[:-1]]]
            move = child[missing[first]]
            level[move] = d - 1
            ix[move] >>= 1
            iy[move] >>= 1
            iz[move] >>= 1
            moved = True
        if not moved:
            return
    raise RuntimeError("could not make the COPC octree connected")


def write_copc(path, x, y, z, classification=None, *, crs=None, node_points: int = 20000,
               scale: float = 0.01, seed: int = 0) -> dict:
    """Write points as a COPC 1.0 file (LAS 1.4, point format 6, one octree hierarchy page).

    Points are spread over octree levels so that each level is about 4x denser than the one above
    (airborne data is 2.5-D) and leaves hold about ``node_points`` points; every node is one
    variable-size LAZ chunk, as the COPC specification requires. Returns ``{"nodes", "depth",
    "file_size"}``.
    """
    import struct

    import lazrs
    import pyproj

    x, y, z = (np.asarray(a, dtype=np.float64) for a in (x, y, z))
    n = len(x)
    if n == 0:
        raise ValueError("write_copc needs at least one point")
    offsets = np.floor(np.array([x.min(), y.min(), z.min()]) / 1000.0) * 1000.0
    # coordinates as they will be stored, so header bounds and octree keys match what readers decode
    x, y, z = (np.round((a - o) / scale) * scale + o for a, o in zip((x, y, z), offsets))
    mins = np.array([x.min(), y.min(), z.min()])
    maxs = np.array([x.max(), y.max(), z.max()])
    centre = (mins + maxs) / 2
    half = float(max(maxs - mins)) / 2 + 1.0
    depth = max(0, int(np.ceil(np.log(max(n / node_points, 1.0)) / np.log(4.0))))
    w = 4.0 ** np.arange(depth + 1)
    counts = np.floor(w / w.sum() * n).astype(np.int64)
    counts[-1] += n - counts.sum()
    level = np.repeat(np.arange(depth + 1), counts)
    rng = np.random.default_rng(seed)
    level = level[rng.permutation(n)]
    origin = centre - half
    cells = (2 ** level).astype(np.float64)
    keys = [level]
    for a, o in zip((x, y, z), origin):
        keys.append(np.clip(np.floor((a - o) / (2 * half) * cells), 0, cells - 1).astype(np.int64))
    _fill_ancestors(keys, depth)
    order = np.lexsort((keys[3], keys[2], keys[1], keys[0]))
    k = np.stack(keys, axis=1)[order]
    bounds_idx = np.r_[0, np.nonzero(np.any(np.diff(k, axis=0) != 0, axis=1))[0] + 1, n]

    h = laspy.LasHeader(point_format=6, version="1.4")
    h.scales = np.array([scale, scale, scale])
    h.offsets = offsets
    if crs is not None:
        h.add_crs(pyproj.CRS.from_user_input(crs))
    rec = laspy.ScaleAwarePointRecord.zeros(n, header=h)
    rec.x = x[order]
    rec.y = y[order]
    rec.z = z[order]
    rec.return_number = np.ones(n, np.uint8)
    rec.number_of_returns = np.ones(n, np.uint8)
    if classification is not None:
        rec.classification = np.asarray(classification, np.uint8)[order]
    raw = np.frombuffer(rec.array.tobytes(), np.uint8)
    psize = h.point_format.size

    laz_vlr = lazrs.LazVlr.new_for_compression(6, 0, True)
    info = laspy.VLR("copc", 1, "copc info", b"\0" * 160)
    h.vlrs.insert(0, info)
    h.vlrs.append(laspy.vlrs.known.LasZipVlr(laz_vlr.record_data()))
    h.are_points_compressed = True
    h.point_count = n
    h.number_of_points_by_return = np.array([n] + [0] * 14)
    h.mins, h.maxs = mins, maxs
    h.number_of_evlrs = 1
    with open(path, "w+b") as f:
        h.write_to(f)
        start = h.offset_to_point_data
        comp = lazrs.LasZipCompressor(f, laz_vlr)
        for s, e in zip(bounds_idx[:-1], bounds_idx[1:]):
            comp.compress_many(raw[s * psize:e * psize])
            comp.finish_current_chunk()
        comp.done()
        f.seek(start)
        table = lazrs.read_chunk_table(f, laz_vlr)
        f.seek(0, 2)
        evlr_start = f.tell()
        entries = []
        off = start + 8
        for (s, e), (cnt, nbytes) in zip(zip(bounds_idx[:-1], bounds_idx[1:]), table):
            if cnt != e - s:
                raise RuntimeError(f"chunk table mismatch: {cnt} != {e - s}")
            d, ix, iy, iz = (int(v) for v in k[s])
            entries.append(struct.pack(_ENTRY, d, ix, iy, iz, off, int(nbytes), int(cnt)))
            off += int(nbytes)
        page = b"".join(entries)
        f.write(struct.pack("<H16sHQ32s", 0, b"copc", 1000, len(page), b"EPT hierarchy"))
        f.write(page)
        info.record_data = struct.pack("<3dddQQdd11Q", *centre, half, 2 * half / 128, evlr_start + 60, len(page),
                                       0.0, 0.0, *([0] * 11))
        h.start_of_first_evlr = evlr_start
        f.seek(0)
        h.write_to(f, ensure_same_size=True)
        size = f.seek(0, 2)
    return {"nodes": len(entries), "depth": depth, "file_size": size}
