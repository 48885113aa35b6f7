"""Noise stage: outliers found, ground kept, seam-free, and low outliers never reach the DTM."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree

from pointmill.workers import raster
from pointmill.workers.ground import classify_ground, resolve
from pointmill.workers.noise import NoiseParams, classify_noise, knn, noise_report
from pointmill.testing.synthetic import make_scene, sample_points

ORIGIN = (500000.0, 5700000.0)


def _scene(kind="urban", size=200.0, density=4.0, seed=11, outliers=0.01):
    b = (ORIGIN[0], ORIGIN[1], ORIGIN[0] + size, ORIGIN[1] + size)
    scene = make_scene(seed, b, kind=kind)
    return scene, sample_points(scene, density=density, outlier_fraction=outliers)


@pytest.mark.parametrize("kind", ["urban", "steep"])
def test_outliers_found_and_real_points_kept(kind):
    _, pts = _scene(kind, density=3.0 if kind == "steep" else 4.0)
    x, y, z = pts["x"] - ORIGIN[0], pts["y"] - ORIGIN[1], pts["z"]
    noise = classify_noise(x, y, z)
    out = pts["classification"] == 7
    assert out.sum() > 500
    assert (noise & out).sum() / out.sum() >= 0.97
    # false alarms: under 0.3 % of real points, and almost never true ground
    assert (noise & ~out).sum() / (~out).sum() <= 0.003
    assert (noise & pts["ground"]).sum() / pts["ground"].sum() <= 0.001


def test_low_and_high_tests_separately():
    rng = np.random.default_rng(1)
    n = 20000
    x, y = rng.uniform(0, 100, n), rng.uniform(0, 100, n)
    z = 0.05 * x + rng.normal(0, 0.03, n)
    z[:20] -= rng.uniform(5, 50, 20)   # low outliers
    z[20:40] += rng.uniform(20, 90, 20)  # birds
    rep = noise_report(x, y, z)
    assert rep["low"][:20].all() and not rep["low"][20:].any()
    assert rep["high"][20:40].all() and not rep["high"][:20].any() and not rep["high"][40:].any()
    # a ditch 1.5 m wide and 4 m deep is terrain, not noise
    ditch = (x > 50) & (x < 51.5)
    z2 = z.copy()
    z2[ditch] -= 4.0
    rep2 = noise_report(x[40:], y[40:], z2[40:])
    assert not rep2["low"][ditch[40:]].any()


def test_disabled_and_validation():
    x = np.arange(10.0)
    assert not classify_noise(x, x, x, NoiseParams(enabled=False)).any()
    with pytest.raises(ValidationError) as e:
        NoiseParams(sor_k=0)
    assert e.value.errors()[0]["loc"] == ("sor_k",)
    with pytest.raises(ValidationError):
        NoiseParams(bogus=1)
    p = NoiseParams()
    assert p.neighbourhood() >= max(p.isolated_radius, p.sor_max_distance)
    assert NoiseParams(enabled=False).neighbourhood() == 0.0


def test_knn_matches_kdtree():
    rng = np.random.default_rng(2)
    x, y, z = rng.uniform(0, 50, 3000), rng.uniform(0, 50, 3000), rng.uniform(0, 20, 3000)
    d, i = knn(x, y, z, 8, 6.0)
    P = np.column_stack([x, y, z])
    dd, ii = cKDTree(P).query(P, k=9, distance_upper_bound=6.0)
    assert np.allclose(d, dd[:, 1:])
    ok = np.isfinite(d)
    assert np.array_equal(i[ok], ii[:, 1:][ok])
    d2, _ = knn(x, y, z, 5, 4.0, use_z=False)
    dd2, _ = cKDTree(P[:, :2]).query(P[:, :2], k=6, distance_upper_bound=4.0)
    assert np.allclose(d2, dd2[:, 1:])


def test_noise_one_chunk_equals_nine():
    tile = 100.0
    _, pts = _scene(size=300.0, density=2.0, seed=4)
    p = NoiseParams()
    buf = p.neighbourhood()
    X, Y, Z = pts["x"], pts["y"], pts["z"]
    n1 = classify_noise(X - ORIGIN[0], Y - ORIGIN[1], Z, p)
    n9 = np.zeros_like(n1)
    for i in range(3):
        for j in range(3):
            ox, oy = ORIGIN[0] + i * tile, ORIGIN[1] + j * tile
            m = (X >= ox - buf) & (X < ox + tile + buf) & (Y >= oy - buf) & (Y < oy + tile + buf)
            nn = classify_noise(X[m] - ox, Y[m] - oy, Z[m], p)
            idx = np.nonzero(m)[0]
            inside = (X[idx] >= ox) & (X[idx] < ox + tile) & (Y[idx] >= oy) & (Y[idx] < oy + tile)
            n9[idx[inside]] = nn[inside]
    assert np.array_equal(n1, n9)


# thresholds low enough that many verdicts are close calls: any point left out of a window shows
_TOUCHY = dict(sor_multiplier=0.3, sor_min_ratio=1.0, low_threshold=0.2, high_threshold=0.5)


@pytest.mark.parametrize("params", [NoiseParams(), NoiseParams(isolated=True, low_rank=3, **_TOUCHY),
                                    NoiseParams(sor_cell=7.0, sor_window_cells=1, low_cell=0.7, low_passes=2,
                                                **_TOUCHY)])
def test_noise_of_a_box_equals_the_whole_run_there(params):
    """``need``: the verdicts of the points in a box, from the points they depend on only, are those
    of a run over every point (the noise tasks and the chunks' rest ask for their tiles only)."""
    _, pts = _scene(size=160.0, density=3.0, seed=7, outliers=0.02)
    ox, oy = ORIGIN[0] + 3.3, ORIGIN[1] - 1.7  # a local origin off the cells
    x, y, z = pts["x"] - ox, pts["y"] - oy, pts["z"]
    whole = classify_noise(x, y, z, params, origin=(ox, oy))
    assert whole.sum() > 50
    for box in [(40.0, 35.0, 100.0, 90.0), (-10.0, -10.0, 30.0, 170.0), (61.3, 70.0, 61.3, 75.5), (500, 500, 600, 600)]:
        got = classify_noise(x, y, z, params, origin=(ox, oy), need=box)
        inside = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
        assert np.array_equal(got[inside], whole[inside])
        assert not got[~inside].any()
    # a box with some noise in it
    box = (20.0, 20.0, 120.0, 120.0)
    inside = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
    assert whole[inside].sum() > 20


@pytest.mark.parametrize("method", ["smrf", "pmf", "csf", "ptin"])
def test_low_outliers_do_not_move_the_dtm(method):
    """Low outliers 5–50 m below ground: noise + ground filter keep the DTM within 0.05 m."""
    tile = 160.0
    _, clean = _scene("urban", size=tile, density=4.0, seed=8, outliers=0.0)
    rng = np.random.default_rng(9)
    n = len(clean["x"])
    k = n // 100  # 1 % low outliers below the true ground at random places
    pick = rng.choice(np.nonzero(clean["ground"])[0], k, replace=False)
    ox, oy = rng.uniform(-0.3, 0.3, k), rng.uniform(-0.3, 0.3, k)
    dirty = {key: np.concatenate([v, v[pick]]) for key, v in clean.items()}
    dirty["x"][n:] += ox
    dirty["y"][n:] += oy
    dirty["z"][n:] -= rng.uniform(5, 50, k)
    dirty["return_number"][n:] = 1
    dirty["number_of_returns"][n:] = 1
    win = raster.RasterWindow(tile=tile, cell=1.0, buffer=0.0)
    params = resolve(method)

    def dtm(pts):
        x, y, z = pts["x"] - ORIGIN[0], pts["y"] - ORIGIN[1], pts["z"]
        noise = classify_noise(x, y, z)
        keep = ~noise
        g = np.zeros(len(x), bool)
        g[keep] = classify_ground(x[keep], y[keep], z[keep], method, params,
                                  return_number=pts["return_number"][keep],
                                  number_of_returns=pts["number_of_returns"][keep])
        return raster.dtm(win, x[g], y[g], z[g]).z, g

    d0, _ = dtm(clean)
    d1, g1 = dtm(dirty)
    assert not g1[n:].any(), "a low outlier was classified as ground"
    diff = np.abs(d1 - d0)
    assert np.nanmax(diff) <= 0.05


def _brute_knn_d(x, y, z, k, bound):
    """Exact k-NN distances as the noise stage defines them, by brute force in numpy:
    squared distances dx² + dy² (+ dz²) in local coordinates x − x.min(), y − y.min(),
    the point itself excluded (duplicates are not), inf beyond ``bound``."""
    px, py = x - x.min(), y - y.min()
    out = np.empty((len(x), k))
    for s in range(0, len(x), 500):
        e = min(s + 500, len(x))
        dx = px[None, :] - px[s:e, None]
        dy = py[None, :] - py[s:e, None]
        dz = z[None, :] - z[s:e, None]
        d2 = dx * dx + dy * dy
        d2 += dz * dz
        d2[np.arange(e - s), np.arange(s, e)] = np.inf
        d2 = np.sort(d2, axis=1)[:, :k]
        out[s:e] = np.where(d2 <= bound * bound, np.sqrt(d2), np.inf)
    return out


def _awkward_cloud(n=2500, seed=5):
    """Ground, a wall, a tree-like column, duplicated points and high outliers."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 40, n), rng.uniform(0, 40, n)
    z = 0.02 * x + rng.normal(0, 0.05, n)
    x[:300] = 20.0 + rng.normal(0, 0.02, 300)
    z[:300] = rng.uniform(0, 12, 300)
    x[300:400], y[300:400] = 8.0 + rng.normal(0, 1.0, 100), 30.0 + rng.normal(0, 1.0, 100)
    z[300:400] = rng.uniform(2, 10, 100)
    x[400:450], y[400:450], z[400:450] = x[450:500], y[450:500], z[450:500]
    z[500:520] += rng.uniform(15, 40, 20)
    return x, y, z


@pytest.mark.parametrize("k", [1, 3, 8, 12])
def test_knn_and_sor_statistics_are_exact(k):
    """knn and the fused SOR statistics (k <= 8: the register kernel; above: the generic
    one) equal a brute-force search bit for bit, and the mean is numpy's own."""
    from pointmill.workers.noise import _knn_mean

    x, y, z = _awkward_cloud()
    ref = _brute_knn_d(x, y, z, k, 6.0)
    d, i = knn(x, y, z, k, 6.0)
    assert np.array_equal(d, ref)
    ok = i >= 0
    assert np.array_equal(ok, np.isfinite(d))
    j = np.nonzero(ok)
    dd = np.sqrt((x[i[j]] - x[j[0]]) ** 2 + (y[i[j]] - y[j[0]]) ** 2 + (z[i[j]] - z[j[0]]) ** 2)
    assert np.allclose(dd, d[j]) and not (i[j] == j[0]).any()
    for nmean in sorted({1, min(k, 8), k}):
        m, dj = _knn_mean(x, y, z, k, 6.0, nmean, 4.0, k - 1)
        assert np.array_equal(m, np.minimum(ref[:, :nmean], 4.0).mean(axis=1))
        assert np.array_equal(dj, ref[:, k - 1])


def _outside_reference(x, y, z, cell, radius, dz, rank, passes):
    """The low/high test exactly as specified, every window cell counted for every point."""
    import math

    n = len(x)
    h = max(1, math.ceil(radius / cell - 1e-9))
    gx = np.floor(x / cell).astype(np.int64)
    gy = np.floor(y / cell).astype(np.int64)
    gx -= gx.min()
    gy -= gy.min()
    ncx, ncy = int(gx.max()) + 1, int(gy.max()) + 1
    cid = gy * ncx + gx
    flagged = np.zeros(n, bool)
    for _ in range(passes):
        keep = np.nonzero(~flagged)[0]
        zk, ck = z[keep], cid[keep]
        o = np.lexsort((zk, ck))
        cs, zs = ck[o], zk[o]
        first = np.r_[True, cs[1:] != cs[:-1]]
        second = np.r_[False, ~first[1:] & first[:-1]]
        m1 = np.full(ncx * ncy, np.inf)
        m2 = np.full(ncx * ncy, np.inf)
        m1[cs[first]] = zs[first]
        m2[cs[second]] = zs[second]
        below = np.zeros(len(keep), np.int64)
        seen = np.zeros(len(keep), np.int64)
        for dj in range(-h, h + 1):
            for di in range(-h, h + 1):
                ii, jj = gx[keep] + di, gy[keep] + dj
                inside = (ii >= 0) & (ii < ncx) & (jj >= 0) & (jj < ncy)
                c = np.where(inside, jj * ncx + ii, 0)
                v = np.where(m1[c] == zk, m2[c], m1[c]) if di == 0 and dj == 0 else m1[c]
                v = np.where(inside, v, np.inf)
                seen += v < np.inf
                below += v < zk + dz
        new = (seen >= rank - 1) & (below < rank - 1)
        if not new.any():
            break
        flagged[keep[new]] = True
    return flagged


@pytest.mark.parametrize("rank", [2, 3])
def test_low_high_equal_the_plain_definition(rank):
    """The per-cell, incremental low/high kernel flags exactly what counting every window
    cell for every point, pass after pass, flags (clusters at several depths, birds)."""
    from pointmill.workers.noise import _outside

    rng = np.random.default_rng(3)
    n = 30000
    x, y = rng.uniform(0, 120, n), rng.uniform(0, 120, n)
    z = 0.03 * x + np.sin(y / 9.0) + rng.normal(0, 0.05, n)
    z[:60] -= rng.uniform(4, 40, 60)  # single low outliers
    for t in range(10):  # small clusters, each deeper than the last: peeled one pass at a time
        sl = slice(100 + 12 * t, 112 + 12 * t)
        x[sl] = x[100 + 12 * t] + rng.uniform(0, 1.8, 12)
        y[sl] = y[100 + 12 * t] + rng.uniform(0, 1.8, 12)
        z[sl] -= 5.0 + 4.0 * (np.arange(12) % 3)
    z[300:360] += rng.uniform(20, 80, 60)  # birds
    z[360:372] = z[360] + 30.0  # a flock in one place
    x[360:372], y[360:372] = x[360] + rng.uniform(0, 2, 12), y[360] + rng.uniform(0, 2, 12)
    for passes in (1, 3):
        low = _outside(x, y, z, 1.0, 3.0, 3.0, rank, passes)
        assert np.array_equal(low, _outside_reference(x, y, z, 1.0, 3.0, 3.0, rank, passes))
        assert low[:60].sum() >= 50
        high = _outside(x, y, -z, 1.0, 3.0, 15.0, rank, passes)
        assert np.array_equal(high, _outside_reference(x, y, -z, 1.0, 3.0, 15.0, rank, passes))
        assert high[300:360].sum() >= 50


@pytest.mark.parametrize("min_neighbours", [3, 12])
def test_isolated_and_sor_follow_the_knn_distances(min_neighbours):
    """With the isolated test on (k = max(sor_k, isolated_min_neighbours)), both verdicts
    equal those computed from the public knn's (n, k) distances."""
    from pointmill.workers.noise import _local_stats

    _, pts = _scene(size=120.0, density=3.0, seed=6)
    x, y, z = pts["x"] - ORIGIN[0], pts["y"] - ORIGIN[1], pts["z"]
    # sparse patch: points with few neighbours within the radius
    keep = ~((x > 30) & (x < 60) & (y > 30) & (y < 60)) | (np.arange(len(x)) % 40 == 0)
    x, y, z = x[keep], y[keep], z[keep]
    p = NoiseParams(isolated=True, isolated_min_neighbours=min_neighbours, isolated_radius=4.0)
    k = max(p.sor_k, p.isolated_min_neighbours)
    dist, _ = knn(x, y, z, k, max(p.sor_max_distance, p.isolated_radius))
    d = np.minimum(dist[:, : p.sor_k], p.sor_max_distance).mean(axis=1)
    mu, sd = _local_stats(x, y, d, p)
    sor = (d > mu + p.sor_multiplier * sd) & (d > p.sor_min_ratio * mu)
    j = p.isolated_min_neighbours - 1
    far = dist[:, j] > p.isolated_radius
    far_frac, _ = _local_stats(x, y, far.astype(np.float64), p)
    iso = far & (far_frac < 0.5) & (dist[:, j] > p.isolated_ratio * mu)
    rep = noise_report(x, y, z, p)
    assert np.array_equal(rep["sor"], sor) and np.array_equal(rep["isolated"], iso)
    assert sor.any()
