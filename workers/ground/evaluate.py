"""Scoring a ground classification against a reference (Sithole & Vosselman 2003).

Type I error: reference ground rejected as object, over the reference ground points.
Type II error: reference object accepted as ground, over the reference object points.
Total error: all misclassified points over all points. Cohen's kappa: agreement beyond
chance. All are fractions (multiply by 100 for per cent).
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


# -- whole files (the ``evaluate ground`` and ``classify`` commands) ------------------------

NOISE_CLASSES = (7, 18)


def _unit_factors(crs) -> tuple[float, float]:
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


def _read_metric(las):
    """Local metric coordinates of a laspy file: (x, y, z) in metres from a floor-aligned
    origin, and that origin (metres)."""
    try:
        crs = las.header.parse_crs()
    except Exception:  # unparsable CRS VLRs: treat the coordinates as metres
        crs = None
    fh, fv = _unit_factors(crs)
    x = np.asarray(las.x, np.float64)
    y = np.asarray(las.y, np.float64)
    ox, oy = local_origin(x, y)
    return (x - ox) * fh, (y - oy) * fh, np.asarray(las.z, np.float64) * fv, (ox * fh, oy * fh)


def _withheld(las) -> np.ndarray:
    try:
        return np.asarray(las.withheld, bool)
    except (AttributeError, ValueError):
        return np.zeros(len(las.points), bool)


def _filter_file(las, method: str, params, noise_params):
    """(ground, noise, excluded, seconds) for every point of an open laspy file."""
    from .registry import classify_ground

    x, y, z, origin = _read_metric(las)
    cls = np.asarray(las.classification)
    excluded = np.isin(cls, NOISE_CLASSES) | _withheld(las)
    n = len(x)
    t0 = time.perf_counter()
    idx = np.nonzero(~excluded)[0]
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
            g = classify_ground(x[sel], y[sel], z[sel], method, params, classification=cls[sel], origin=origin,
                                return_number=np.asarray(las.return_number)[sel],
                                number_of_returns=np.asarray(las.number_of_returns)[sel])
            ground[sel[g]] = True
    return ground, noise, excluded, time.perf_counter() - t0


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
