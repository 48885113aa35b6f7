"""Header-only scans of LAS, LAZ and COPC files into the catalogue.

A scan reads each file's header and VLRs with laspy (never decodes its points), runs the cheap
checks of :mod:`catalog.checks` (can the header describe its points, does the file hold them),
records what it finds and a content fingerprint, and quarantines, with the reason, any file it
cannot use, and every exact copy of another file's points but one. A rescan reads only files
whose size or mtime changed; files that disappeared are marked removed.
"""
from __future__ import annotations

import hashlib
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import laspy

from .checks import content_fingerprint, content_hash, header_problems, storage_problems, vlr_table_problems
from .db import Catalog

log = logging.getLogger(__name__)

LIDAR_SUFFIXES = (".las", ".laz")


def iter_lidar_files(paths: Iterable[str | Path]) -> Iterator[Path]:
    """Every .las/.laz/.copc.laz file named or found (recursively) under ``paths``."""
    for p in paths:
        p = Path(p)
        if p.is_dir():
            for root, dirs, files in os.walk(p):
                dirs.sort()
                for f in sorted(files):
                    if f.lower().endswith(LIDAR_SUFFIXES):
                        yield Path(root, f).resolve()
        elif p.exists():
            if p.suffix.lower() == ".vpc":  # PDAL virtual point cloud: scan its member files (catalog/vpc.py)
                from .vpc import vpc_files

                yield from (q.resolve() for q in vpc_files(p))
            else:
                yield p.resolve()
        else:
            matches = sorted(Path().glob(str(p))) if any(c in str(p) for c in "*?[") else []
            if not matches:
                raise FileNotFoundError(f"no such file or folder: {p}")
            yield from iter_lidar_files(matches)


def fingerprint(path: Path, size: int, mtime_ns: int = 0) -> str:
    """A cheap content fingerprint: size, mtime and the first and last 64 KiB of the file.

    The mtime is part of it so that a file rewritten in the middle with the same size and
    header (an uncompressed LAS reclassified in place) never matches a cached decode.
    """
    h = hashlib.sha1(f"{size}:{mtime_ns}".encode())
    with open(path, "rb") as f:
        h.update(f.read(65536))
        if size > 131072:
            f.seek(size - 65536)
            h.update(f.read(65536))
    return h.hexdigest()


def _is_copc(header: laspy.LasHeader) -> bool:
    return any(getattr(v, "user_id", "") == "copc" and getattr(v, "record_id", None) == 1 for v in header.vlrs)


# GPS - UTC leap seconds (UTC dates from which each applies), for adjusted standard GPS time
_LEAPS = ("1981-07-01", "1982-07-01", "1983-07-01", "1985-07-01", "1988-01-01", "1990-01-01", "1991-01-01",
          "1992-07-01", "1993-07-01", "1994-07-01", "1996-01-01", "1997-07-01", "1999-01-01", "2006-01-01",
          "2009-01-01", "2012-07-01", "2015-07-01", "2017-01-01")
_GPS_EPOCH = 315964800.0  # 1980-01-06T00:00:00Z as Unix time


def gps_to_unix(adjusted_gps_time: float) -> float:
    """Unix time (UTC) of an *adjusted standard GPS time* (GPS seconds - 1e9, LAS global encoding bit 0)."""
    import datetime as dt

    t = _GPS_EPOCH + float(adjusted_gps_time) + 1e9
    leaps = 0
    for d in _LEAPS:
        if t - leaps >= dt.datetime.fromisoformat(d).replace(tzinfo=dt.timezone.utc).timestamp():
            leaps += 1
    return t - leaps


