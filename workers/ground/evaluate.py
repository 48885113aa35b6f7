"""Scoring a ground classification against a reference (Sithole & Vosselman 2003).

Type I error: reference ground rejected as object, over the reference ground points.
Type II error: reference object accepted as ground, over the reference object points.
Total error: all misclassified points over all points. Cohen's kappa: agreement beyond
chance. All are fractions (multiply by 100 for per cent). Pure: whole files are read and
written by :mod:`pointmill.workers.lasfile`.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Score:
    type1: float
    type2: float
    total: float
    kappa: float
    points: int

    def as_dict(self) -> dict:
        return asdict(self)


def score(predicted: np.ndarray, reference: np.ndarray) -> Score:
    """Score boolean ground masks: ``predicted`` against ``reference``."""
    p = np.asarray(predicted, bool)
    r = np.asarray(reference, bool)
    if p.shape != r.shape:
        raise ValueError(f"predicted has {p.shape} values, reference {r.shape}")
    n = p.size
    if n == 0:
        return Score(float("nan"), float("nan"), float("nan"), float("nan"), 0)
    a = int(np.count_nonzero(r & p))     # ground → ground
    b = int(np.count_nonzero(r & ~p))    # ground → object (type I)
    c = int(np.count_nonzero(~r & p))    # object → ground (type II)
    d = n - a - b - c                    # object → object
    t1 = b / (a + b) if a + b else 0.0
    t2 = c / (c + d) if c + d else 0.0
    total = (b + c) / n
    po = (a + d) / n
    pe = ((a + b) * (a + c) + (c + d) * (b + d)) / (n * n)
    kappa = (po - pe) / (1 - pe) if pe < 1 else 1.0
    return Score(t1, t2, total, kappa, n)


def local_origin(x: np.ndarray, y: np.ndarray, step: float = 1000.0) -> tuple[float, float]:
    """A floor-aligned origin (multiple of ``step`` m) under the points, so that filters run
    on small local coordinates that keep the global ``floor(x / cell)`` alignment."""
    if len(x) == 0:
        return 0.0, 0.0
    return float(np.floor(np.min(x) / step) * step), float(np.floor(np.min(y) / step) * step)


@dataclass
class GroundRun:
    ground: np.ndarray
    noise: np.ndarray
    seconds: float


def run_ground(x, y, z, method: str, params, *, noise_params=None, classification=None,
               return_number=None, number_of_returns=None) -> GroundRun:
    """Noise removal (optional) then ground classification of absolute coordinates.

    Coordinates are made local to a floor-aligned origin first. Noise points are never
    ground. ``seconds`` is the compute time, excluding I/O.
    """
    from .registry import classify_ground

    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    t0 = time.perf_counter()
    ox, oy = local_origin(x, y)
    lx, ly = x - ox, y - oy
    n = len(x)
    noise = np.zeros(n, bool)
    if noise_params is not None and getattr(noise_params, "enabled", True):
        from pointmill.workers.noise import classify_noise

        noise = classify_noise(lx, ly, z, noise_params, origin=(ox, oy))
    keep = ~noise
    kw = {}
    for name, arr in (("classification", classification), ("return_number", return_number),
                      ("number_of_returns", number_of_returns)):
        if arr is not None:
            kw[name] = np.asarray(arr)[keep]
    ground = np.zeros(n, bool)
    if keep.any():
        ground[keep] = classify_ground(lx[keep], ly[keep], z[keep], method, params, origin=(ox, oy), **kw)
    return GroundRun(ground, noise, time.perf_counter() - t0)


NOISE_CLASSES = (7, 18)


def filter_points(x, y, z, classification, return_number, number_of_returns, excluded, method: str, params,
                  noise_params=None, origin=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray, float]:
    """(ground, noise, seconds) for every point of a whole cloud in local metric coordinates
    relative to ``origin`` (metres; the filters bin on the global grid, origin + local).

    ``excluded`` points (already noise, withheld) are neither filtered nor ground; the noise
    stage runs first when ``noise_params`` is enabled, and its points are never ground.
    """
    from .registry import classify_ground

    n = len(x)
    t0 = time.perf_counter()
    idx = np.nonzero(~np.asarray(excluded, bool))[0]
    noise = np.zeros(n, bool)
    ground = np.zeros(n, bool)
    if len(idx):
        lx, ly, lz = x[idx], y[idx], z[idx]
        nz = np.zeros(len(idx), bool)
        if noise_params is not None and noise_params.enabled:
            from pointmill.workers.noise import classify_noise

            nz = classify_noise(lx, ly, lz, noise_params, origin=origin)
        keep = np.nonzero(~nz)[0]
        noise[idx[nz]] = True
        if len(keep):
            sel = idx[keep]
            g = classify_ground(x[sel], y[sel], z[sel], method, params, classification=classification[sel],
                                origin=origin, return_number=return_number[sel],
                                number_of_returns=number_of_returns[sel])
            ground[sel[g]] = True
    return ground, noise, time.perf_counter() - t0


def mean_row(rows: list[dict]) -> dict:
    """The mean of per-file rows (errors and kappa averaged over files; points and time summed)."""
    if not rows:
        return {"file": "mean", "type1": float("nan"), "type2": float("nan"), "total": float("nan"),
                "kappa": float("nan"), "points": 0, "seconds": 0.0}
    out = {"file": "mean"}
    for k in ("type1", "type2", "total", "kappa"):
        out[k] = float(np.mean([r[k] for r in rows]))
    out["points"] = int(sum(r["points"] for r in rows))
    out["seconds"] = float(sum(r["seconds"] for r in rows))
    return out
