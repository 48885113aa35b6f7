"""The k-NN search on several threads (bands of cell rows, issue #16.3): the same result, bit for bit."""
from __future__ import annotations

import numpy as np

from pointmill.workers import knn as K


def _cloud(n=30_000, seed=3):
    rng = np.random.default_rng(seed)
    x = np.round(rng.uniform(0, 60, n), 2)
    y = np.round(rng.uniform(0, 40, n), 2)
    z = np.round(np.sin(x / 7) * 3 + rng.normal(0, 0.3, n) + (rng.random(n) < 0.01) * 25, 2)
    return x, y, z


def test_bands_cover_every_row_once_with_balanced_points(monkeypatch):
    monkeypatch.setattr(K.os, "cpu_count", lambda: 4)
    monkeypatch.setattr(K, "THREAD_POINTS", 0)
    start = np.r_[0, np.cumsum(np.arange(1, 101))]  # 100 rows of 1 cell, row r holds r + 1 points
    bands = K._row_bands(start, 1, 100, int(start[-1]))
    assert bands[0][0] == 0 and bands[-1][1] == 100 and len(bands) == 4
    assert all(a[1] == b[0] for a, b in zip(bands, bands[1:]))
    counts = [start[b] - start[a] for a, b in bands]
    assert max(counts) - min(counts) < 150  # about n / 4 = 1262 each


def test_threaded_search_equals_one_thread(monkeypatch):
    x, y, z = _cloud()
    monkeypatch.setattr(K.os, "cpu_count", lambda: 3)
    monkeypatch.setattr(K, "THREAD_POINTS", 10 ** 12)
    m1, j1 = K._knn_mean(x, y, z, 8, 10.0, 8, 10.0, 3)
    d1, i1 = K.knn(x, y, z, 12, 5.0)
    monkeypatch.setattr(K, "THREAD_POINTS", 1000)
    m3, j3 = K._knn_mean(x, y, z, 8, 10.0, 8, 10.0, 3)
    d3, i3 = K.knn(x, y, z, 12, 5.0)
    assert np.array_equal(m1, m3) and np.array_equal(j1, j3)
    assert np.array_equal(d1, d3) and np.array_equal(i1, i3)
    assert np.isfinite(m1).all() and (d1[:, 0] > 0).mean() > 0.9
