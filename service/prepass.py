"""Decoding each input file once per job: the driver's side of the scratch store (``workers.scratch``).

When a chunk is about to be submitted, each of its files that feeds more than one window of
the job (and is not COPC: COPC files are read node by node anyway) gets one *bin* task, the
first time it is needed: the task decodes the file and writes the points of every window it
feeds into that window's block. The chunk task receives the bin tasks' results (Dask passes
them as it passes the context) and reads its blocks. Bins are submitted only while the
blocks waiting to be read stay within ``budget`` bytes; beyond it, files are read directly
by their chunks, as without a scratch store. The store lives beside the output (every worker
reaches it, as it reaches the mosaic) and is removed when the job ends.

With a noise stage, each tile also gets one *noise task* (:mod:`workers.noise_prepass`), the
first time a chunk whose buffer meets the tile is submitted: it classifies the tile's points
with the noise stage's own reach, and every chunk reading them takes their verdicts.
"""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

log = logging.getLogger(__name__)

DEFAULT_BUDGET = 64 << 30  # bytes of blocks waiting to be read, at most (and half the free disk)


#: noise tasks run when a tile plus the noise stage's reach is at most this share of the chunk's
#: buffered box (area): at 200 m tiles and the defaults 0.32, at 500 m tiles 0.53 (where the
#: lasR forest tiles ran no faster with them: the second read of the blocks ate the saving)
NOISE_TASK_SHARE = 0.5


def _noise_tasks_pay(ctx, plan):
    """The job's noise stage, when per-tile noise tasks save work (:data:`NOISE_TASK_SHARE`); else None."""
    from pointmill.workers.noise_prepass import reach_margin

    stage = ctx.stage("noise") if hasattr(ctx, "stage") else None
    if stage is None:
        return None
    t, b = plan.layout.grid.tile, plan.buffer
    share = ((t + 2 * reach_margin(stage)) / (t + 2 * b)) ** 2 if b > 0 else 1.0
    return stage if share <= NOISE_TASK_SHARE else None


def scratch_root(output: str, token: str) -> Path | None:
    """Where a job writing ``output`` keeps its scratch store (None for an fsspec URL)."""
    if "://" in str(output):
        return None
    out = Path(output).resolve()
    return out.parent / f".{out.name}.scratch-{token}"


def remove_stale(output: str) -> None:
    """Remove scratch stores a killed run of a job writing ``output`` left behind (the caller holds
    the output's lock, so no other job writes it now)."""
    if "://" in str(output):
        return
    out = Path(output).resolve()
    for p in out.parent.glob(f".{out.name}.scratch-*"):
        shutil.rmtree(p, ignore_errors=True)


