"""The noise tests (points become class 7; nothing is deleted), each local (DESIGN.md, "Noise").

Statistical and isolated outliers are in :mod:`.sor`, low and high outliers in
:mod:`.outliers`, the k-NN engine in :mod:`workers.knn`; the options are the noise stage's
(:class:`workers.stages.noise.NoiseStage`, also ``NoiseParams``).
"""
from __future__ import annotations

import numpy as np

from ..knn import _knn_mean, knn  # noqa: F401 - _knn_mean, _outside, _local_stats: for tests
from ..stages.noise import NoiseStage as NoiseParams  # the noise stage is its options
from .outliers import _cell_grid, _low_high, _outside  # noqa: F401
from .sor import _local_stats, _sor_isolated  # noqa: F401

__all__ = ["NoiseParams", "classify_noise", "noise_report", "knn"]


def classify_noise(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: NoiseParams | None = None, *,
                   origin: tuple[float, float] = (0.0, 0.0), need=None) -> np.ndarray:
    """Boolean noise mask (True → class 7) of points in float64 local coordinates
    (``origin``: the absolute position of local (0, 0), which places the windows). With ``need``
    (a local box (x0, y0, x1, y1), closed) only the verdicts of the points in it are computed
    (the same as without it; the others are False), and only from the points they depend on."""
    p = params or NoiseParams()
    n = len(x)
    noise = np.zeros(n, bool)
    if not p.enabled or n == 0:
        return noise
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    if p.low or p.high:
        low, high = _low_high(x, y, z, p, origin, need)
        noise |= low | high
    if p.sor or p.isolated:
        sor, iso = _sor_isolated(x, y, z, p, origin, need)
        noise |= sor | iso
    return noise


def noise_report(x, y, z, params: NoiseParams | None = None, *, origin=(0.0, 0.0)) -> dict[str, np.ndarray]:
    """Each test's mask separately (for diagnostics and tests)."""
    p = params or NoiseParams()
    low, high = _low_high(x, y, z, p, origin)
    sor, iso = _sor_isolated(x, y, z, p, origin)
    return {"low": low, "high": high, "isolated": iso, "sor": sor}
