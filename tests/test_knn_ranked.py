"""The ranked k-NN of :mod:`workers.knn` (the building features' search) against the search
buildings.py had of its own, kept here as the reference: the same neighbours, in the same order."""
from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from pointmill.workers.knn import TIE as _TIE
from pointmill.workers.knn import Neighbours, knn_within

from pointmill.testing.synthetic import make_scene, sample_points


@numba.njit(cache=True, inline="always")
def _before(x, y, z, a, b):
    """Point a comes before point b in (x, y, z) order: ties in distance are broken by
    position, not by the order points happen to come in."""
    if x[a] != x[b]:
        return x[a] < x[b]
    if y[a] != y[b]:
        return y[a] < y[b]
    return z[a] < z[b]


@numba.njit(cache=True)
def _old_search(x, y, z, dest, cstart, ccount, cx, cy, gx0, gy0, ncx, ncy, cell, k, radii, out_i, out_n, order):
    """buildings.py's own neighbour search until this commit, writing the neighbours."""
    n = x.shape[0]
    bd = np.empty(k)
    bj = np.empty(k, np.int64)
    for i in range(n):
        o = dest[i]
        if o < 0:
            continue
        radius = radii[o]
        r2max = radius * radius
        maxring = int(math.ceil(radius / cell))
        m = 0
        ring = 0
        while True:
            for gy in range(cy[i] - ring, cy[i] + ring + 1):
                if gy < 0 or gy >= ncy:
                    continue
                edge_y = gy == cy[i] - ring or gy == cy[i] + ring
                for gx in range(cx[i] - ring, cx[i] + ring + 1):
                    if gx < 0 or gx >= ncx:
                        continue
                    if not edge_y and gx != cx[i] - ring and gx != cx[i] + ring:
                        continue  # inner cells were searched in earlier rings
                    c = gy * ncx + gx
                    # cells are sorted by z: only the slab within the current bound
                    rb = math.sqrt(bd[k - 1]) if m == k else radius
                    lo_ = cstart[c]
                    hi_ = cstart[c] + ccount[c]
                    zlo = z[i] - rb
                    while lo_ < hi_:
                        mid = (lo_ + hi_) // 2
                        if z[mid] < zlo:
                            lo_ = mid + 1
                        else:
                            hi_ = mid
                    zhi = z[i] + rb
                    for j in range(lo_, cstart[c] + ccount[c]):
                        if z[j] > zhi:
                            break
                        dx = x[j] - x[i]
                        dy = y[j] - y[i]
                        dz = z[j] - z[i]
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 > r2max:
                            continue
                        if m == k and (d2 > bd[k - 1] + _TIE or (abs(d2 - bd[k - 1]) <= _TIE
                                                                  and not _before(x, y, z, j, bj[k - 1]))):
                            continue
                        # insert, keeping (d2, position) sorted
                        p = m if m < k else k - 1
                        while p > 0 and (bd[p - 1] > d2 + _TIE or (abs(bd[p - 1] - d2) <= _TIE
                                                                    and _before(x, y, z, j, bj[p - 1]))):
                            if p < k:
                                bd[p] = bd[p - 1]
                                bj[p] = bj[p - 1]
                            p -= 1
                        bd[p] = d2
                        bj[p] = j
                        if m < k:
                            m += 1
            # every point closer than the block's nearest side has been seen
            done_r = min(x[i] - (gx0 + cx[i] - ring) * cell, (gx0 + cx[i] + ring + 1) * cell - x[i],
                         y[i] - (gy0 + cy[i] - ring) * cell, (gy0 + cy[i] + ring + 1) * cell - y[i])
            if ring >= maxring or (m == k and bd[k - 1] <= done_r * done_r):
                break
            ring += 1
        out_n[o] = m
        for t in range(m):
            out_i[o, t] = order[bj[t]]


@numba.njit(cache=True)
def _order_by_cell_then_z(key, z, ncell):
    """Indices sorting points by ``key`` (counting sort), then by ``z`` within a key."""
    n = key.shape[0]
    count = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        count[key[i] + 1] += 1
    for c in range(ncell):
        count[c + 1] += count[c]
    start = count.copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[start[key[i]]] = i
        start[key[i]] += 1
    for c in range(ncell):  # insertion sort by z: cells hold a few dozen points
        lo, hi = count[c], count[c + 1]
        for a in range(lo + 1, hi):
            v = order[a]
            zv = z[v]
            b = a - 1
            while b >= lo and z[order[b]] > zv:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = v
    return order


def old_neighbours(x, y, z, query_idx, k, radius):
    """The reference: buildings' ``_features`` grid and search, returning (indices, count)."""
    n = len(x)
    out_i = np.full((len(query_idx), k), -1, np.int64)
    out_n = np.zeros(len(query_idx), np.int64)
    radii = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, np.float64), (len(query_idx),)))
    cell = max(float(radii.min()) / 3.0, 0.25)
    gx = np.floor(x / cell).astype(np.int64)
    gy = np.floor(y / cell).astype(np.int64)
    gx0, gy0 = gx.min(), gy.min()
    gx -= gx0
    gy -= gy0
    ncx, ncy = int(gx.max()) + 1, int(gy.max()) + 1
    key = gy * ncx + gx
    order = _order_by_cell_then_z(key, z, ncx * ncy)
    ccount = np.bincount(key, minlength=ncx * ncy).astype(np.int64)
    cstart = np.concatenate([[0], np.cumsum(ccount)[:-1]]).astype(np.int64)
    dest = np.full(n, -1, np.int64)
    dest[query_idx] = np.arange(len(query_idx))
    _old_search(x[order], y[order], z[order], dest[order], cstart, ccount, gx[order], gy[order], int(gx0), int(gy0),
                ncx, ncy, cell, int(k), radii, out_i, out_n, order)
    return out_i, out_n