class Prepass:
    """The bin tasks of one job run (see the module's docstring)."""

    def __init__(self, prepared, client, token: str, *, ledger=None, budget: float | None = None):
        from pointmill.workers.scratch import RECORD

        self.plan = prepared.plan
        self.ctx = prepared.context
        self.client = client
        self.ledger = ledger
        self.token = token
        self.root = scratch_root(prepared.spec.output, token)
        self.root.mkdir(parents=True, exist_ok=False)
        free = shutil.disk_usage(self.root).free
        self.budget = float(budget if budget is not None else min(DEFAULT_BUDGET, 0.5 * free))
        self.noise = _noise_tasks_pay(self.ctx, self.plan)
        self.record_bytes = RECORD.itemsize + (8 if self.noise is not None else 0)  # + the .idx positions
        self.noise_futures: dict[str, object] = {}  # tile key -> noise task future
        self._tasks = None  # (ti, tj) -> ChunkTask, built when first needed
        self.noise_tasks = 0
        self.index = {r.id: i for i, r in enumerate(self.plan.records)}
        self.futures: dict[int, object] = {}  # file id -> bin future
        self.remaining: dict[int, int] = {}  # file id -> chunks still to read its blocks
        self.share: dict[int, float] = {}  # file id -> estimated bytes per chunk
        self.direct: set[int] = set()  # files read directly by their chunks
        self.pending_bytes = 0.0
        self.binned = 0
        self.bytes_binned = 0.0
        self.priority = 0  # Dask priority of the tasks submitted now (the driver's: its chunk's)

    def inputs(self, task) -> dict:
        """{file id: bin future} for the files of ``task`` read from the store (binning them now if
        needed) and, with a noise stage, ``"noise"``: the futures of the noise tasks of the tiles its
        buffer meets."""
        out = self._file_inputs(task)
        if out and self.noise is not None and getattr(task, "split", 1) == 1:
            out["noise"] = self._noise_inputs(task)
        return out

    def _noise_inputs(self, task) -> list:
        import math

        from pointmill.workers.noise_prepass import run_noise_tile

        if self._tasks is None:
            self._tasks = {(t.ti, t.tj): t for t in self.plan.tasks()}
        n = math.ceil(self.plan.buffer / self.plan.layout.grid.tile - 1e-9)
        near = [self._tasks.get((task.ti + di, task.tj + dj)) for dj in range(-n, n + 1) for di in range(-n, n + 1)]
        near = [t for t in near if t is not None and t.split == 1]
        fresh = [t for t in near if t.key not in self.noise_futures]
        done = self._complete({t.key for t in fresh} - {task.key})
        out = []
        for t in near:
            fut = self.noise_futures.get(t.key)
            if fut is None and t.key not in done:
                bins = self._file_inputs(t)
                if not bins:
                    continue
                fut = self.noise_futures[t.key] = self.client.submit(
                    run_noise_tile, t, self.ctx, str(self.root), bins=bins,
                    key=f"pointmill-noise-{self.token}-{t.key}", pure=False, retries=0, priority=self.priority)
                self.noise_tasks += 1
            if fut is not None and getattr(fut, "status", None) != "error":
                out.append(fut)
        return out

    def _file_inputs(self, task) -> dict:
        out = {}
        for ref in task.files:
            fid = ref.id
            if fid in self.direct:
                continue
            if fid not in self.futures and not self._bin(ref):
                self.direct.add(fid)
                continue
            fut = self.futures[fid]
            if getattr(fut, "status", None) == "error":  # its worker died (e.g. the decoder aborted)
                out[fid] = {"ok": False, "path": ref.path, "error": f"decoding it killed its worker: "
                                                                     f"{_exception_text(fut)}"}
                continue
            out[fid] = fut
        return out

    def _bin(self, ref) -> bool:
        from pointmill.workers.scratch import BinTask, run_bin

        i = self.index.get(ref.id)
        if i is None or getattr(ref, "is_copc", False):
            return False
        windows = self.plan.file_windows(i)
        chunks = {_chunk_key(k) for k, _ in windows}
        done = self._complete(chunks)
        if done:
            windows = [(k, b) for k, b in windows if _chunk_key(k) not in done]
            chunks -= done
        if len(windows) < 2:
            return False
        est = self._estimate(i, windows)
        if self.pending_bytes + est > self.budget:
            log.info("scratch store full (%.0f MB waiting): %s is read by each of its chunks",
                     self.pending_bytes / 2**20, ref.path)
            return False
        self.futures[ref.id] = self.client.submit(
            run_bin, BinTask(ref, tuple(windows), str(self.root), index=self.noise is not None), self.ctx.crs_wkt,
            self.ctx.transforms,
            key=f"pointmill-bin-{self.token}-{ref.id}", pure=False, retries=0, priority=self.priority)
        self.remaining[ref.id] = len(chunks)
        self.share[ref.id] = est / max(1, len(chunks))
        self.pending_bytes += est
        self.binned += 1
        self.bytes_binned += est
        return True

    def _complete(self, chunks: set[str]) -> set[str]:
        if self.ledger is None or not chunks:
            return set()
        try:
            known = self.ledger.lookup(sorted(chunks))
        except Exception:  # noqa: BLE001 - then every window is binned
            return set()
        return {k for k, rec in known.items() if rec is not None and rec.state.complete}

    def _estimate(self, i: int, windows) -> float:
        """Bytes the file's blocks take: its points spread evenly over its box, times the windows' overlap."""
        fb = self.plan._boxes[i]
        area = max((fb[2] - fb[0]) * (fb[3] - fb[1]), 1e-9)
        frac = 0.0
        for _, b in windows:
            w = max(0.0, min(fb[2], b[2]) - max(fb[0], b[0]))
            h = max(0.0, min(fb[3], b[3]) - max(fb[1], b[1]))
            frac += min(1.0, w * h / area)
        return float(self.plan.records[i].point_count or 0) * self.record_bytes * frac

    def finished(self, task) -> None:
        """``task`` will not read its blocks again (it is recorded as done, or failed for good)."""
        for ref in task.files:
            fid = ref.id
            if fid not in self.remaining:
                continue
            self.remaining[fid] -= 1
            self.pending_bytes = max(0.0, self.pending_bytes - self.share[fid])
            if self.remaining[fid] <= 0:
                self.futures.pop(fid, None)  # the result (a small dict) is released
                self.remaining.pop(fid)

    def summary(self) -> dict:
        return {"files_binned": self.binned, "files_read_directly": len(self.direct), "noise_tasks": self.noise_tasks,
                "bytes_binned_estimate": int(self.bytes_binned), "budget_bytes": int(self.budget)}

    def close(self) -> None:
        self.futures.clear()
        self.noise_futures.clear()
        shutil.rmtree(self.root, ignore_errors=True)


def _chunk_key(window_key: str) -> str:
    return "_".join(window_key.split("_")[:3])


def _exception_text(fut) -> str:
    try:
        exc = fut.exception(timeout=0)
        return f"{type(exc).__name__}: {exc}"
    except Exception:  # noqa: BLE001
        return "unknown error"