def acquisition_dates(header) -> tuple[float | None, float | None, str | None]:
    """(start, end, source) of a file's acquisition, as Unix times, from its header and VLRs only.

    A COPC file with adjusted standard GPS times states its time range (COPC info VLR); other
    files state the day the file was created (the header's creation year and day), which
    producers set to the flight's or the processing's day. None when the header says nothing.
    """
    import datetime as dt

    try:
        from laspy.copc import CopcInfoVlr

        info = next((v for v in header.vlrs if isinstance(v, CopcInfoVlr)), None)
        if info is not None and int(header.global_encoding.gps_time_type) == 1 and info.gps_max >= info.gps_min \
                and (info.gps_min != 0 or info.gps_max != 0):
            return gps_to_unix(info.gps_min), gps_to_unix(info.gps_max), "GPS time (COPC info)"
    except Exception:  # noqa: BLE001 - a malformed COPC info VLR: fall back to the creation date
        pass
    day = header.creation_date
    if day is None or not 1990 <= day.year <= 2200:
        return None, None, "none"
    t0 = dt.datetime(day.year, day.month, day.day, tzinfo=dt.timezone.utc).timestamp()
    return t0, t0 + 86399.0, "LAS header creation date"


def read_header_record(path: Path, assume_crs: str | None = None, assigned_crs: str | None = None) -> dict:
    """Everything the catalogue keeps about one file, read from its header and VLRs only.

    ``assigned_crs`` (a user's assignment stored in the catalogue) makes the file usable
    whatever its own tags say; ``assume_crs`` only fills in for files that carry none.
    """
    from .crs import crs_from_header

    st = path.stat()
    rec: dict = {"path": str(path), "size": st.st_size, "mtime": st.st_mtime}
    try:
        rec["fingerprint"] = fingerprint(path, st.st_size, st.st_mtime_ns)
        if vlr := vlr_table_problems(path, st.st_size):
            raise ValueError("; ".join(vlr))
        with laspy.open(str(path)) as reader:
            h = reader.header
            problems = header_problems(h) or storage_problems(path, h, st.st_size)
            rec["content_fp"] = None if problems else content_fingerprint(path, h, st.st_size)
            rec.update(
                point_count=int(h.point_count), point_format=int(h.point_format.id),
                version=f"{h.version.major}.{h.version.minor}",
                scale_x=float(h.scales[0]), scale_y=float(h.scales[1]), scale_z=float(h.scales[2]),
                offset_x=float(h.offsets[0]), offset_y=float(h.offsets[1]), offset_z=float(h.offsets[2]),
                xmin=float(h.mins[0]), ymin=float(h.mins[1]), zmin=float(h.mins[2]),
                xmax=float(h.maxs[0]), ymax=float(h.maxs[1]), zmax=float(h.maxs[2]),
                is_copc=int(_is_copc(h)),
            )
            rec["acquired_start"], rec["acquired_end"], rec["acquired_source"] = acquisition_dates(h)
            fcrs = crs_from_header(h, assume=assume_crs)
    except Exception as exc:  # a bad file never stops a scan
        rec.update(status="quarantined", reason=f"unreadable header: {type(exc).__name__}: {exc}")
        return rec
    rec.update(crs_wkt=fcrs.wkt, crs_epsg=fcrs.epsg, crs_source=fcrs.source, crs_unit=fcrs.horizontal_unit,
               warnings=list(fcrs.warnings))
    if rec["point_count"] == 0:
        rec.update(status="quarantined", reason="file holds no points")
    elif problems:
        rec.update(status="quarantined", reason="; ".join(problems))
    elif fcrs.problem and not assigned_crs:
        rec.update(status="quarantined", reason=fcrs.problem)
    else:
        rec.update(status="ok", reason=None)
    return rec


def lonlat_box(wkt: str | None, bounds2d) -> tuple[float, float, float, float] | None:
    """Densified lon/lat box of native ``bounds2d`` for the R*Tree; None when not transformable."""
    if not wkt:
        return None
    from .transform import transform_bounds

    try:
        return transform_bounds(wkt, "EPSG:4326", bounds2d, densify=21)
    except Exception as exc:
        log.warning("cannot place bounds %s of CRS in lon/lat: %s", bounds2d, exc)
        return None


