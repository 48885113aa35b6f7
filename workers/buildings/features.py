"""Covariance features of a point's k nearest neighbours (eigenvalues, normal, planarity), for the building classifier."""
from __future__ import annotations

import math

import numba
import numpy as np

from ..knn import Neighbours

__all__ = ["point_features"]

_PLANE_TOL = 0.1  # m: neighbours this close to the fitted plane are inliers
_MIN_INLIERS = 0.9
_MAX_CURVATURE = 0.02
_REFITS = 2  # refits of a feature plane on its inliers
_BLOCK = 1 << 16  # queries per neighbour search
_ANCHOR_MIN_NZ = 0.5  # the anchored planes (see _anchored_share) slope at most 60°: roofs, not facades
_NCOL = 9


# ----------------------------------------------------------------------------- features
@numba.njit(cache=True, nogil=True)
def _sym3_eig(a00, a01, a02, a11, a12, a22):
    """Eigenvalues (ascending) of a symmetric 3×3 matrix and the unit eigenvector of the smallest."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    if p2 <= 1e-30:
        return q, q, q, 0.0, 0.0, 1.0
    p = math.sqrt(p2 / 6.0)
    b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    if r <= -1.0:
        phi = math.pi / 3.0
    elif r >= 1.0:
        phi = 0.0
    else:
        phi = math.acos(r) / 3.0
    e1 = q + 2.0 * p * math.cos(phi)  # largest
    e3 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)  # smallest
    e2 = 3.0 * q - e1 - e3
    # eigenvector of e3: the largest cross product of two rows of (A − e3 I)
    r0x, r0y, r0z = a00 - e3, a01, a02
    r1x, r1y, r1z = a01, a11 - e3, a12
    r2x, r2y, r2z = a02, a12, a22 - e3
    c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    if n0 >= n1 and n0 >= n2:
        vx, vy, vz, nn = c0x, c0y, c0z, n0
    elif n1 >= n2:
        vx, vy, vz, nn = c1x, c1y, c1z, n1
    else:
        vx, vy, vz, nn = c2x, c2y, c2z, n2
    if nn <= 1e-30:
        return e3, e2, e1, 0.0, 0.0, 1.0
    s = 1.0 / math.sqrt(nn)
    return e3, e2, e1, vx * s, vy * s, vz * s


@numba.njit(cache=True, nogil=True)
def _covariance_features(x, y, z, multi, nbr, count, tol, anchor, out):
    """Covariance features of each query's neighbours (row o of ``nbr``, ``count[o]`` of them,
    in rank order) into row o of ``out``; its columns: count, λ1, λ2, λ3, normal z, inlier
    share, multi-return share, curvature, anchored share (:func:`_anchored_share`). The
    plane is refitted twice on the neighbours within 2·``tol`` of it, so that a point near
    a ridge gets its roof face's plane rather than the compromise across both faces. The
    anchored share only where ``anchor[o]`` (NaN elsewhere)."""
    for o in range(nbr.shape[0]):
        m = count[o]
        out[o, 0] = m
        out[o, 8] = _anchored_share(x, y, z, nbr[o], m, tol) if anchor[o] else np.nan
        if m < 3:
            for t in range(1, 8):
                out[o, t] = np.nan
            continue
        mx = 0.0
        my = 0.0
        mz = 0.0
        for t in range(m):
            j = nbr[o, t]
            mx += x[j]
            my += y[j]
            mz += z[j]
        mx /= m
        my /= m
        mz /= m
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        mu = 0.0
        for t in range(m):
            j = nbr[o, t]
            dx = x[j] - mx
            dy = y[j] - my
            dz = z[j] - mz
            a00 += dx * dx
            a01 += dx * dy
            a02 += dx * dz
            a11 += dy * dy
            a12 += dy * dz
            a22 += dz * dz
            mu += multi[j]
        e3, e2, e1, nx, ny, nz = _sym3_eig(a00 / m, a01 / m, a02 / m, a11 / m, a12 / m, a22 / m)
        out[o, 1] = e1
        out[o, 2] = e2
        out[o, 3] = e3
        out[o, 4] = abs(nz)
        out[o, 6] = mu / m
        s_all = e1 + e2 + e3
        out[o, 7] = e3 / s_all if s_all > 0 else np.nan
        for _ in range(_REFITS):
            c = 0
            px = 0.0
            py = 0.0
            pz = 0.0
            for t in range(m):
                j = nbr[o, t]
                if abs((x[j] - mx) * nx + (y[j] - my) * ny + (z[j] - mz) * nz) < 2.0 * tol:
                    c += 1
                    px += x[j]
                    py += y[j]
                    pz += z[j]
            if c < 5 or c == m:
                break
            px /= c
            py /= c
            pz /= c
            b00 = b01 = b02 = b11 = b12 = b22 = 0.0
            for t in range(m):
                j = nbr[o, t]
                if abs((x[j] - mx) * nx + (y[j] - my) * ny + (z[j] - mz) * nz) < 2.0 * tol:
                    dx = x[j] - px
                    dy = y[j] - py
                    dz = z[j] - pz
                    b00 += dx * dx
                    b01 += dx * dy
                    b02 += dx * dz
                    b11 += dy * dy
                    b12 += dy * dz
                    b22 += dz * dz
            f3, f2, f1, nx, ny, nz = _sym3_eig(b00 / c, b01 / c, b02 / c, b11 / c, b12 / c, b22 / c)
            mx = px
            my = py
            mz = pz
            out[o, 7] = f3 / (f1 + f2 + f3) if f1 + f2 + f3 > 0 else np.nan
        inl = 0
        for t in range(m):
            j = nbr[o, t]
            d = (x[j] - mx) * nx + (y[j] - my) * ny + (z[j] - mz) * nz
            if abs(d) < tol:
                inl += 1
        out[o, 5] = inl / m


@numba.njit(cache=True, nogil=True)
def _anchored_share(x, y, z, row, m, tol):
    """Best share of the other neighbours within ``tol`` of a plane through the query point
    (rank 0 of ``row``) and two of its neighbours, among planes sloping at most 60°.

    The three points that define a plane are not counted: (inliers − 3) / (m − 3), NaN
    below 5 neighbours. Robust where a least-squares plane is not: at a few points per
    roof face (sparse surveys) one neighbour across a ridge spoils the fit, not this."""
    if m < 5:
        return np.nan
    q = row[0]
    best = 0
    for a in range(1, m):
        ja = row[a]
        ax, ay, az = x[ja] - x[q], y[ja] - y[q], z[ja] - z[q]
        for b in range(a + 1, m):
            jb = row[b]
            bx, by, bz = x[jb] - x[q], y[jb] - y[q], z[jb] - z[q]
            nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
            nn = math.sqrt(nx * nx + ny * ny + nz * nz)
            if nn <= 1e-9 or abs(nz) < _ANCHOR_MIN_NZ * nn:
                continue  # (nearly) collinear, or steeper than a roof
            inl = 0
            for t in range(1, m):
                j = row[t]
                if t != a and t != b and abs((x[j] - x[q]) * nx + (y[j] - y[q]) * ny + (z[j] - z[q]) * nz) < tol * nn:
                    inl += 1
            best = max(best, inl)
    return best / (m - 3)


def point_features(x, y, z, multi, k: int = 16, radius: float = 1.5, tol: float = _PLANE_TOL,
                   query: np.ndarray | None = None) -> dict:
    """Covariance features of each point's ``k`` nearest neighbours within ``radius`` m (3-D).

    ``multi``: 1 for points of multi-return pulses. Returns arrays: ``count``, ``l1``,
    ``l2``, ``l3`` (eigenvalues, descending), ``planarity`` (λ2 − λ3)/λ1, ``scattering``
    λ3/λ1, ``linearity`` (λ1 − λ2)/λ1, ``curvature`` λ3/(λ1+λ2+λ3) (normal variation),
    ``normal_z`` (|nz|, 1 = horizontal plane), ``inliers`` (share of the neighbours within
    ``tol`` of the fitted plane), ``multi`` (share of them from multi-return pulses),
    ``anchored`` (the best share of the other neighbours within ``tol`` of a plane through the
    point and two neighbours, sloping at most 60°: NaN below 5 neighbours). NaN
    where fewer than 3 neighbours, or for points outside ``query`` (a boolean mask: the
    points whose features are wanted; all points serve as neighbours). The neighbours
    are chosen by (distance, position) (:class:`workers.knn.Neighbours`), so the result for a
    point does not depend on the order or on points beyond ``radius``.
    """
    n = len(x)
    out = np.full((n, _NCOL), np.nan)
    q = np.nonzero(np.ones(n, np.bool_) if query is None else np.asarray(query, np.bool_))[0]
    out[q] = _features(x, y, z, multi, q, k, radius, tol)
    return _feature_dict(out)


def _features(x, y, z, multi, query_idx, k: int, radius, tol: float, anchor=None) -> np.ndarray:
    """The raw features (columns of :func:`_covariance_features`) of the points ``query_idx``,
    each within ``radius`` (one value, or one per query point), from their neighbours in
    :class:`workers.knn.Neighbours`' (distance, position) order; the anchored share only
    for the queries where ``anchor`` (a boolean per query; default all)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    n = len(x)
    res = np.full((len(query_idx), _NCOL), np.nan)
    if n == 0 or len(query_idx) == 0:
        return res
    radii = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, np.float64), (len(query_idx),)))
    multi = np.ascontiguousarray(multi, np.float64)
    anchor = np.ones(len(query_idx), np.bool_) if anchor is None else np.ascontiguousarray(anchor, np.bool_)
    nb = Neighbours(x, y, z, int(k), cell=max(float(radii.min()) / 3.0, 0.25))  # cells of a third of the radius
    for b in range(0, len(query_idx), _BLOCK):  # neighbour lists of a block at a time: bounded memory
        sl = slice(b, b + _BLOCK)
        idx, count = nb.within(query_idx[sl], radii[sl])
        _covariance_features(nb.x, nb.y, nb.z, multi, idx, count, float(tol), anchor[sl], res[sl])
    return res


def _feature_dict(out: np.ndarray) -> dict:
    l1, l2, l3 = out[:, 1], out[:, 2], out[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = l1 + l2 + l3
        l1p = np.where(l1 > 0, l1, np.nan)
        return {
            "count": out[:, 0].astype(np.int64),
            "l1": l1, "l2": l2, "l3": l3,
            "planarity": (l2 - l3) / l1p,
            "scattering": l3 / l1p,
            "linearity": (l1 - l2) / l1p,
            "curvature": np.where(s > 0, l3 / np.where(s > 0, s, 1.0), np.nan),
            "normal_z": out[:, 4],
            "inliers": out[:, 5],
            "multi": out[:, 6],
            "anchored": out[:, 8],
        }