def _scene_points(seed, kind, density, origin):
    b = (500000.0, 5700000.0, 500120.0, 5700120.0)
    scene = make_scene(seed=seed, bounds=b, kind=kind)
    pts = sample_points(scene, density=density, seed=seed)
    hag = pts["z"] - scene.terrain(pts["x"], pts["y"])
    e = hag >= 2.0  # the classifier's elevated points
    return pts["x"][e] - origin[0], pts["y"][e] - origin[1], pts["z"][e]


@pytest.mark.parametrize(("seed", "kind", "density", "origin"), [
    (1, "urban", 10.0, (500000.0, 5700000.0)),
    (2, "urban", 20.0, (500030.0, 5700030.0)),  # negative local coordinates (a buffer)
    (3, "forest", 8.0, (500000.0, 5700000.0)),
])
def test_ranked_knn_equals_buildings_old_search(seed, kind, density, origin):
    x, y, z = _scene_points(seed, kind, density, origin)
    rng = np.random.default_rng(seed)
    q = np.sort(rng.choice(len(x), len(x) // 4, replace=False))
    radii = rng.uniform(1.5, 4.0, len(q))  # per query, as the classifier's density-adaptive radius
    for k, radius in ((16, radii), (10, 1.5), (30, 2.5)):
        ref_i, ref_n = old_neighbours(x, y, z, q, k, radius)
        new_i, new_n = knn_within(x, y, z, q, k, radius)
        assert ref_n.min() < k and ref_n.max() == k  # both regimes: k found and fewer within the radius
        np.testing.assert_array_equal(new_n, ref_n)
        np.testing.assert_array_equal(new_i, ref_i)


def test_ranked_knn_ties_broken_by_position_not_by_order():
    # a 7 cm lattice: many exact ties in distance
    g = np.arange(30) * 0.07
    x, y, z = (a.ravel() for a in np.meshgrid(g, g, np.array([0.0, 0.07, 0.14])))
    q = np.arange(0, len(x), 7)
    ref_i, ref_n = old_neighbours(x, y, z, q, 12, 0.3)
    new_i, new_n = knn_within(x, y, z, q, 12, 0.3)
    np.testing.assert_array_equal(new_n, ref_n)
    np.testing.assert_array_equal(new_i, ref_i)
    perm = np.random.default_rng(0).permutation(len(x))
    inv = np.argsort(perm)
    p_i, p_n = knn_within(x[perm], y[perm], z[perm], inv[q], 12, 0.3)
    np.testing.assert_array_equal(p_n, new_n)
    np.testing.assert_array_equal(np.where(p_i >= 0, perm[np.maximum(p_i, 0)], -1), new_i)
    # the point itself first, then by distance
    r = len(q) // 2
    i0 = q[r]
    d = np.sqrt((x[new_i[r]] - x[i0]) ** 2 + (y[new_i[r]] - y[i0]) ** 2 + (z[new_i[r]] - z[i0]) ** 2)
    assert new_i[r, 0] == i0 and new_n[r] == 12 and np.all(np.diff(d) >= -1e-12)


def test_ranked_knn_brute_force():
    rng = np.random.default_rng(5)
    x, y, z = rng.uniform(0, 20, 3000), rng.uniform(-5, 15, 3000), rng.uniform(0, 3, 3000)
    q = np.arange(0, 3000, 3)
    idx, cnt = Neighbours(x, y, z, 8).within(q, 1.2)
    assert cnt.min() < 8 and cnt.max() == 8
    for row, i in enumerate(q):
        d2 = (x - x[i]) ** 2 + (y - y[i]) ** 2 + (z - z[i]) ** 2
        inside = np.nonzero(d2 <= 1.2 ** 2)[0]
        best = inside[np.lexsort((z[inside], y[inside], x[inside], d2[inside]))][:8]
        assert cnt[row] == len(best)
        np.testing.assert_array_equal(idx[row, :cnt[row]], best)
        assert np.all(idx[row, cnt[row]:] == -1)


@pytest.mark.realdata
def test_ranked_knn_equals_old_search_on_an_ign_tile(shared_data):
    """A survey on a centimetre grid: exact ties in distance are common."""
    laspy = pytest.importorskip("laspy")
    tiles = sorted((shared_data / "ign").glob("test_data_770*.laz"))
    if not tiles:
        pytest.skip("IGN sample tiles absent")
    las = laspy.read(str(tiles[0]))
    c = np.asarray(las.classification)
    e = np.isin(c, (3, 4, 5, 6))  # the vendor's elevated points, as the classifier's
    ox, oy = float(np.floor(las.x.min())), float(np.floor(las.y.min()))
    x, y, z = np.asarray(las.x)[e] - ox, np.asarray(las.y)[e] - oy, np.asarray(las.z, np.float64)[e]
    q = np.arange(0, len(x), 11)
    rng = np.random.default_rng(0)
    for k, radius in ((16, rng.uniform(1.5, 4.0, len(q))), (10, 1.5)):
        ref_i, ref_n = old_neighbours(x, y, z, q, k, radius)
        new_i, new_n = knn_within(x, y, z, q, k, radius)
        np.testing.assert_array_equal(new_n, ref_n)
        np.testing.assert_array_equal(new_i, ref_i)