@dataclass
class ScanResult:
    scan_id: int
    added: list[str] = field(default_factory=list)
    changed: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    unchanged: int = 0
    quarantined: list[tuple[str, str]] = field(default_factory=list)

    def counts(self) -> dict[str, int]:
        return {"added": len(self.added), "changed": len(self.changed), "removed": len(self.removed),
                "unchanged": self.unchanged, "quarantined": len(self.quarantined)}


def scan(catalog: Catalog, paths: Iterable[str | Path], *, assume_crs: str | None = None,
         detect_removed: bool = True, threads: int = 4,
         progress: Callable[[int, int], None] | None = None, reassess_crs: bool | None = None) -> ScanResult:
    """Scan ``paths`` into ``catalog``. Only new or changed files (size, mtime) are read.

    ``detect_removed`` marks as removed the known files under the scanned roots that no
    longer exist. ``progress(done, total)`` is called as files are examined.
    ``reassess_crs`` (default: when ``assume_crs`` is given) also re-reads the headers of
    unchanged files whose CRS came from an earlier ``--assume-crs`` or that are quarantined, so
    that this scan's ``assume_crs`` (or its absence) applies to every file it names; such a file
    counts as changed only when its CRS or status does.
    """
    roots = [str(Path(p).resolve()) for p in paths]
    files = list(iter_lidar_files(paths))
    known = catalog.stat_index()
    scan_id = catalog.begin_scan(roots)
    result = ScanResult(scan_id)

    if reassess_crs is None:
        reassess_crs = assume_crs is not None
    recheck = catalog.crs_dependent_paths() if reassess_crs else set()
    from .vpc import vpc_crs_hints

    hints = vpc_crs_hints(paths)  # CRS a .vpc states for its members, used like --assume-crs

    todo, seen = [], []
    for p in files:
        sp = str(p)
        st = p.stat()
        old = known.get(sp)
        if old and old[0] == st.st_size and abs(old[1] - st.st_mtime) < 1e-6 and old[2] != "removed":
            if sp in recheck and _crs_judged_otherwise(catalog.by_path(sp), p, hints.get(sp) or assume_crs):
                todo.append(p)
            else:
                seen.append(sp)
        else:
            todo.append(p)
    result.unchanged = len(seen)
    catalog.touch(seen, scan_id)
    _backfill_acquisition(catalog, seen)
    for path, reason in _backfill_checks(catalog, seen, scan_id):
        result.quarantined.append((path, reason))
        log.warning("quarantined %s: %s", path, reason)

    assigned = {r.path: r.assigned_crs for r in catalog.files(status=None) if r.assigned_crs}

    def work(p):
        rec = read_header_record(p, hints.get(str(p)) or assume_crs, assigned.get(str(p)))
        box = None
        if rec.get("status") == "ok":
            crs = assigned.get(str(p)) or rec.get("crs_wkt")
            box = lonlat_box(crs, (rec["xmin"], rec["ymin"], rec["xmax"], rec["ymax"]))
            if box is None:
                rec.update(status="quarantined", reason="bounds cannot be transformed out of the file's CRS")
        return rec, box

    done = len(seen)
    total = len(files)
    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        for rec, box in pool.map(work, todo):
            kind = catalog.upsert(rec, box, scan_id)
            (result.added if kind == "added" else result.changed).append(rec["path"])
            if rec.get("status") == "quarantined":
                result.quarantined.append((rec["path"], rec.get("reason") or "unknown"))
                log.warning("quarantined %s: %s", rec["path"], rec.get("reason"))
            done += 1
            if progress:
                progress(done, total)
            if done % 1000 == 0:
                catalog.commit()
    if detect_removed:
        present = {str(p) for p in files}
        gone = [p for p in known if p not in present and any(_under(p, r) for r in roots)]
        result.removed = gone
        catalog.mark_removed(gone, scan_id)
    for path, reason in resolve_duplicates(catalog, scan_id):
        result.quarantined.append((path, reason))
        log.warning("quarantined %s: %s", path, reason)
    catalog.commit()
    catalog.finish_scan(scan_id, result.counts())
    return result


