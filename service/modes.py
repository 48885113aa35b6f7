"""What a job may do to an existing output: the four ``mode`` values, and the record of done
tiles that a mosaic keeps so that a later run can resume it.

``full``
    writes a new mosaic. An output that already exists is refused, with a message naming
    the three modes that write into one.
``resume``
    finishes a mosaic: a tile that the mosaic records as done from the same inputs (the
    chunk's fingerprint: every input file's path, header fingerprint and CRS) is not
    recomputed; every other tile is, including a tile recorded as done whose files are all
    gone (it is written empty). The grid, the CRS and every processing option must be the
    mosaic's, or the job is refused naming the fields. With no mosaic there yet, it is a
    ``full`` run. The result equals a ``full`` run into a new output, cell for cell.
``incremental``
    recomputes the tiles whose buffered box meets a file added, changed or removed since a
    scan (``changed_since``), into the existing mosaic (see :mod:`service.job`).
``replace``
    deletes the existing mosaic (it must be a pointmill mosaic: anything else at that path is
    left alone and the job refused) once the job has been planned, then writes it anew.

The record is a small Zarr array in the mosaic (group ``pointmill_ledger``, array ``done``:
one row of 20 bytes per tile, the SHA-1 of the chunk fingerprint, zeros for not done),
written by the job's driver after a tile's task has returned, which is after the tile was
written, and cleared when a tile is started again. Every job path writes it: ``pointmill
run``, the library's :func:`service.jobs.run` and the service.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import threading
from pathlib import Path
from typing import Sequence

import numpy as np

from .machine import ChunkState
from .spec import SHORTHAND, JobSpec, SpecError, stages_of
from .store import ChunkRecord, Ledger

log = logging.getLogger(__name__)

RECORD_GROUP = "pointmill_ledger"
# options that do not change what a tile holds (the inputs are in each chunk's fingerprint,
# the grid and the layout are checked on their own)
_NOT_PROCESSING = frozenset({"name", "output", "mode", "changed_since", "catalog", "area", "buffer",
                             "chunk_points"})  # chunk_points: how a tile is computed, not what it holds

MODES_HELP = ("mode = 'resume' finishes it (tiles done from the same inputs are kept), 'incremental' recomputes "
              "the tiles changed since a scan, 'replace' deletes it and writes it anew")


# -- what is at the output -------------------------------------------------------------------
def output_state(output: str) -> str:
    """``"absent"`` (nothing, or an empty folder), ``"mosaic"`` (a pointmill mosaic) or ``"other"``."""
    from pointmill.workers.writer import read_attrs

    if "://" not in output:
        p = Path(output)
        if not p.exists() and not p.is_symlink():
            return "absent"
        if p.is_symlink() or not p.is_dir():
            return "other"
        if not any(p.iterdir()):
            return "absent"
    try:
        attrs = read_attrs(output)  # Zarr v2 or v3, local or behind a URL
    except Exception:  # noqa: BLE001 - not a Zarr group (or nothing at a URL: object stores have no folders)
        return "absent" if "://" in output else "other"
    if "pointmill:layout" not in attrs and "pointmill:creating" in attrs:
        return "absent"  # a creation that never finished (workers.writer.is_stub): made again from scratch
    return "mosaic" if "pointmill:layout" in attrs else "other"


def check_mode(spec: JobSpec) -> str:
    """Refuse (SpecError) a ``mode`` that does not fit what is at ``spec.output``; returns its state."""
    state = output_state(spec.output)
    if state == "other":
        raise SpecError([("output", f"{spec.output} exists and is not a pointmill mosaic; pointmill neither writes "
                                    f"into it nor deletes it: choose another output")])
    if state == "mosaic" and spec.mode == "full":
        raise SpecError([("mode", f"the mosaic {spec.output} exists and mode = 'full' writes a new one only: "
                                  f"{MODES_HELP}")])
    return state


def replace_output(output: str) -> None:
    """Delete the mosaic at ``output``: renamed aside first (atomic), then removed."""
    if "://" in output:
        from pointmill.workers.store import open_store

        open_store(output).remove()
        return
    p = Path(output)
    trash = p.with_name(f".{p.name}.replaced-{os.getpid()}-{threading.get_ident()}")
    os.rename(p, trash)
    shutil.rmtree(trash)
    log.info("replaced: deleted the old mosaic %s", output)


_STAGE_KEYS = frozenset({"stages", "products", *SHORTHAND})


def processing_options(spec: JobSpec) -> dict:
    """The spec's options that decide what a tile holds, JSON-able (the record's key). The stages are
    in their canonical form, so both spellings of one job (``[[stages]]``, or ``products`` and the
    stage tables) are the same job."""
    d = {k: v for k, v in spec.model_dump(mode="json").items() if k not in _NOT_PROCESSING}
    d["stages"] = [s.canonical() for s in spec.stages]
    d["products"] = list(spec.products)
    d["buffer"] = spec.effective_buffer()
    return d


def spec_hash(spec: JobSpec) -> str:
    return hashlib.sha1(json.dumps(processing_options(spec), sort_keys=True, default=str).encode()).hexdigest()


def _canonical_stages(stages) -> dict[str, dict]:
    return {s.type: s.canonical() for s in stages}


def option_mismatches(made: dict, spec: JobSpec, *, exclude: Sequence[str] = ("crs", "tile", "cell")
                      ) -> list[tuple[str, object, object]]:
    """(key, the mosaic's value, this job's) of every processing option that differs from ``made``
    (a mosaic's ``pointmill:spec``, in either spelling of the stages); keys absent from ``made`` are
    not compared. A stage whose options differ is named by its type, with the options that differ."""
    now = spec.model_dump(mode="json")
    out = []
    for key in sorted(set(made) | set(now)):
        if key in _NOT_PROCESSING or key in exclude or key not in made or key in _STAGE_KEYS:
            continue
        if made.get(key) != now.get(key):
            out.append((key, made.get(key), now.get(key)))
    if not _STAGE_KEYS & set(made):
        return out
    try:
        was_stages, was_products = stages_of(made)
    except SpecError as exc:
        return out + [("stages", f"options that are no longer valid ({exc.errors[0][0]}: {exc.errors[0][1]})",
                       [s.canonical() for s in spec.stages])]
    was, cur = _canonical_stages(was_stages), _canonical_stages(spec.stages)
    for t in list(dict.fromkeys([*was, *cur])):
        a, b = was.get(t), cur.get(t)
        if a == b:
            continue
        if a is None or b is None:
            out.append((t, "no such stage" if a is None else a, "no such stage" if b is None else b))
            continue
        keys = [k for k in dict.fromkeys([*a, *b]) if a.get(k) != b.get(k)]
        out.append((t, {k: a.get(k) for k in keys}, {k: b.get(k) for k in keys}))
    if not out and list(was) != list(cur):
        out.append(("stages", list(was), list(cur)))
    if list(was_products) != list(spec.products):
        out.append(("products", list(was_products), list(spec.products)))
    return out


# -- the record of done tiles -----------------------------------------------------------------
def _tile_of(key: str) -> tuple[int, int] | None:
    parts = key.split("_")
    if len(parts) != 3 or parts[0] != "t":
        return None
    try:
        return int(parts[1]), int(parts[2])
    except ValueError:
        return None


class MosaicRecord:
    """The done tiles of one mosaic: SHA-1 of each done chunk's fingerprint, per tile."""

    def __init__(self, output: str, tiles: Sequence[int], array, fresh: bool):
        self.output = output
        self.ti0, self.tj0, self.ti1, self.tj1 = (int(v) for v in tiles)
        self.array = array
        self.fresh = fresh  # created by this run: nothing recorded yet
        self._lock = threading.Lock()

    @classmethod
    def ensure(cls, output: str, tiles: Sequence[int], key: str) -> "MosaicRecord":
        """Open the record of the mosaic at ``output`` (tiles ti0, tj0, ti1, tj1), or create it empty
        when it is missing or was written for other options (``key``: :func:`spec_hash`)."""
        import zarr

        from pointmill.workers.writer import consolidate

        g = zarr.open_group(output, mode="r+", use_consolidated=False)
        tiles = [int(v) for v in tiles]
        grp = g.get(RECORD_GROUP)
        if grp is not None and "done" in grp and grp.attrs.get("tiles") == tiles and grp.attrs.get("key") == key:
            return cls(output, tiles, grp["done"], fresh=False)
        grp = g.require_group(RECORD_GROUP)
        ny, nx = tiles[3] - tiles[1] + 1, tiles[2] - tiles[0] + 1
        arr = grp.create_array("done", shape=(ny, nx, 20), chunks=(min(ny, 64), min(nx, 64), 20), dtype="uint8",
                               fill_value=0, overwrite=True)
        grp.attrs.update({"tiles": tiles, "key": key, "description": (
            "pointmill's record of done tiles: SHA-1 of each done chunk's input fingerprint, row (tj - tj0), "
            "column (ti - ti0); zeros: not done")})
        consolidate(output)
        return cls(output, tiles, arr, fresh=True)

    def _index(self, tile: tuple[int, int]) -> tuple[int, int] | None:
        ti, tj = tile
        if self.ti0 <= ti <= self.ti1 and self.tj0 <= tj <= self.tj1:
            return tj - self.tj0, ti - self.ti0
        return None

    def get(self, keys: Sequence[str]) -> dict[str, str]:
        """Fingerprint (hex SHA-1) recorded for each of ``keys`` that is done."""
        idx = {}
        for k in keys:
            t = _tile_of(k)
            i = None if t is None else self._index(t)
            if i is not None:
                idx[k] = i
        if not idx or self.fresh:
            return {}
        rows = np.array([i[0] for i in idx.values()])
        cols = np.array([i[1] for i in idx.values()])
        with self._lock:
            block = np.asarray(self.array[rows.min():rows.max() + 1, cols.min():cols.max() + 1, :])
        out = {}
        for k, (r, c) in idx.items():
            v = block[r - rows.min(), c - cols.min()]
            if v.any():
                out[k] = bytes(v).hex()
        return out

    def set(self, key: str, fingerprint: str | None) -> None:
        t = _tile_of(key)
        i = None if t is None else self._index(t)
        if i is None:
            return
        v = np.zeros(20, np.uint8)
        if fingerprint:
            try:
                v[:] = np.frombuffer(bytes.fromhex(fingerprint), np.uint8)[:20]
            except ValueError:  # not a SHA-1: record its hash
                v[:] = np.frombuffer(hashlib.sha1(fingerprint.encode()).digest(), np.uint8)
        with self._lock:
            self.array[i[0], i[1], :] = v

    def clear(self, key: str) -> None:
        if not self.fresh:
            self.set(key, None)

    def marked(self) -> set[tuple[int, int]]:
        """Every tile recorded as done, read one Zarr chunk at a time."""
        out: set[tuple[int, int]] = set()
        if self.fresh:
            return out
        ny, nx, _ = self.array.shape
        cy, cx, _ = self.array.chunks
        for r0 in range(0, ny, cy):
            for c0 in range(0, nx, cx):
                block = np.asarray(self.array[r0:r0 + cy, c0:c0 + cx, :])
                rr, cc = np.nonzero(block.any(axis=2))
                out.update((self.ti0 + c0 + int(c), self.tj0 + r0 + int(r)) for r, c in zip(rr, cc))
        return out


class MosaicLedger(Ledger):
    """A job's ledger (``base``: the service's store, or memory) that also keeps the mosaic's
    record of done tiles; with ``trust`` (mode = resume) a tile the record holds as done with the
    same fingerprint counts as done although ``base`` never saw it."""

    def __init__(self, base: Ledger, record: MosaicRecord, *, trust: bool):
        self.base = base
        self.record = record
        self.trust = trust
        self._fingerprints: dict[str, str | None] = {}

    def lookup(self, keys):
        got = self.base.lookup(keys)
        if not self.trust:
            return got
        want = [k for k in keys if k not in got or not got[k].state.complete]
        for k, fp in self.record.get(want).items():
            got[k] = ChunkRecord(k, ChunkState.DONE, attempts=0, fingerprint=fp)
        return got

    def start(self, key, fingerprint):
        self.record.clear(key)
        self._fingerprints[key] = fingerprint
        return self.base.start(key, fingerprint)

    def finish(self, key, state, *, worker=None, points=0, seconds=None, timings=None, error=None):
        self.base.finish(key, state, worker=worker, points=points, seconds=seconds, timings=timings, error=error)
        if ChunkState(state) in (ChunkState.DONE, ChunkState.EMPTY):
            self.record.set(key, self._fingerprints.pop(key, None))

    def mark(self, key, state, error=None):
        self.base.mark(key, state, error)

    def counts(self):
        return self.base.counts()

    def chunks(self, state=None, limit=None):
        return self.base.chunks(state, limit)


def with_mosaic_record(prepared, base: Ledger | None) -> Ledger:
    """``base`` wrapped so that it also keeps the record of ``prepared``'s mosaic (when it has one)."""
    from .store import MemoryLedger

    base = base if base is not None else MemoryLedger()
    record = getattr(prepared, "record", None)
    if record is None:
        return base
    return MosaicLedger(base, record, trust=prepared.spec.mode == "resume")
