"""Roughness from the morphology: zd and z0 after Macdonald et al. (1998) and Kanda et al. (2013).

Macdonald et al. (1998)::

    zd = zH (1 + α^(−λp) (λp − 1))
    z0 = zH (1 − zd/zH) exp(−(0.5 β CD/κ² (1 − zd/zH) λf)^(−1/2))

Kanda et al. (2013), with X = (σH + zH)/zHmax and Y = λp σH / zH::

    zd = (c0 X² + (a0 λp^b0 − c0) X) zHmax       (a0 λp^b0 zH when X is not in (0, 1])
    z0 = (b1 Y² + c1 Y + a1) z0_Macdonald

A cell without buildings gets the open-country values ``zd_open`` and ``z0_open``
(0.1 m and 0.03 m by default: UMEP's values; z0 = 0.03 m is Davenport et al.'s "open"
class). zd and z0 do not include vegetation.
"""
from __future__ import annotations

import numpy as np

from .params import MorphologyParams

__all__ = ["macdonald", "kanda"]


def macdonald(lambda_p, lambda_f, zh, params: MorphologyParams) -> tuple[np.ndarray, np.ndarray]:
    """Macdonald et al. (1998) (zd, z0); open-country values where zH = 0 (no building)."""
    lp = np.asarray(lambda_p, dtype=np.float64)
    lf = np.asarray(lambda_f, dtype=np.float64)
    zh = np.asarray(zh, dtype=np.float64)
    lp, lf, zh = np.broadcast_arrays(lp, lf, zh)
    built = (zh > 0) & (lp > 0)
    a, b, cd, k = params.macdonald_alpha, params.macdonald_beta, params.drag_coefficient, params.von_karman
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        zd_rel = 1.0 + a ** (-lp) * (lp - 1.0)
        arg = 0.5 * b * cd / k ** 2 * (1.0 - zd_rel) * lf
        z0_rel = np.where(arg > 0, (1.0 - zd_rel) * np.exp(-1.0 / np.sqrt(np.where(arg > 0, arg, 1.0))), 0.0)
    zd = np.where(built, zd_rel * zh, params.zd_open)
    z0 = np.where(built, z0_rel * zh, params.z0_open)
    return zd, z0


def kanda(lambda_p, lambda_f, zh, zh_max, zh_std, params: MorphologyParams) -> tuple[np.ndarray, np.ndarray]:
    """Kanda et al. (2013) (zd, z0); open-country values where zH = 0 (no building)."""
    lp, lf, zh, zmax, sd = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                                 for v in (lambda_p, lambda_f, zh, zh_max, zh_std)))
    built = (zh > 0) & (lp > 0) & (zmax > 0)
    _, z0_mac = macdonald(lp, lf, zh, params)
    a0, b0, c0 = params.kanda_a0, params.kanda_b0, params.kanda_c0
    a1, b1, c1 = params.kanda_a1, params.kanda_b1, params.kanda_c1
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (sd + zh) / zmax
        lpb = np.where(lp > 0, lp, 1.0) ** b0
        zd_in = (c0 * x ** 2 + (a0 * lpb - c0) * x) * zmax
        zd_out = a0 * lpb * zh
        zd = np.where((x > 0) & (x <= 1.0), zd_in, zd_out)
        y = lp * sd / np.where(zh > 0, zh, 1.0)
        z0 = (b1 * y ** 2 + c1 * y + a1) * z0_mac
    zd = np.where(built, zd, params.zd_open)
    z0 = np.where(built, z0, params.z0_open)
    return zd, z0
