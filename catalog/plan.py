"""Chunk planning: which files feed which buffered tile.

Every usable file's footprint is carried into the mosaic CRS with densified edges (a
straight edge in one projection is a curve in another; corners alone under-cover), then
each file is expanded to the range of tiles whose *buffered* box it meets. The pairs are
sorted by tile and streamed out one chunk at a time, so a job of 10^6 chunks never holds
more than flat integer arrays in memory.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

from .db import Catalog, FileRecord
from .errors import CatalogError
from .grid import MosaicLayout


@dataclass(frozen=True)
class FileRef:
    """What a worker needs to read one file's share of a chunk."""

    id: int
    path: str
    crs_wkt: str
    bounds: tuple[float, float, float, float, float, float]  # native xmin, ymin, zmin, xmax, ymax, zmax
    is_copc: bool
    fingerprint: str
    point_count: int


@dataclass(frozen=True)
class ChunkTask:
    """One buffered tile and the files that feed it. Picklable; ``key`` is stable.

    ``split`` > 1: the tile is processed in ``split`` × ``split`` sub-windows (each with the full
    buffer; see :meth:`windows`), so that no window holds more points than a worker's memory
    allows; the tile is still written once, by this one task. Their edges fall on whole multiples
    of ``quantum`` (see :func:`tile_windows`).
    """

    ti: int
    tj: int
    tile_bounds: tuple[float, float, float, float]
    bounds: tuple[float, float, float, float]
    files: tuple[FileRef, ...]
    split: int = 1
    quantum: float = 0.0
    points: float = 0.0  # the points it is expected to read (the plan's estimate; scheduling only)

    @property
    def key(self) -> str:
        return f"t_{self.ti}_{self.tj}"

    def windows(self) -> list[tuple[str, tuple, tuple, tuple[int, int]]]:
        """(key, buffered box, box, (column, row from the south)) of each window the tile is processed in."""
        return tile_windows(self.ti, self.tj, self.tile_bounds[2] - self.tile_bounds[0],
                            self.bounds[2] - self.tile_bounds[2], self.split, self.quantum)

    @property
    def fingerprint(self) -> str:
        """Changes whenever any input file, or the CRS assigned to it, changes."""
        h = hashlib.sha1()
        for f in sorted(self.files, key=lambda f: f.path):
            h.update(f"{f.path}|{f.fingerprint}|{hashlib.sha1(f.crs_wkt.encode()).hexdigest()}\n".encode())
        return h.hexdigest()