def _crs_judged_otherwise(old, path: Path, assume_crs: str | None) -> bool:
    """Whether ``path``'s header, read with ``assume_crs``, gives another CRS or status than ``old`` records."""
    if old is None:
        return True
    try:
        rec = read_header_record(path, assume_crs)
    except OSError:
        return True
    if rec.get("status") == "ok" and lonlat_box(rec.get("crs_wkt"), (rec["xmin"], rec["ymin"], rec["xmax"],
                                                                     rec["ymax"])) is None:
        rec.update(status="quarantined", reason="bounds cannot be transformed out of the file's CRS")
    return (rec.get("status"), rec.get("crs_wkt"), rec.get("reason")) != (old.status, old.crs_wkt, old.reason)


def _backfill_acquisition(catalog: Catalog, paths: list[str]) -> None:
    """Acquisition dates of unchanged files catalogued before they were recorded (headers only,
    once; the files are not marked changed, so no incremental job recomputes them)."""
    missing = catalog.missing_acquisition(paths)
    for path in missing:
        try:
            with laspy.open(path) as reader:
                dates = acquisition_dates(reader.header)
        except Exception:  # noqa: BLE001 - unreadable now: it will be rescanned as changed anyway
            dates = (None, None, "none")
        catalog.set_acquisition(path, *dates)


def resolve_duplicates(catalog: Catalog, scan_id: int | None = None) -> list[tuple[str, str]]:
    """Keep one file of every set of exact copies of the same points; returns the files newly set aside.

    Files sharing a content fingerprint (:func:`catalog.checks.content_fingerprint`) are
    candidates; the SHA-1 of all their point records (read only for candidates) and their CRS
    must also agree. The file catalogued first is kept; the others are quarantined with
    ``duplicate of PATH``, so a job uses the points once. A copy whose original changed or went
    is usable again. Every change is recorded in the file's history (incremental jobs see it).
    """
    from .errors import UnreadableFileError

    newly = []
    for group in catalog.duplicate_candidates():
        sub: dict[tuple, list[tuple]] = {}
        for fid, path, size, sha, crs, dup in group:
            if len(group) > 1 and sha is None:
                try:
                    sha = content_hash(path)
                except (OSError, UnreadableFileError, laspy.errors.LaspyException) as exc:
                    log.warning("cannot hash %s to compare it with its look-alikes: %s", path, exc)
                    sha = f"unreadable:{fid}"
                catalog.set_content_sha(fid, sha)
            sub.setdefault((sha, crs), []).append((fid, path, dup))
        for members in sub.values():
            keeper = min(members)
            for fid, path, dup in members:
                if fid == keeper[0]:
                    if dup is not None:
                        catalog.set_duplicate(fid, None, None, scan_id)
                elif dup != keeper[0]:
                    reason = f"duplicate of {keeper[1]}: the same point records (used once, from that file)"
                    catalog.set_duplicate(fid, keeper[0], reason, scan_id)
                    newly.append((path, reason))
    return newly


def _backfill_checks(catalog: Catalog, paths: list[str], scan_id: int) -> list[tuple[str, str]]:
    """The point-storage checks and the content fingerprint of unchanged usable files catalogued before
    they existed (headers and sampled bytes only, once). Returns the files they set aside."""
    out = []
    for path in catalog.missing_content(paths):
        try:
            size = os.path.getsize(path)
            with laspy.open(path) as reader:
                h = reader.header
                problems = header_problems(h) or storage_problems(path, h, size)
                fp = None if problems else content_fingerprint(path, h, size)
        except Exception as exc:  # noqa: BLE001 - unreadable now: it will be rescanned as changed anyway
            log.warning("cannot check %s: %s", path, exc)
            continue
        catalog.set_content_fp(path, fp)
        if problems:
            rec = catalog.by_path(path)
            reason = "; ".join(problems)
            catalog.quarantine(rec.id, reason, scan_id)
            out.append((path, reason))
    return out


def _under(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)
