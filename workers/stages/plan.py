"""How a job's stages chain: each stage's reach, the buffer they need, and what each one is given.

A stage's output near the chunk's edge is right only where its input is right out to the
stage's own reach; so the reach of a stage *chains*: its ``neighbourhood()`` plus the
chained reach of the earlier stages it reads (noise, then the ground filter, then the DTM;
the DSM needs only the noise stage before it; morphology reads both). The buffer is the
largest chained reach, in whole cells.
"""
from __future__ import annotations

import math
from typing import Sequence

from .base import Stage


def _inputs(stages: Sequence[Stage], i: int) -> list[int]:
    """Indices of the earlier stages that stage ``i`` reads."""
    return [j for j in range(i) if stages[j].type in stages[i].reads]


def chained_reaches(stages: Sequence[Stage], cell: float) -> list[float]:
    """Per stage: how far (m) its results depend on the chunk's points, through the stages it reads."""
    out: list[float] = []
    for i, s in enumerate(stages):
        before = [out[j] for j in _inputs(stages, i)]
        out.append(s.neighbourhood(cell) + (max(before) if before else 0.0))
    return out


def required_buffer(stages: Sequence[Stage], cell: float) -> float:
    """The smallest buffer (whole cells) with which every chunk equals a single run."""
    need = max(chained_reaches(stages, cell), default=0.0)
    return math.ceil(need / cell - 1e-9) * cell


def stage_windows(stages: Sequence[Stage], cell: float, buffer: float) -> list[tuple[float, float]]:
    """Per stage, ``(final, margin)``: how far beyond the tile its inputs are final (``buffer`` minus
    the chained reach of what it reads), and how far beyond the tile later stages need its results
    (the largest ``neighbourhood() + margin`` of the stages that read it; 0 for the tile alone)."""
    reach = chained_reaches(stages, cell)
    finals = []
    for i in range(len(stages)):
        before = [reach[j] for j in _inputs(stages, i)]
        finals.append(buffer - max(before) if before else buffer)
    margins = [0.0] * len(stages)
    for i in range(len(stages) - 1, -1, -1):
        for j in _inputs(stages, i):
            margins[j] = max(margins[j], stages[i].neighbourhood(cell) + margins[i])
    return list(zip(finals, margins))


def splittable(stages: Sequence[Stage]) -> bool:
    """Whether a chunk of a job with these stages can be processed in sub-windows: every stage
    runs per sub-window ("points") or once from their highest returns and ground ("rasters"),
    the point stages first (:attr:`Stage.split_mode`)."""
    modes = [s.split_mode for s in stages]
    if any(m not in ("points", "rasters") for m in modes):
        return False
    return "points" not in modes[modes.index("rasters"):] if "rasters" in modes else True


def split_quantum(stages: Sequence[Stage], cell: float) -> float:
    """The least length that every cell a stage bins on divides (in metres, to the micrometre): a
    sub-window's side must be a whole multiple of it, as a tile's is, so that its rasters line up
    with the global grid."""
    q = 1
    for c in [cell, *(c for s in stages for c in s.binning_cells())]:
        q = math.lcm(q, max(1, int(round(c * 1e6))))
    return q / 1e6


def order_problems(stages: Sequence[Stage]) -> list[str]:
    """Why ``stages`` cannot run in this order (a type twice, a required stage missing before), or []."""
    out = []
    seen: dict[str, int] = {}
    for i, s in enumerate(stages):
        if s.type in seen:
            out.append(f"stage {i} ({s.type}): a job runs each stage type once (also stage {seen[s.type]})")
            continue
        missing = [r for r in s.requires if r not in seen]
        if missing:
            out.append(f"stage {i} ({s.type}) needs {' and '.join(repr(m) for m in missing)} before it")
        seen[s.type] = i
    return out