def tile_windows(ti: int, tj: int, tile: float, buffer: float, split: int = 1, quantum: float = 0.0):
    """The windows tile (ti, tj) is processed in: the tile itself, or ``split`` × ``split`` sub-windows,
    each buffered by ``buffer``: of side tile / split when ``split`` divides the tile's ``quantum``s
    (or without a quantum), else with edges at whole multiples of ``quantum`` (sides differing by one
    quantum at most). Every reader of a window (direct or from the scratch store) uses these very
    floats, so that their box tests agree to the last bit."""
    t, b = float(tile), float(buffer)
    x0, y0 = ti * t, tj * t
    if split <= 1:
        x1, y1 = (ti + 1) * t, (tj + 1) * t
        return [(f"t_{ti}_{tj}", (x0 - b, y0 - b, x1 + b, y1 + b), (x0, y0, x1, y1), (0, 0))]
    nq = int(round(t / quantum)) if quantum > 0 else 0
    if nq and nq % split:
        q = float(quantum)
        ex = [x0 + q * ((a * nq) // split) for a in range(split)] + [(ti + 1) * t]
        ey = [y0 + q * ((c * nq) // split) for c in range(split)] + [(tj + 1) * t]
    else:
        s = t / split
        ex = [x0 + a * s for a in range(split)] + [(ti + 1) * t]
        ey = [y0 + c * s for c in range(split)] + [(tj + 1) * t]
    out = []
    for c in range(split):
        for a in range(split):
            sx0, sy0, sx1, sy1 = ex[a], ey[c], ex[a + 1], ey[c + 1]
            out.append((f"t_{ti}_{tj}_s{a}_{c}", (sx0 - b, sy0 - b, sx1 + b, sy1 + b), (sx0, sy0, sx1, sy1), (a, c)))
    return out


def split_for(points: float, tile: float, buffer: float, limit: float, quantum: float) -> int:
    """The smallest k such that each of the k × k sub-windows of a chunk reading ``points`` (spread
    evenly over the buffered tile) reads at most ``limit`` points, the sub-windows' edges falling on
    whole multiples of ``quantum`` (every cell a stage bins on; :func:`tile_windows`), so that the
    widest is ceil(n / k) quanta for a tile of n. When none is small enough (the buffer alone holds
    more), the smallest k whose sub-windows read at most twice the buffer's floor (2·buffer)², since
    finer ones would save little memory for much more reading. 1 when the chunk is within the limit."""
    if not limit or points <= limit:
        return 1
    t, b = float(tile), float(buffer)
    n = int(round(t / quantum)) if quantum > 0 else 1
    if n < 2 or abs(n * quantum - t) > 1e-6 * t:
        return 1
    density = points / (t + 2 * b) ** 2
    side = {k: -(-n // k) * quantum for k in range(2, n + 1)}  # the widest sub-window's side
    for k, w in side.items():
        if density * (w + 2 * b) ** 2 <= limit:
            return k
    for k, w in side.items():
        if (w + 2 * b) ** 2 <= 2 * (2 * b) ** 2:
            return k
    return n


def file_boxes_in(records: Sequence[FileRecord], dst_crs: str, densify: int = 21) -> np.ndarray:
    """(n, 4) boxes of the files' footprints in ``dst_crs``, edges densified; vectorised per source CRS."""
    from pyproj import CRS, Transformer

    out = np.full((len(records), 4), np.nan)
    dst = CRS.from_user_input(dst_crs)
    by_crs: dict[str, list[int]] = {}
    for i, r in enumerate(records):
        by_crs.setdefault(r.effective_crs, []).append(i)
    t = np.linspace(0.0, 1.0, densify)
    for wkt, idx in by_crs.items():
        idx = np.asarray(idx)
        b = np.array([records[i].bounds2d for i in idx], dtype=np.float64)  # xmin ymin xmax ymax
        src = CRS.from_user_input(wkt)
        if src == dst or _same_horizontal(src, dst):
            out[idx] = b
            continue
        x0, y0, x1, y1 = (b[:, k:k + 1] for k in range(4))
        # perimeter samples: 4 edges × densify points per file
        xs = np.hstack([x0 + (x1 - x0) * t, np.broadcast_to(x1, (len(idx), densify)),
                        x1 - (x1 - x0) * t, np.broadcast_to(x0, (len(idx), densify))])
        ys = np.hstack([np.broadcast_to(y0, (len(idx), densify)), y0 + (y1 - y0) * t,
                        np.broadcast_to(y1, (len(idx), densify)), y1 - (y1 - y0) * t])
        tr = Transformer.from_crs(_horizontal(src), _horizontal(dst), always_xy=True)
        tx, ty = tr.transform(xs.ravel(), ys.ravel())
        tx = np.asarray(tx).reshape(xs.shape)
        ty = np.asarray(ty).reshape(ys.shape)
        out[idx, 0] = tx.min(axis=1)
        out[idx, 1] = ty.min(axis=1)
        out[idx, 2] = tx.max(axis=1)
        out[idx, 3] = ty.max(axis=1)
    return out


def _horizontal(crs):
    return crs.sub_crs_list[0] if crs.is_compound else crs


def _same_horizontal(a, b) -> bool:
    return _horizontal(a) == _horizontal(b)


def _tile_ranges(boxes: np.ndarray, layout: MosaicLayout, buffer: float):
    """Per box (n, 4; mosaic CRS): the first tile (ti0, tj0) and the counts (nx, ny) of the tiles of
    ``layout`` whose buffered box it meets; counts are 0 when it meets none."""
    t = layout.grid.tile
    b = float(buffer)
    ti0 = np.maximum(np.floor((boxes[:, 0] - b) / t).astype(np.int64), layout.ti0)
    ti1 = np.minimum(np.ceil((boxes[:, 2] + b) / t).astype(np.int64) - 1, layout.ti1)
    tj0 = np.maximum(np.floor((boxes[:, 1] - b) / t).astype(np.int64), layout.tj0)
    tj1 = np.minimum(np.ceil((boxes[:, 3] + b) / t).astype(np.int64) - 1, layout.tj1)
    return ti0, tj0, np.maximum(ti1 - ti0 + 1, 0), np.maximum(tj1 - tj0 + 1, 0)


def tiles_meeting(boxes: np.ndarray, layout: MosaicLayout, buffer: float) -> set[tuple[int, int]]:
    """Tiles of ``layout`` whose buffered box meets any of ``boxes`` (n, 4; mosaic CRS; NaN rows ignored).

    The same rule :class:`Plan` uses to feed files to chunks, so a changed footprint marks
    exactly the chunks that read it.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    boxes = boxes[np.isfinite(boxes).all(axis=1)]
    out: set[tuple[int, int]] = set()
    for i0, j0, nx, ny in zip(*_tile_ranges(boxes, layout, buffer)):
        out.update((int(i0) + a, int(j0) + c) for a in range(nx) for c in range(ny))
    return out


class Plan:
    """The chunks of a job over ``layout``: ``total`` and a streamed ``tasks()``."""

    def __init__(self, records: list[FileRecord], boxes: np.ndarray, layout: MosaicLayout, buffer: float,
                 only_tiles: set[tuple[int, int]] | None = None,
                 empty_tiles: set[tuple[int, int]] | None = None):
        """``only_tiles`` restricts the plan to those tiles; ``empty_tiles`` (tiles of the layout)
        are planned even when no file feeds them, as zero-file chunks that write empty (NaN)
        tiles: an incremental job must overwrite a tile whose last file was removed."""
        self.records = records
        self.layout = layout
        self.buffer = float(buffer)
        self._boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        ok = np.isfinite(boxes).all(axis=1)
        fi = np.nonzero(ok)[0]
        ti0, tj0, nx, ny = _tile_ranges(boxes[ok], layout, self.buffer)
        n = nx * ny
        keep = n > 0
        fi, ti0, tj0, nx, ny, n = fi[keep], ti0[keep], tj0[keep], nx[keep], ny[keep], n[keep]
        # expand every file to its tiles without a Python loop over pairs
        rep = np.repeat(np.arange(len(fi)), n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        pti = ti0[rep] + k % nx[rep]
        ptj = tj0[rep] + k // nx[rep]
        width = layout.ti1 - layout.ti0 + 1
        tile_id = (ptj - layout.tj0) * width + (pti - layout.ti0)
        file_idx = fi[rep]
        if only_tiles is not None:
            sel = np.isin(tile_id, self._tile_ids(only_tiles, layout, width))
            tile_id, file_idx = tile_id[sel], file_idx[sel]
        if empty_tiles:
            wanted = self._tile_ids(empty_tiles, layout, width)
            if only_tiles is not None:
                wanted = wanted[np.isin(wanted, self._tile_ids(only_tiles, layout, width))]
            missing = np.setdiff1d(wanted, tile_id)
            tile_id = np.r_[tile_id, missing]
            file_idx = np.r_[file_idx, np.full(len(missing), -1, np.int64)]  # -1: no file
        order = np.lexsort((file_idx, tile_id))
        self._tile_id = tile_id[order]
        self._file_idx = file_idx[order]
        self._width = width
        self.chunk_points = 0.0  # see configure_split
        self.split_quantum = 0.0
        self._index()

    def _index(self):
        if len(self._tile_id):
            self._starts = np.r_[0, np.nonzero(np.diff(self._tile_id))[0] + 1]
        else:
            self._starts = np.zeros(0, np.int64)
        self._split = None
        self._by_file = None

    def configure_split(self, chunk_points: float, quantum: float) -> None:
        """Chunks estimated to read more than ``chunk_points`` points are split into sub-windows
        whose side is a whole multiple of ``quantum`` (see :func:`split_for`)."""
        self.chunk_points = float(chunk_points or 0)
        self.split_quantum = float(quantum or 0)
        self._split = None

    def _pair_points(self) -> np.ndarray:
        """Per (tile, file) pair: the file's points expected in the tile's buffered box."""
        sel = self._file_idx >= 0
        out = np.zeros(len(self._tile_id))
        if not sel.any():
            return out
        tid, fi = self._tile_id[sel], self._file_idx[sel]
        ti, tj = self._tile_ij(tid)
        t, b = self.layout.grid.tile, self.buffer
        fb = self._boxes[fi]
        w = np.clip(np.minimum(fb[:, 2], (ti + 1) * t + b) - np.maximum(fb[:, 0], ti * t - b), 0, None)
        h = np.clip(np.minimum(fb[:, 3], (tj + 1) * t + b) - np.maximum(fb[:, 1], tj * t - b), 0, None)
        area = (fb[:, 2] - fb[:, 0]) * (fb[:, 3] - fb[:, 1])
        frac = np.where(area > 0, (w * h) / np.where(area > 0, area, 1.0), 1.0)
        counts = np.array([max(0, r.point_count or 0) for r in self.records], np.float64)
        out[sel] = counts[fi] * np.clip(frac, 0, 1)
        return out

    def tile_points(self) -> np.ndarray:
        """Per planned chunk (in :meth:`tasks` order): the points it is expected to read."""
        if not len(self._starts):
            return np.zeros(0)
        return np.add.reduceat(self._pair_points(), self._starts)

    def splits(self) -> np.ndarray:
        """Per planned chunk (in :meth:`tasks` order): its ``split`` (1: the tile in one window)."""
        if self._split is None:
            t = self.layout.grid.tile
            self._split = np.array([split_for(p, t, self.buffer, self.chunk_points, self.split_quantum)
                                    for p in self.tile_points()], np.int64) if self.chunk_points else \
                np.ones(len(self._starts), np.int64)
        return self._split

    def file_windows(self, record_index: int) -> list[tuple[str, tuple]]:
        """(window key, buffered box) of every window of this plan that file ``records[record_index]``
        feeds: each chunk it feeds, or the sub-windows of a split chunk that its box meets."""
        if self._by_file is None:
            fi = self._file_idx
            order = np.argsort(fi, kind="stable")
            self._by_file = (order, np.searchsorted(fi[order], np.arange(len(self.records) + 1)))
        order, starts = self._by_file
        pairs = order[starts[record_index]:starts[record_index + 1]]
        chunk_of_pair = np.searchsorted(self._starts, pairs, side="right") - 1
        splits = self.splits()
        fb = self._boxes[record_index]
        t = self.layout.grid.tile
        out = []
        for p, c in zip(pairs, chunk_of_pair):
            ti, tj = self._tile_ij(self._tile_id[p:p + 1])
            for key, box, _, _ in tile_windows(int(ti[0]), int(tj[0]), t, self.buffer, int(splits[c]),
                                               self.split_quantum):
                if not (fb[2] < box[0] or fb[0] > box[2] or fb[3] < box[1] or fb[1] > box[3]):
                    out.append((key, box))
        return out

    def _tile_ij(self, tile_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.layout.ti0 + tile_ids % self._width, self.layout.tj0 + tile_ids // self._width

    def keep_meeting(self, geom, block: int = 100_000) -> None:
        """Keep only the chunks whose tile meets ``geom`` (a shapely geometry in the mosaic CRS).

        Vectorised over the planned tiles, a block at a time: a polygon over a national layout
        costs the chunks it plans, never one object per tile of its bounding box.
        """
        import shapely

        shapely.prepare(geom)
        ids = self._tile_id[self._starts]
        keep = np.zeros(len(ids), bool)
        t = self.layout.grid.tile
        for s in range(0, len(ids), block):
            ti, tj = self._tile_ij(ids[s:s + block])
            boxes = shapely.box(ti * t, tj * t, (ti + 1) * t, (tj + 1) * t)
            keep[s:s + block] = shapely.intersects(geom, boxes)
        sel = np.isin(self._tile_id, ids[keep])
        self._tile_id, self._file_idx = self._tile_id[sel], self._file_idx[sel]
        self._index()

    def max_points(self) -> tuple[float, str | None]:
        """The most points any chunk reads, estimated from each file's point count spread evenly over
        its box (mosaic CRS), and that chunk's key; (0, None) for a plan without files."""
        sel = self._file_idx >= 0
        if not sel.any():
            return 0.0, None
        tid, fi = self._tile_id[sel], self._file_idx[sel]
        ti, tj = self._tile_ij(tid)
        t, b = self.layout.grid.tile, self.buffer
        fb = self._boxes[fi]
        w = np.clip(np.minimum(fb[:, 2], (ti + 1) * t + b) - np.maximum(fb[:, 0], ti * t - b), 0, None)
        h = np.clip(np.minimum(fb[:, 3], (tj + 1) * t + b) - np.maximum(fb[:, 1], tj * t - b), 0, None)
        area = (fb[:, 2] - fb[:, 0]) * (fb[:, 3] - fb[:, 1])
        frac = np.where(area > 0, (w * h) / np.where(area > 0, area, 1.0), 1.0)
        counts = np.array([max(0, r.point_count or 0) for r in self.records], np.float64)
        pts = np.bincount(np.searchsorted(np.unique(tid), tid), weights=counts[fi] * np.clip(frac, 0, 1))
        k = int(np.argmax(pts))
        kti, ktj = self._tile_ij(np.unique(tid)[k:k + 1])
        return float(pts[k]), f"t_{int(kti[0])}_{int(ktj[0])}"

    @staticmethod
    def _tile_ids(tiles, layout: MosaicLayout, width: int) -> np.ndarray:
        """Flat ids of those ``tiles`` that lie in the layout, sorted."""
        inside = [(ti, tj) for ti, tj in tiles if layout.ti0 <= ti <= layout.ti1 and layout.tj0 <= tj <= layout.tj1]
        return np.array(sorted((tj - layout.tj0) * width + (ti - layout.ti0) for ti, tj in inside), dtype=np.int64)

    @property
    def total(self) -> int:
        return int(len(self._starts))

    def tile_keys(self) -> Iterator[tuple[int, int]]:
        for s in self._starts:
            tid = int(self._tile_id[s])
            yield self.layout.ti0 + tid % self._width, self.layout.tj0 + tid // self._width

    def tasks(self) -> Iterator[ChunkTask]:
        ends = np.r_[self._starts[1:], len(self._tile_id)]
        refs: dict[int, FileRef] = {}
        t = self.layout.grid.tile
        b = self.buffer
        splits = self.splits()
        points = self.tile_points()
        for k, (s, e) in enumerate(zip(self._starts, ends)):
            tid = int(self._tile_id[s])
            ti = self.layout.ti0 + tid % self._width
            tj = self.layout.tj0 + tid // self._width
            files = []
            for i in self._file_idx[s:e]:
                i = int(i)
                if i < 0:  # a requested tile no file feeds (see empty_tiles)
                    continue
                ref = refs.get(i)
                if ref is None:
                    r = self.records[i]
                    ref = FileRef(r.id, r.path, r.effective_crs, r.bounds, r.is_copc, r.fingerprint or "",
                                  r.point_count)
                files.append(ref)
            x0, y0, x1, y1 = ti * t, tj * t, (ti + 1) * t, (tj + 1) * t
            yield ChunkTask(ti, tj, (x0, y0, x1, y1), (x0 - b, y0 - b, x1 + b, y1 + b), tuple(files),
                            int(splits[k]), self.split_quantum if splits[k] > 1 else 0.0, float(points[k]))


def catalog_extent(catalog: Catalog, crs: str, exclude=()) -> tuple[float, float, float, float]:
    """Bounding box, in ``crs``, of every usable file of the catalogue (but those of ids ``exclude``)."""
    why = dict(exclude) if isinstance(exclude, dict) else {}
    exclude = set(exclude)
    records = [r for r in catalog.files("ok") if r.id not in exclude]
    if not records:
        if exclude:
            first = next(iter(why.values()), "")
            raise CatalogError(f"every usable file of {catalog.path} ({len(exclude)}) lies far outside the area "
                               f"of use of {crs}" + (f" ({first})" if first else "") + "; choose the mosaic CRS "
                               "(--crs, crs = ...) or check the files' CRS tags")
        raise CatalogError(f"catalogue {catalog.path} holds no usable file")
    boxes = file_boxes_in(records, crs)
    boxes = boxes[np.isfinite(boxes).all(axis=1)]
    if not len(boxes):
        raise CatalogError(f"no file of {catalog.path} can be placed in {crs}")
    return (float(boxes[:, 0].min()), float(boxes[:, 1].min()), float(boxes[:, 2].max()), float(boxes[:, 3].max()))


def plan_chunks(catalog: Catalog, layout: MosaicLayout, crs: str, buffer: float,
                only_tiles: set[tuple[int, int]] | None = None,
                empty_tiles: set[tuple[int, int]] | None = None, exclude=()) -> Plan:
    """Plan the chunks of ``layout``: candidate files from the R*Tree (but those of ids ``exclude``),
    exact boxes in ``crs``.

    ``only_tiles`` and ``empty_tiles``: see :class:`Plan`."""
    from pyproj import Transformer

    x0, y0, x1, y1 = layout.bounds
    b = buffer
    tr = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    lon0, lat0, lon1, lat1 = tr.transform_bounds(x0 - b, y0 - b, x1 + b, y1 + b, densify_pts=21)
    ids = set(catalog.query_lonlat((lon0, lat0, lon1, lat1))) - set(exclude)
    records = [catalog.get(i) for i in sorted(ids)]
    boxes = file_boxes_in(records, crs) if records else np.zeros((0, 4))
    return Plan(records, boxes, layout, buffer, only_tiles, empty_tiles)
