"""The catalogue database: SQLite (WAL) with an R*Tree index over file footprints.

Every file's bounds are kept twice: as written in its header (native CRS) and as a
densified lon/lat box in the R*Tree, so that files of many CRSs can be queried with one
box. All SQL of the catalogue lives in this module.
"""
from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from .errors import CatalogError

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS scans (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    started REAL NOT NULL, finished REAL,
    roots TEXT NOT NULL,
    added INTEGER DEFAULT 0, changed INTEGER DEFAULT 0, removed INTEGER DEFAULT 0,
    unchanged INTEGER DEFAULT 0, quarantined INTEGER DEFAULT 0
);
CREATE TABLE IF NOT EXISTS files (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    path TEXT NOT NULL UNIQUE,
    size INTEGER, mtime REAL, fingerprint TEXT,
    point_count INTEGER, point_format INTEGER, version TEXT,
    scale_x REAL, scale_y REAL, scale_z REAL,
    offset_x REAL, offset_y REAL, offset_z REAL,
    xmin REAL, ymin REAL, zmin REAL, xmax REAL, ymax REAL, zmax REAL,
    is_copc INTEGER DEFAULT 0,
    crs_wkt TEXT, crs_epsg INTEGER, crs_source TEXT, crs_unit TEXT,
    assigned_crs TEXT,
    status TEXT NOT NULL,              -- ok | quarantined | removed
    reason TEXT,
    warnings TEXT,
    added_scan INTEGER, changed_scan INTEGER, seen_scan INTEGER, removed_scan INTEGER,
    acquired_start REAL, acquired_end REAL, acquired_source TEXT,  -- from the header (catalog.scan.acquisition_dates)
    content_fp TEXT,                   -- sampled fingerprint of the point records (catalog.checks.content_fingerprint)
    content_sha TEXT,                  -- SHA-1 of all of them, computed only for files sharing a content_fp
    duplicate_of INTEGER               -- quarantined as an exact copy of this file's points
);
CREATE INDEX IF NOT EXISTS files_status ON files(status);
CREATE INDEX IF NOT EXISTS files_changed ON files(changed_scan);
CREATE VIRTUAL TABLE IF NOT EXISTS files_rtree USING rtree(id, lon_min, lon_max, lat_min, lat_max);
-- incremental updates: a file's state (footprint, CRS, status) as it was before scan_id replaced it
CREATE TABLE IF NOT EXISTS file_history (
    file_id INTEGER NOT NULL, scan_id INTEGER NOT NULL,
    path TEXT NOT NULL, status TEXT, crs TEXT, fingerprint TEXT,
    xmin REAL, ymin REAL, xmax REAL, ymax REAL,
    PRIMARY KEY (file_id, scan_id)
);
CREATE INDEX IF NOT EXISTS file_history_scan ON file_history(scan_id);
"""


@dataclass(frozen=True)
class FileRecord:
    id: int
    path: str
    size: int
    mtime: float
    fingerprint: str | None
    point_count: int
    point_format: int
    version: str
    scale: tuple[float, float, float]
    offset: tuple[float, float, float]
    bounds: tuple[float, float, float, float, float, float]  # xmin, ymin, zmin, xmax, ymax, zmax (native)
    is_copc: bool
    crs_wkt: str | None
    crs_epsg: int | None
    crs_source: str | None
    assigned_crs: str | None
    status: str
    reason: str | None
    warnings: tuple[str, ...]
    added_scan: int | None
    changed_scan: int | None
    removed_scan: int | None

    @property
    def bounds2d(self) -> tuple[float, float, float, float]:
        b = self.bounds
        return (b[0], b[1], b[3], b[4])

    @property
    def effective_crs(self) -> str | None:
        """The CRS the pipeline uses: an assignment wins over what the file says."""
        return self.assigned_crs or self.crs_wkt


@dataclass(frozen=True)
class Footprint:
    """Where a file's points lie (native bounds in its effective CRS) at one point of its history.

    ``current`` is the file as catalogued now; otherwise the state that scan ``scan_id``
    replaced (a changed file's old bounds, a removed file, a file before a CRS assignment).
    Has ``effective_crs`` and ``bounds2d`` like :class:`FileRecord`, so it goes straight into
    :func:`catalog.plan.file_boxes_in`.
    """

    path: str
    effective_crs: str
    bounds2d: tuple[float, float, float, float]
    scan_id: int
    current: bool


_COLS = ("id, path, size, mtime, fingerprint, point_count, point_format, version, scale_x, scale_y, scale_z, "
         "offset_x, offset_y, offset_z, xmin, ymin, zmin, xmax, ymax, zmax, is_copc, crs_wkt, crs_epsg, "
         "crs_source, assigned_crs, status, reason, warnings, added_scan, changed_scan, removed_scan")


def _record(row) -> FileRecord:
    return FileRecord(
        id=row[0], path=row[1], size=row[2], mtime=row[3], fingerprint=row[4],
        point_count=row[5] or 0, point_format=row[6] if row[6] is not None else -1, version=row[7] or "",
        scale=(row[8], row[9], row[10]), offset=(row[11], row[12], row[13]),
        bounds=(row[14], row[15], row[16], row[17], row[18], row[19]), is_copc=bool(row[20]),
        crs_wkt=row[21], crs_epsg=row[22], crs_source=row[23], assigned_crs=row[24], status=row[25],
        reason=row[26], warnings=tuple(json.loads(row[27] or "[]")), added_scan=row[28],
        changed_scan=row[29], removed_scan=row[30],
    )


class Catalog:
    """A catalogue of LiDAR files. Open with ``Catalog(path)``; use as a context manager."""

    def __init__(self, path: str | Path, *, readonly: bool = False):
        self.path = str(path)
        if readonly:
            if not Path(self.path).exists():
                raise CatalogError(f"catalogue {self.path} does not exist; create it with 'pointmill catalog scan'")
            uri = f"file:{Path(self.path).resolve()}?mode=ro"
            self.conn = sqlite3.connect(uri, uri=True, timeout=60, check_same_thread=False)
        else:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self.conn = sqlite3.connect(self.path, timeout=60, check_same_thread=False)
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=NORMAL")
            self.conn.executescript(_SCHEMA)
            self._migrate()
            self.conn.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            self.conn.commit()

    _ADDED_COLUMNS = (("acquired_start", "REAL"), ("acquired_end", "REAL"), ("acquired_source", "TEXT"),
                      ("content_fp", "TEXT"), ("content_sha", "TEXT"), ("duplicate_of", "INTEGER"))

    def _migrate(self):
        """Columns added since a catalogue was created (NULL until its files are rescanned)."""
        have = {r[1] for r in self.conn.execute("PRAGMA table_info(files)")}
        for name, typ in self._ADDED_COLUMNS:
            if name not in have:
                self.conn.execute(f"ALTER TABLE files ADD COLUMN {name} {typ}")

    def close(self):
        self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- scans --------------------------------------------------------------------
    def begin_scan(self, roots: Iterable[str]) -> int:
        cur = self.conn.execute("INSERT INTO scans(started, roots) VALUES (?, ?)",
                                (time.time(), json.dumps([str(r) for r in roots])))
        self.conn.commit()
        return cur.lastrowid

    def finish_scan(self, scan_id: int, counts: dict[str, int]):
        self.conn.execute(
            "UPDATE scans SET finished=?, added=?, changed=?, removed=?, unchanged=?, quarantined=? WHERE id=?",
            (time.time(), counts.get("added", 0), counts.get("changed", 0), counts.get("removed", 0),
             counts.get("unchanged", 0), counts.get("quarantined", 0), scan_id))
        self.conn.commit()

    def scans(self) -> list[dict]:
        rows = self.conn.execute(
            "SELECT id, started, finished, roots, added, changed, removed, unchanged, quarantined FROM scans ORDER BY id")
        keys = ("id", "started", "finished", "roots", "added", "changed", "removed", "unchanged", "quarantined")
        return [dict(zip(keys, r)) for r in rows]

    def latest_scan(self) -> int | None:
        row = self.conn.execute("SELECT max(id) FROM scans").fetchone()
        return row[0]

    # -- files --------------------------------------------------------------------
    def stat_index(self) -> dict[str, tuple[int, float, str]]:
        """path → (size, mtime, status) of every file not marked removed."""
        return {p: (s, m, st) for p, s, m, st in
                self.conn.execute("SELECT path, size, mtime, status FROM files WHERE status != 'removed'")}

    def crs_dependent_paths(self) -> set[str]:
        """Paths of the files (not removed, no CRS assigned) whose usable CRS depends on an ``--assume-crs``:
        those that took the assumed CRS, and those quarantined (maybe for want of one)."""
        return {p for (p,) in self.conn.execute(
            "SELECT path FROM files WHERE status != 'removed' AND (assigned_crs IS NULL OR assigned_crs = '') "
            "AND (crs_source = 'assumed' OR status = 'quarantined')")}

    # -- history (incremental updates) ----------------------------------------------
    def _snapshot(self, file_id: int, scan_id: int | None):
        """Remember file ``file_id``'s state before ``scan_id`` changes it (the first change per scan wins)."""
        if scan_id is None:
            return
        self.conn.execute(
            "INSERT OR IGNORE INTO file_history(file_id, scan_id, path, status, crs, fingerprint, xmin, ymin, xmax, ymax) "
            "SELECT id, ?, path, status, CASE WHEN assigned_crs IS NOT NULL AND assigned_crs != '' THEN assigned_crs "
            "ELSE crs_wkt END, fingerprint, xmin, ymin, xmax, ymax FROM files WHERE id=?", (scan_id, file_id))

    def footprints_since(self, scan_id: int) -> list[Footprint]:
        """Every footprint a change after ``scan_id`` touches: old and new.

        The current footprint of each usable file added, changed or re-assigned after the scan,
        and every usable state that a later scan replaced (a changed file's old bounds, a removed
        file's bounds, the footprint under a CRS later re-assigned). The union of their tiles is
        what an incremental job recomputes; intermediate states are included, so the answer is
        right for a mosaic built at any scan since ``scan_id``.
        """
        out = [Footprint(r.path, r.effective_crs, r.bounds2d, r.changed_scan or 0, True)
               for r in self.changed_since(scan_id) if r.status == "ok" and r.effective_crs]
        try:
            rows = self.conn.execute(
                "SELECT path, crs, xmin, ymin, xmax, ymax, scan_id FROM file_history "
                "WHERE scan_id > ? AND status = 'ok' AND crs IS NOT NULL AND crs != '' ORDER BY path, scan_id",
                (scan_id,)).fetchall()
        except sqlite3.OperationalError:  # a catalogue written before file_history existed, opened read-only
            rows = []
        out.extend(Footprint(p, crs, (x0, y0, x1, y1), sid, False) for p, crs, x0, y0, x1, y1, sid in rows
                   if None not in (x0, y0, x1, y1))
        return out

    def upsert(self, rec: dict, lonlat_box: tuple[float, float, float, float] | None, scan_id: int) -> str:
        """Insert or update one file's record. Returns 'added' or 'changed'."""
        row = self.conn.execute("SELECT id, status, fingerprint FROM files WHERE path=?", (rec["path"],)).fetchone()
        cols = ["size", "mtime", "fingerprint", "point_count", "point_format", "version", "scale_x", "scale_y",
                "scale_z", "offset_x", "offset_y", "offset_z", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax",
                "is_copc", "crs_wkt", "crs_epsg", "crs_source", "crs_unit", "status", "reason", "warnings",
                "acquired_start", "acquired_end", "acquired_source", "content_fp", "content_sha", "duplicate_of"]
        vals = [rec.get(c) for c in cols]  # content_sha, duplicate_of: None (decided again after the scan)
        vals[cols.index("warnings")] = json.dumps(list(rec.get("warnings") or []))
        if row is None:
            cur = self.conn.execute(
                f"INSERT INTO files(path, {', '.join(cols)}, added_scan, changed_scan, seen_scan) "
                f"VALUES (?, {', '.join('?' * len(cols))}, ?, ?, ?)",
                [rec["path"], *vals, scan_id, scan_id, scan_id])
            fid, kind = cur.lastrowid, "added"
        else:
            fid = row[0]
            kind = "added" if row[1] == "removed" else "changed"
            self._snapshot(fid, scan_id)
            self.conn.execute(
                f"UPDATE files SET {', '.join(c + '=?' for c in cols)}, changed_scan=?, seen_scan=?, removed_scan=NULL "
                f"WHERE id=?", [*vals, scan_id, scan_id, fid])
        self.conn.execute("DELETE FROM files_rtree WHERE id=?", (fid,))
        if lonlat_box is not None:
            lo0, la0, lo1, la1 = lonlat_box
            self.conn.execute("INSERT INTO files_rtree VALUES (?, ?, ?, ?, ?)", (fid, lo0, lo1, la0, la1))
        return kind

    def touch(self, paths: Iterable[str], scan_id: int):
        self.conn.executemany("UPDATE files SET seen_scan=? WHERE path=?", [(scan_id, p) for p in paths])

    def mark_removed(self, paths: Iterable[str], scan_id: int) -> int:
        paths = list(paths)
        for p in paths:
            row = self.conn.execute("SELECT id FROM files WHERE path=?", (p,)).fetchone()
            if row:
                self._snapshot(row[0], scan_id)
                self.conn.execute("DELETE FROM files_rtree WHERE id=?", (row[0],))
        self.conn.executemany(
            "UPDATE files SET status='removed', removed_scan=?, changed_scan=? WHERE path=?",
            [(scan_id, scan_id, p) for p in paths])
        return len(paths)

    def set_lonlat_box(self, file_id: int, box):
        self.conn.execute("DELETE FROM files_rtree WHERE id=?", (file_id,))
        if box is not None:
            self.conn.execute("INSERT INTO files_rtree VALUES (?, ?, ?, ?, ?)", (file_id, box[0], box[2], box[1], box[3]))

    def set_status(self, file_id: int, status: str, reason: str | None):
        self.conn.execute("UPDATE files SET status=?, reason=? WHERE id=?", (status, reason, file_id))

    def set_assigned_crs(self, file_id: int, crs: str | None, scan_id: int | None = None):
        self._snapshot(file_id, scan_id)
        self.conn.execute("UPDATE files SET assigned_crs=?, changed_scan=COALESCE(?, changed_scan) WHERE id=?",
                          (crs, scan_id, file_id))

    def commit(self):
        self.conn.commit()

    def files(self, status: str | None = "ok") -> Iterator[FileRecord]:
        if status is None:
            rows = self.conn.execute(f"SELECT {_COLS} FROM files ORDER BY path")
        else:
            rows = self.conn.execute(f"SELECT {_COLS} FROM files WHERE status=? ORDER BY path", (status,))
        for r in rows:
            yield _record(r)

    def get(self, file_id: int) -> FileRecord:
        row = self.conn.execute(f"SELECT {_COLS} FROM files WHERE id=?", (file_id,)).fetchone()
        if row is None:
            raise CatalogError(f"no file with id {file_id} in {self.path}")
        return _record(row)

    def by_path(self, path: str) -> FileRecord | None:
        row = self.conn.execute(f"SELECT {_COLS} FROM files WHERE path=?", (str(path),)).fetchone()
        return _record(row) if row else None

    def query_lonlat(self, box: tuple[float, float, float, float]) -> list[int]:
        """Ids of usable files whose lon/lat box intersects ``box`` (lon0, lat0, lon1, lat1)."""
        lo0, la0, lo1, la1 = box
        return [r[0] for r in self.conn.execute(
            "SELECT f.id FROM files_rtree r JOIN files f ON f.id = r.id "
            "WHERE r.lon_max >= ? AND r.lon_min <= ? AND r.lat_max >= ? AND r.lat_min <= ? AND f.status='ok'",
            (lo0, lo1, la0, la1))]

    def lonlat_boxes(self, file_ids: Iterable[int] | None = None) -> dict[int, tuple[float, float, float, float]]:
        """file id -> its lon/lat box (lon0, lat0, lon1, lat1) in the R*Tree, for usable files (all, or ``file_ids``)."""
        rows = self.conn.execute("SELECT r.id, r.lon_min, r.lat_min, r.lon_max, r.lat_max FROM files_rtree r "
                                 "JOIN files f ON f.id = r.id WHERE f.status = 'ok'")
        want = None if file_ids is None else set(file_ids)
        return {i: (a, b, c, d) for i, a, b, c, d in rows if want is None or i in want}

    def changed_since(self, scan_id: int) -> list[FileRecord]:
        """Files added, changed, removed or re-assigned in a scan after ``scan_id``."""
        rows = self.conn.execute(f"SELECT {_COLS} FROM files WHERE changed_scan > ? ORDER BY path", (scan_id,))
        return [_record(r) for r in rows]

    def acquisition(self, file_ids: Iterable[int] | None = None) -> dict[int, tuple[float, float, str]]:
        """file id -> (start, end, source) of the acquisition its header states (Unix times), for the
        files that state one. Empty for a catalogue opened read-only from before these were recorded."""
        try:
            rows = self.conn.execute("SELECT id, acquired_start, acquired_end, acquired_source FROM files "
                                     "WHERE acquired_start IS NOT NULL").fetchall()
        except sqlite3.OperationalError:
            return {}
        want = None if file_ids is None else set(file_ids)
        return {i: (a, b, s) for i, a, b, s in rows if want is None or i in want}

    def missing_acquisition(self, paths: Iterable[str]) -> list[str]:
        """Those of ``paths`` whose acquisition dates were never read (catalogued by an older pointmill)."""
        want = set(paths)
        rows = self.conn.execute("SELECT path FROM files WHERE acquired_source IS NULL AND status != 'removed'")
        return [p for (p,) in rows if p in want]

    def set_acquisition(self, path: str, start: float | None, end: float | None, source: str | None) -> None:
        self.conn.execute("UPDATE files SET acquired_start=?, acquired_end=?, acquired_source=? WHERE path=?",
                          (start, end, source, path))

    # -- content fingerprints and duplicates (catalog.scan.resolve_duplicates) ------------------
    def missing_content(self, paths: Iterable[str]) -> list[str]:
        """Those of ``paths`` (usable files) whose content was never fingerprinted (catalogued by an
        older pointmill, before the scan's point-storage checks)."""
        want = set(paths)
        rows = self.conn.execute("SELECT path FROM files WHERE content_fp IS NULL AND status = 'ok'")
        return [p for (p,) in rows if p in want]

    def set_content_fp(self, path: str, fp: str | None) -> None:
        self.conn.execute("UPDATE files SET content_fp=?, content_sha=NULL WHERE path=?", (fp, path))

    def quarantine(self, file_id: int, reason: str, scan_id: int | None) -> None:
        """Set a usable file aside (its footprint stays in the history, so incremental jobs see the change)."""
        self._snapshot(file_id, scan_id)
        self.conn.execute("UPDATE files SET status='quarantined', reason=?, changed_scan=COALESCE(?, changed_scan) "
                          "WHERE id=?", (reason, scan_id, file_id))

    def duplicate_candidates(self) -> list[list[tuple]]:
        """Groups (two or more) of usable or duplicate files sharing a content fingerprint: per file
        (id, path, size, content_sha, effective CRS, duplicate_of). Plus every duplicate whose group
        shrank to itself (its original changed or went), alone in its group."""
        sql = ("SELECT id, path, size, content_sha, CASE WHEN assigned_crs IS NOT NULL AND assigned_crs != '' "
               "THEN assigned_crs ELSE crs_wkt END, duplicate_of, content_fp FROM files "
               "WHERE content_fp IS NOT NULL AND (status = 'ok' OR duplicate_of IS NOT NULL)")
        fps = [r[0] for r in self.conn.execute(
            "SELECT content_fp FROM files WHERE content_fp IS NOT NULL AND (status = 'ok' OR duplicate_of IS NOT NULL) "
            "GROUP BY content_fp HAVING count(*) > 1")]
        groups: dict[str, list[tuple]] = {}
        for i in range(0, len(fps), 500):
            part = fps[i:i + 500]
            for r in self.conn.execute(sql + f" AND content_fp IN ({','.join('?' * len(part))}) ORDER BY id", part):
                groups.setdefault(r[6], []).append(r[:6])
        for r in self.conn.execute("SELECT id, path, size, content_sha, NULL, duplicate_of, content_fp FROM files "
                                   "WHERE duplicate_of IS NOT NULL"):
            if r[6] not in groups:
                groups[r[6] or f"none-{r[0]}"] = [r[:6]]
        return list(groups.values())

    def set_content_sha(self, file_id: int, sha: str) -> None:
        self.conn.execute("UPDATE files SET content_sha=? WHERE id=?", (sha, file_id))

    def set_duplicate(self, file_id: int, keeper: int | None, reason: str | None, scan_id: int | None) -> None:
        """Mark file ``file_id`` as a copy of ``keeper``'s points (quarantined), or (``keeper`` None) usable again."""
        self._snapshot(file_id, scan_id)
        if keeper is None:
            self.conn.execute("UPDATE files SET status='ok', reason=NULL, duplicate_of=NULL, "
                              "changed_scan=COALESCE(?, changed_scan) WHERE id=?", (scan_id, file_id))
        else:
            self.conn.execute("UPDATE files SET status='quarantined', reason=?, duplicate_of=?, "
                              "changed_scan=COALESCE(?, changed_scan) WHERE id=?", (reason, keeper, scan_id, file_id))

    def duplicate_of(self, file_id: int) -> int | None:
        try:
            row = self.conn.execute("SELECT duplicate_of FROM files WHERE id=?", (file_id,)).fetchone()
        except sqlite3.OperationalError:  # a catalogue from before duplicates were detected, opened read-only
            return None
        return None if row is None else row[0]

    def counts(self) -> dict[str, int]:
        return dict(self.conn.execute("SELECT status, count(*) FROM files GROUP BY status").fetchall())

    def summary(self) -> dict:
        row = self.conn.execute(
            "SELECT count(*), sum(point_count), sum(size) FROM files WHERE status='ok'").fetchone()
        return {"files": row[0] or 0, "points": row[1] or 0, "bytes": row[2] or 0, "by_status": self.counts(),
                "latest_scan": self.latest_scan()}
