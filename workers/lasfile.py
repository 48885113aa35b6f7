"""Whole LAS/LAZ files in and out, for ``pointmill evaluate ground`` and ``pointmill classify``.

The filtering itself is :func:`pointmill.workers.ground.evaluate.filter_points` (no I/O); this
module reads a file into local metric coordinates, scores or rewrites it, and keeps every other
dimension, the VLRs and the CRS of what it rewrites.
"""
from __future__ import annotations

import numpy as np

from .ground.evaluate import NOISE_CLASSES, filter_points, local_origin, score


def unit_factors(crs) -> tuple[float, float]:
    """(horizontal, vertical) metres per coordinate unit of a pyproj CRS (1, 1 if unknown)."""
    if crs is None:
        return 1.0, 1.0
    try:
        subs = crs.sub_crs_list if crs.is_compound else [crs]
        fh = float(subs[0].axis_info[0].unit_conversion_factor)
        fv = fh
        if len(subs) > 1 and subs[1].axis_info:
            fv = float(subs[1].axis_info[0].unit_conversion_factor)
        return fh, fv
    except (AttributeError, IndexError, TypeError):
        return 1.0, 1.0


def read_metric(las):
    """Local metric coordinates of a laspy file: (x, y, z) in metres from a floor-aligned
    origin, and that origin (metres)."""
    try:
        crs = las.header.parse_crs()
    except Exception:  # unparsable CRS VLRs: treat the coordinates as metres
        crs = None
    fh, fv = unit_factors(crs)
    x = np.asarray(las.x, np.float64)
    y = np.asarray(las.y, np.float64)
    ox, oy = local_origin(x, y)
    return (x - ox) * fh, (y - oy) * fh, np.asarray(las.z, np.float64) * fv, (ox * fh, oy * fh)


def withheld(las) -> np.ndarray:
    try:
        return np.asarray(las.withheld, bool)
    except (AttributeError, ValueError):
        return np.zeros(len(las.points), bool)


def _filter_file(las, method: str, params, noise_params):
    """(ground, noise, excluded, seconds) for every point of an open laspy file."""
    x, y, z, origin = read_metric(las)
    cls = np.asarray(las.classification)
    excluded = np.isin(cls, NOISE_CLASSES) | withheld(las)
    ground, noise, secs = filter_points(x, y, z, cls, np.asarray(las.return_number),
                                        np.asarray(las.number_of_returns), excluded, method, params, noise_params,
                                        origin=origin)
    return ground, noise, excluded, secs


def evaluate_file(path, method: str, params, *, noise_params=None) -> dict:
    """Score ``method`` on one file against its class 2 (ISPRS samples: 2 ground, 0 object).

    Every point counts; points the noise stage flags count as non-ground. Errors are in
    per cent; ``seconds`` is the filtering time without I/O.
    """
    import laspy

    las = laspy.read(str(path))
    ground, noise, _, secs = _filter_file(las, method, params, noise_params)
    ref = np.asarray(las.classification) == 2
    s = score(ground, ref)
    return {"file": str(path), "type1": 100 * s.type1, "type2": 100 * s.type2, "total": 100 * s.total,
            "kappa": s.kappa, "points": s.points, "seconds": secs, "noise": int(noise.sum())}


def classify_file(src, dst, method: str, params, *, noise_params=None, keep_classes: bool = False) -> dict:
    """Write ``src`` again at ``dst`` with class 2 (ground), 7 (noise) and 1 for the rest.

    With ``keep_classes`` the rest keep their class (a former 2 the filter rejected becomes
    1). Points already classed noise (7, 18) or withheld are not filtered and keep their
    class (without ``keep_classes``, former noise becomes 7). Every other dimension, the
    VLRs, EVLRs and the CRS are written back unchanged; a COPC input's COPC records are
    dropped (the output is ordinary LAS/LAZ, its points in the input's order).
    """
    import laspy

    las = laspy.read(str(src))
    ground, noise, excluded, secs = _filter_file(las, method, params, noise_params)
    cls = np.asarray(las.classification).copy()
    new = cls.copy() if keep_classes else np.ones_like(cls)
    new[excluded] = cls[excluded]
    was_noise = np.isin(cls, NOISE_CLASSES)
    if not keep_classes:
        new[was_noise] = 7
    new[~excluded & (new == 2)] = 1
    new[ground] = 2
    new[noise] = 7
    las.classification = new
    las.vlrs = [v for v in las.vlrs if getattr(v, "user_id", "") != "copc"]
    if getattr(las, "evlrs", None):
        las.evlrs = [v for v in las.evlrs if getattr(v, "user_id", "") != "copc"]
    dst = str(dst)
    if dst.endswith(".copc.laz"):
        dst = dst[: -len(".copc.laz")] + ".laz"
    las.write(dst)
    return {"file": dst, "points": len(cls), "ground": int(ground.sum()), "noise": int(noise.sum()),
            "seconds": secs}
