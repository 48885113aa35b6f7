"""PTIN: progressive TIN densification (Axelsson 2000).

1. Seeds: the lowest candidate point of each ``seed_cell`` cell (floor(X / seed_cell) of
   the absolute coordinates; ties: the lowest x, then y). Axelsson makes the cells larger than the largest building so that
   each holds some ground; here the cells are small (steep terrain needs dense seeds) and
   seeds on objects narrower than ``max_building_size`` are dropped instead: those more
   than ``seed_height`` above the opening of the seed surface (octagon of radius
   max_building_size / 2).
2. A Delaunay TIN of the ground points so far (``startinpy``, incremental insertion).
3. Each remaining candidate is located in its triangle and tested: its distance ``d`` to
   the triangle's plane and the largest of the three angles between the plane and the
   lines from the point to the vertices (arcsin(d / distance)). Points with
   ``d ≤ iteration_distance`` and angle ≤ ``iteration_angle`` join the ground, all at
   once (batch insertion per iteration, vectorised), and the TIN is updated.
   Triangles whose longest edge is already shorter than ``min_edge`` are not densified
   further (their small facets would make the angle test reject measurement noise).
4. Repeat until no point is added or ``max_iterations`` is reached.

Candidates are last/only returns when return numbers are given. Points outside the TIN
(beyond the seeds' convex hull, only at the edges of the data), or in a facet whose
circumcircle is wider than 3·seed_cell (the hull's slivers, whose shape depends on
far-away points), are tested against their nearest ground vertex instead (ties: the
lowest, then x, then y). Seeds, insertion order and a point on an edge shared by two
facets are decided by global keys, so every chunk resolves them alike. Seam-free in
practice with a buffer of :meth:`PtinParams.neighbourhood` (the real-data seam tests check
it): a kept facet depends only on the points inside its circumcircle, but the
densification iterates, so its reach is not bounded by construction.
Defaults follow TerraScan's (max building size 60 m, iteration angle 6°, distance 1.4 m).

Cost: the TIN is built once, by batch insertions. After each batch only the candidates
whose facet changed (those in the new triangles, found through a bucket grid of just those
triangles) and those outside the TIN are tested again; the others keep their verdict,
which is what a full re-test would give (up to which of two facets a point lying exactly on
their common edge is tested against). The nearest ground point (for candidates
outside the TIN) comes from a bucket grid (ties: the lowest point id). All per-point work is
in numba; what remains is startinpy's insertion and its triangle list, fetched once per
iteration.
"""
from __future__ import annotations

import math

import numba
import numpy as np
from pydantic import Field

from .registry import GroundParams, register


class PtinParams(GroundParams):
    """Parameters of progressive TIN densification."""

    seed_cell: float = Field(10.0, gt=0, le=500, description="seed cell (m): each holds one seed, its lowest point")
    max_building_size: float = Field(60.0, ge=0, le=1000, description="seeds on objects narrower than this (m) are dropped (0: keep all)")
    seed_height: float = Field(2.5, gt=0, le=100, description="a seed this far (m) above the opening of the seed surface is an object")
    iteration_angle: float = Field(6.0, gt=0, lt=90, description="largest angle (degrees) from a facet to a new point's vertices")
    iteration_distance: float = Field(1.4, gt=0, le=50, description="largest distance (m) from a facet to a new point")
    min_edge: float = Field(2.0, ge=0, le=100, description="facets whose edges are all shorter (m) are not densified further")
    final_distance: float = Field(0.3, ge=0, le=10, description="after densification, points this close (m) to the TIN join the ground")
    max_iterations: int = Field(10, ge=1, le=500, description="densification rounds (later rounds add few points)")
    last_returns_only: bool = Field(True, description="only last (and only) returns can be ground, when return numbers are given")

    def seed_radius_cells(self) -> int:
        return math.ceil(self.max_building_size / (2 * self.seed_cell) - 1e-9)

    def neighbourhood(self) -> float:
        # seed filter: an opening of 2·r seed cells; densification: facets up to
        # 3·seed_cell long and their neighbours
        return (2 * self.seed_radius_cells() + 1) * self.seed_cell + 3.0 * self.seed_cell + 10.0


PRESETS = {
    "urban": dict(max_building_size=80.0, iteration_angle=6.0, iteration_distance=1.0),
    "rural": dict(max_building_size=40.0, iteration_angle=10.0, iteration_distance=1.4),
    "forest": dict(max_building_size=30.0, iteration_angle=12.0, iteration_distance=1.5),
    "steep": dict(max_building_size=20.0, seed_height=5.0, iteration_angle=20.0, iteration_distance=2.0, min_edge=3.0),
}


# -- triangles and point location (numba) ------------------------------------------------
#
# The TIN lives in startinpy; here we keep a copy of its vertex coordinates (vertex ids are
# given in insertion order; exact xy duplicates are filtered out before insertion so that
# the ids stay predictable) and, per candidate, the facet holding it and that facet's
# verdict. After a batch insertion the new triangles are exactly those with a new vertex,
# and they cover exactly the destroyed ones. So a candidate strictly inside a new triangle
# has lost its facet, one in no new triangle keeps it (and its verdict), and one on the
# edge of a new triangle has lost it iff its facet's centroid lies in a new triangle. Only
# the candidates whose facet changed, and those outside the TIN, are tested again.

@numba.njit(cache=True, nogil=True)
def _new_triangles(tri, nv0):
    """The rows of ``tri`` with a vertex id above ``nv0`` (the triangles made since)."""
    nt = tri.shape[0]
    pick = np.empty(nt, np.int64)
    m = 0
    for t in range(nt):
        if tri[t, 0] > nv0 or tri[t, 1] > nv0 or tri[t, 2] > nv0:
            pick[m] = t
            m += 1
    out = np.empty((m, 3), np.int64)
    for k in range(m):
        t = pick[k]
        out[k, 0] = tri[t, 0]
        out[k, 1] = tri[t, 1]
        out[k, 2] = tri[t, 2]
    return out


@numba.njit(cache=True, nogil=True)
def _triangle_grid(tri, px, py, max_edge2, limit):
    """(x0, y0, cell, nx, ny) of a bucket grid for the triangles: cells about the mean
    size of the short triangles (the result does not depend on it), at most ``limit``."""
    m = tri.shape[0]
    if m == 0:
        return 0.0, 0.0, 1.0, 1, 1
    xmin = ymin = np.inf
    xmax = ymax = -np.inf
    s_short = 0.0
    n_short = 0
    s_all = 0.0
    for t in range(m):
        a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
        ax, ay, bx, by, cx, cy = px[a], py[a], px[b], py[b], px[c], py[c]
        xmin = min(xmin, min(ax, min(bx, cx)))
        xmax = max(xmax, max(ax, max(bx, cx)))
        ymin = min(ymin, min(ay, min(by, cy)))
        ymax = max(ymax, max(ay, max(by, cy)))
        area = 0.5 * abs((bx - ax) * (cy - ay) - (cx - ax) * (by - ay))
        e1 = (bx - ax) ** 2 + (by - ay) ** 2
        e2 = (cx - ax) ** 2 + (cy - ay) ** 2
        e3 = (cx - bx) ** 2 + (cy - by) ** 2
        s_all += area
        if max(e1, max(e2, e3)) <= max_edge2:
            s_short += area
            n_short += 1
    mean = s_short / n_short if n_short > 0 else s_all / m
    g = max(math.sqrt(mean), 1e-3)
    w = xmax - xmin
    h = ymax - ymin
    while (int(w / g) + 1) * (int(h / g) + 1) > limit:
        g *= 1.25
    return xmin, ymin, g, int(w / g) + 1, int(h / g) + 1


@numba.njit(cache=True, nogil=True, inline="always")
def _triangle_cells(tri, t, px, py, x0, y0, g, nx, ny):
    """Column and row range (inclusive, clipped to the grid) of triangle t's bounding box."""
    a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
    i0 = int((min(px[a], min(px[b], px[c])) - x0) / g)
    i1 = int((max(px[a], max(px[b], px[c])) - x0) / g)
    j0 = int((min(py[a], min(py[b], py[c])) - y0) / g)
    j1 = int((max(py[a], max(py[b], py[c])) - y0) / g)
    return max(i0, 0), min(i1, nx - 1), max(j0, 0), min(j1, ny - 1)


@numba.njit(cache=True, nogil=True)
def _bucket_triangles(tri, px, py, x0, y0, g, nx, ny):
    """Bucket triangle ids by the grid cells their bounding boxes cover (CSR arrays)."""
    nt = tri.shape[0]
    counts = np.zeros(nx * ny + 1, np.int64)
    for t in range(nt):
        i0, i1, j0, j1 = _triangle_cells(tri, t, px, py, x0, y0, g, nx, ny)
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                counts[j * nx + i + 1] += 1
    for k in range(1, nx * ny + 1):
        counts[k] += counts[k - 1]
    fill = counts[:-1].copy()
    ids = np.empty(counts[-1], np.int64)
    for t in range(nt):
        i0, i1, j0, j1 = _triangle_cells(tri, t, px, py, x0, y0, g, nx, ny)
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                ids[fill[j * nx + i]] = t
                fill[j * nx + i] += 1
    return counts, ids


@numba.njit(cache=True, nogil=True, inline="always")
def _find(x, y, tri, px, py, counts, ids, x0, y0, g, nx, ny):
    """(the bucketed triangle holding (x, y), edges included, or −1; the smallest
    barycentric coordinate of (x, y) in it). A point on an edge or vertex of several
    gets the one whose centroid is lowest in x, then y: the same in every chunk."""
    i = int((x - x0) / g)
    j = int((y - y0) / g)
    if i < 0 or j < 0 or i >= nx or j >= ny:
        return -1, 0.0
    c = j * nx + i
    best = -1
    blmin = 0.0
    bcx = np.inf
    bcy = np.inf
    for k in range(counts[c], counts[c + 1]):
        t = ids[k]
        a, b, cc = tri[t, 0], tri[t, 1], tri[t, 2]
        ax, ay = px[a], py[a]
        bx, by = px[b], py[b]
        cx, cy = px[cc], py[cc]
        det = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        if det == 0.0:
            continue
        l1 = ((bx - x) * (cy - y) - (cx - x) * (by - y)) / det
        l2 = ((cx - x) * (ay - y) - (ax - x) * (cy - y)) / det
        l3 = 1.0 - l1 - l2
        eps = -1e-12
        if l1 < eps or l2 < eps or l3 < eps:
            continue
        lmin = min(l1, min(l2, l3))
        if lmin >= 1e-9:
            return t, lmin  # strictly inside: the only one
        gx = ax + bx + cx
        gy = ay + by + cy
        if gx < bcx or (gx == bcx and gy < bcy):
            best, blmin, bcx, bcy = t, lmin, gx, gy
    return best, blmin


@numba.njit(cache=True, nogil=True)
def _update(qx, qy, qz, alive, fv, dist, ang, open_, out, redo, tri, px, py, pz, counts, ids, x0, y0, g, nx, ny,
            min_edge2, max_edge2, dmax):
    """Re-test the live candidates whose facet is new (``tri`` holds the new triangles).

    Per candidate: ``fv`` its facet's vertex ids (−1: outside the TIN), ``dist`` the
    distance to the facet's plane, ``ang`` the largest angle to its vertices (radians),
    ``open_`` whether the facet may still be densified (the angle is left at inf where
    the distance or ``open_`` already fails), ``out`` whether it is to be tested
    against the nearest ground point instead (outside the TIN or in a facet with an edge
    longer than max_edge). Sets ``redo`` where the verdict may have changed; returns how
    many of those are ``out``."""
    n = qx.shape[0]
    nout = 0
    for q in range(n):
        redo[q] = False
        if not alive[q]:
            continue
        x, y = qx[q], qy[q]
        i = int((x - x0) / g)
        j = int((y - y0) / g)
        if i < 0 or j < 0 or i >= nx or j >= ny or counts[j * nx + i + 1] == counts[j * nx + i]:
            t, lmin = -1, 0.0  # no new triangle near: the same facet (checked here: much faster)
        else:
            t, lmin = _find(x, y, tri, px, py, counts, ids, x0, y0, g, nx, ny)
        a = fv[q, 0]
        if t >= 0 and a >= 0 and lmin < 1e-9:
            # on an edge of a new triangle: is its own facet gone too? (the new triangles
            # cover the destroyed ones, so: does its centroid lie in one of them?)
            b, c = fv[q, 1], fv[q, 2]
            gx = (px[a] + px[b] + px[c]) / 3.0
            gy = (py[a] + py[b] + py[c]) / 3.0
            if _find(gx, gy, tri, px, py, counts, ids, x0, y0, g, nx, ny)[0] < 0:
                t = -1
        if t < 0:  # same facet (strictly inside a new triangle means its facet is gone), or still outside the TIN
            if out[q]:
                redo[q] = True  # tested against the nearest ground point, which may be new
                nout += 1
            continue
        redo[q] = True
        a, b, cc = tri[t, 0], tri[t, 1], tri[t, 2]
        fv[q, 0] = a
        fv[q, 1] = b
        fv[q, 2] = cc
        ax, ay = px[a], py[a]
        bx, by = px[b], py[b]
        cx, cy = px[cc], py[cc]
        e1 = (bx - ax) ** 2 + (by - ay) ** 2
        e2 = (cx - ax) ** 2 + (cy - ay) ** 2
        e3 = (cx - bx) ** 2 + (cy - by) ** 2
        emax = max(e1, max(e2, e3))
        det = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if emax > max_edge2 or e1 * e2 * e3 > max_edge2 * det * det:
            # a long facet, or one whose circumcircle (diameter² = e1·e2·e3 / det²) is wider than
            # max_edge (the convex hull's slivers, which depend on far-away points): treated as outside
            out[q] = True
            nout += 1
            continue
        out[q] = False
        z = qz[q]
        az, bz, cz = pz[a], pz[b], pz[cc]
        ux, uy, uz = bx - ax, by - ay, bz - az
        vx, vy, vz = cx - ax, cy - ay, cz - az
        nxv = uy * vz - uz * vy
        nyv = uz * vx - ux * vz
        nzv = ux * vy - uy * vx
        nn = math.sqrt(nxv * nxv + nyv * nyv + nzv * nzv)
        d = abs(nxv * (x - ax) + nyv * (y - ay) + nzv * (z - az)) / nn
        dist[q] = d
        open_[q] = emax >= min_edge2
        if d > dmax or not open_[q]:
            ang[q] = np.inf  # cannot pass anyway: spare the angles
            continue
        smax = 0.0  # the largest angle is arcsin of the largest d / r (arcsin is monotonic)
        for (vx_, vy_, vz_) in ((ax, ay, az), (bx, by, bz), (cx, cy, cz)):
            r = math.sqrt((x - vx_) ** 2 + (y - vy_) ** 2 + (z - vz_) ** 2)
            s = 1.0 if r <= d else d / r
            if s > smax:
                smax = s
        ang[q] = math.asin(min(1.0, smax))
    return nout


def _point_grid_shape(gx, gy):
    """(x0, y0, cell, nx, ny) of a bucket grid for points: about 4 a cell on average."""
    x0, y0 = float(gx.min()), float(gy.min())
    w, h = float(gx.max()) - x0, float(gy.max()) - y0
    c = max(2.0 * math.sqrt(w * h / len(gx)), 1e-3)
    while (int(w / c) + 1) * (int(h / c) + 1) > len(gx) + 1024:  # (points along a line)
        c *= 2.0
    return x0, y0, c, int(w / c) + 1, int(h / c) + 1


@numba.njit(cache=True, nogil=True)
def _point_grid(gx, gy, x0, y0, h, nx, ny):
    """CSR bucket grid of points: (counts, order)."""
    n = gx.shape[0]
    counts = np.zeros(nx * ny + 1, np.int64)
    cell = np.empty(n, np.int64)
    for k in range(n):
        i = min(max(int((gx[k] - x0) / h), 0), nx - 1)
        j = min(max(int((gy[k] - y0) / h), 0), ny - 1)
        cell[k] = j * nx + i
        counts[cell[k] + 1] += 1
    for k in range(1, nx * ny + 1):
        counts[k] += counts[k - 1]
    fill = counts[:-1].copy()
    order = np.empty(n, np.int64)
    for k in range(n):
        order[fill[cell[k]]] = k
        fill[cell[k]] += 1
    return counts, order


@numba.njit(cache=True, nogil=True)
def _nearest_test(sel, qx, qy, qz, gx, gy, gz, gid, counts, order, x0, y0, h, nx, ny, dist, ang, open_):
    """Test the candidates ``sel`` against their nearest ground point in 2D (ties: the
    lowest, then the lowest x, then y: no chunk sees them differently): distance = |dz|,
    angle = arcsin(|dz| / 3D distance)."""
    for s in range(sel.shape[0]):
        q = sel[s]
        x, y = qx[q], qy[q]
        ci = int(math.floor((x - x0) / h))
        cj = int(math.floor((y - y0) / h))
        r = max(0, max(max(-ci, ci - (nx - 1)), max(-cj, cj - (ny - 1))))  # first ring touching the grid
        best = np.inf
        bk = -1
        while True:
            for j in range(max(cj - r, 0), min(cj + r, ny - 1) + 1):
                edge_row = abs(j - cj) == r
                i = max(ci - r, 0)
                iend = min(ci + r, nx - 1)
                while i <= iend:
                    if edge_row or i == ci - r or i == ci + r:
                        c = j * nx + i
                        for k in range(counts[c], counts[c + 1]):
                            o = order[k]
                            dx = gx[o] - x
                            dy = gy[o] - y
                            d2 = dx * dx + dy * dy
                            if d2 < best or (d2 == best and (gz[o] < gz[bk] or (gz[o] == gz[bk] and (
                                    gx[o] < gx[bk] or (gx[o] == gx[bk] and gy[o] < gy[bk]))))):
                                best = d2
                                bk = o
                        i += 1
                    else:
                        i = ci + r  # jump to the ring's right side
            if bk >= 0 and best < (r * h) * (r * h):  # strictly: an equally near point may lie further out
                break
            if ci - r <= 0 and cj - r <= 0 and ci + r >= nx - 1 and cj + r >= ny - 1:
                break  # the whole grid is searched
            r += 1
        if bk < 0:
            continue
        dd = math.sqrt(best)
        dz = abs(qz[q] - gz[bk])
        rr = math.sqrt(dd * dd + dz * dz)
        dist[q] = dz
        ang[q] = math.asin(min(1.0, dz / max(rr, 1e-12) if rr > 0 else 0.0))
        open_[q] = True


@numba.njit(cache=True, nogil=True)
def _accept(alive, redo, open_, dist, ang, dmax, amax):
    """Positions of the re-tested candidates that pass (and are no longer live)."""
    n = alive.shape[0]
    pos = np.empty(n, np.int64)
    m = 0
    for q in range(n):
        if redo[q] and alive[q] and open_[q] and dist[q] <= dmax and ang[q] <= amax:
            pos[m] = q
            m += 1
            alive[q] = False
    return pos[:m].copy()


@numba.njit(cache=True, nogil=True)
def _new_xy(idx, x, y, xb, yb, table):
    """Which of the points ``idx`` (in order) have an xy not seen before (exact equality;
    earlier points of ``idx`` included); records them in the open-addressing ``table``."""
    size = table.shape[0]
    mask = np.uint64(size - 1)
    keep = np.zeros(idx.shape[0], np.bool_)
    for k in range(idx.shape[0]):
        p = idx[k]
        hsh = (np.uint64(xb[p]) * np.uint64(0x9E3779B97F4A7C15)) ^ (np.uint64(yb[p]) * np.uint64(0xC2B2AE3D27D4EB4F))
        hsh ^= hsh >> np.uint64(29)
        s = np.int64(hsh & mask)
        while True:
            o = table[s]
            if o < 0:
                table[s] = p
                keep[k] = True
                break
            if x[o] == x[p] and y[o] == y[p]:
                break
            s = (s + 1) & (size - 1)
    return keep


@numba.njit(cache=True, nogil=True)
def _lowest_per_cell(key, z, x, y, ncell):
    """Position of the lowest point of each occupied cell (ties: the lowest x, then y), by cell."""
    best = np.full(ncell, -1, np.int64)
    for k in range(key.shape[0]):
        c = key[k]
        b = best[c]
        if b < 0 or z[k] < z[b] or (z[k] == z[b] and (x[k] < x[b] or (x[k] == x[b] and y[k] < y[b]))):
            best[c] = k
    m = 0
    for c in range(ncell):
        if best[c] >= 0:
            best[m] = best[c]
            m += 1
    return best[:m].copy()


def _sorted(idx, x, y, z, oy=0.0, cell=8.0):
    """Indices ordered along rows of cells, so insertion into the TIN walks short distances
    (by row of the global grid, then x, y, z: the same relative order in every chunk, so that
    duplicates and co-circular points are resolved alike)."""
    return idx[np.lexsort((z[idx], y[idx], x[idx], np.floor((y[idx] + oy) / cell)))]


class _Tin:
    """startinpy TIN plus a copy of its vertex coordinates (id 0: the infinite vertex)."""

    def __init__(self, x, y, z, capacity):
        import startinpy

        self.dt = startinpy.DT()
        self.dt.snap_tolerance = 1e-6
        self.x, self.y, self.z = x, y, z
        self.xb, self.yb = (x + 0.0).view(np.int64), (y + 0.0).view(np.int64)  # +0.0: no −0.0
        self.table = np.full(1 << int(capacity + capacity // 2 + 16).bit_length(), -1, np.int64)  # ≤ 2/3 full
        self.px = np.zeros(capacity + 1)
        self.py = np.zeros(capacity + 1)
        self.pz = np.zeros(capacity + 1)
        self.nv = 0  # finite vertices, ids 1..nv

    def insert(self, idx):
        """Insert the points ``idx`` in this order (exact xy duplicates of earlier points
        are left out: startinpy would keep the first anyway)."""
        idx = idx[_new_xy(idx, self.x, self.y, self.xb, self.yb, self.table)]
        if len(idx) == 0:
            return
        self.dt.insert(np.column_stack([self.x[idx], self.y[idx], self.z[idx]]))
        n0, n1 = self.nv, self.dt.number_of_vertices()
        if n1 == n0 + len(idx):  # ids in insertion order
            self.px[n0 + 1:n1 + 1] = self.x[idx]
            self.py[n0 + 1:n1 + 1] = self.y[idx]
            self.pz[n0 + 1:n1 + 1] = self.z[idx]
        else:  # startinpy snapped a near-duplicate: read its vertices back
            pts = self.dt.points
            self.px[:n1 + 1], self.py[:n1 + 1], self.pz[:n1 + 1] = pts[:, 0], pts[:, 1], pts[:, 2]
            self.px[0] = self.py[0] = self.pz[0] = 0.0
        self.nv = n1

    def triangles_since(self, nv0):
        """Triangles (vertex ids, int64) with a vertex inserted after the first ``nv0``."""
        tri = np.ascontiguousarray(self.dt.triangles)
        if len(tri) == 0:
            return np.zeros((0, 3), np.int64)
        return _new_triangles(tri.view(np.int64), nv0)


@register("ptin", PtinParams, description="progressive TIN densification from the lowest points",
          reference="Axelsson 2000, Int. Arch. Photogramm. Remote Sens. 33(B4):110-117", presets=PRESETS)
def ptin(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: PtinParams | None = None, *,
         return_number=None, number_of_returns=None, origin=(0.0, 0.0), **_ignored) -> np.ndarray:
    """Boolean ground mask of the points (float64 local coordinates)."""
    from .smrf import candidates

    p = params or PtinParams()
    x = np.ascontiguousarray(x, np.float64)
    y = np.ascontiguousarray(y, np.float64)
    z = np.ascontiguousarray(z, np.float64)
    n = len(x)
    ground = np.zeros(n, bool)
    if n == 0:
        return ground
    cand = candidates(n, return_number, number_of_returns, p.last_returns_only)
    ci = np.nonzero(cand)[0]
    if len(ci) < 3:
        return ground
    # seeds: lowest candidate per seed cell
    ox, oy = float(origin[0]), float(origin[1])
    gx = np.floor((x[ci] + ox) / p.seed_cell).astype(np.int64)
    gy = np.floor((y[ci] + oy) / p.seed_cell).astype(np.int64)
    ncol = int(gx.max() - gx.min()) + 1
    ncell = (int(gy.max() - gy.min()) + 1) * ncol
    key = (gy - gy.min()) * ncol + (gx - gx.min())
    if ncell <= 4 * len(ci) + 1_000_000:
        seeds = ci[_lowest_per_cell(key, z[ci], x[ci], y[ci], ncell)]
    else:  # very sparse: sort instead of a dense cell array
        order = np.lexsort((y[ci], x[ci], z[ci], key))
        first = np.ones(len(order), bool)
        first[1:] = key[order][1:] != key[order][:-1]
        seeds = ci[order[first]]
    r = p.seed_radius_cells() if p.max_building_size > 0 else 0
    if r > 0:  # drop seeds on objects: above the opening of the seed surface
        from ._raster import CellGrid
        from .pmf import _opening

        sg = CellGrid.of(x[seeds], y[seeds], p.seed_cell, origin=(ox, oy))
        surf = sg.reduce_min(z[seeds])
        o = _opening(surf, r)
        with np.errstate(invalid="ignore"):
            seeds = seeds[~((z[seeds] - sg.at_points(o)) > p.seed_height)]
    ground[seeds] = True
    todo = ci[~ground[ci]]
    nq = len(todo)
    tin = _Tin(x, y, z, len(seeds) + nq)
    tin.insert(_sorted(seeds, x, y, z, oy, p.seed_cell))
    qx, qy, qz = x[todo], y[todo], z[todo]
    # per live candidate: facet, verdict (see _update)
    alive = np.ones(nq, bool)
    fv = np.full((nq, 3), -1, np.int64)
    dist = np.full(nq, np.nan)
    ang = np.full(nq, np.nan)
    open_ = np.zeros(nq, bool)
    out = np.ones(nq, bool)
    redo = np.zeros(nq, bool)
    gpts = [seeds]  # ground points so far (the nearest-point test uses all, duplicates included)
    amax = math.radians(p.iteration_angle)
    max_edge = 3.0 * p.seed_cell
    n_live = nq
    nv_seen = 0  # vertices of the TIN when the verdicts were last brought up to date

    def refresh(min_edge):
        nonlocal nv_seen
        tri = tin.triangles_since(nv_seen)
        nv_seen = tin.nv
        x0, y0, g, nx, ny = _triangle_grid(tri, tin.px, tin.py, max_edge * max_edge, 4 * (len(tri) + n_live) + 1024)
        counts, ids = _bucket_triangles(tri, tin.px, tin.py, x0, y0, g, nx, ny)
        return _update(qx, qy, qz, alive, fv, dist, ang, open_, out, redo, tri, tin.px, tin.py, tin.pz, counts, ids,
                       x0, y0, g, nx, ny, min_edge * min_edge, max_edge * max_edge, p.iteration_distance)

    for _ in range(p.max_iterations):
        if n_live == 0 or tin.nv < 3:
            break
        if refresh(p.min_edge):  # some are outside the TIN: test against the nearest ground point
            gi = np.concatenate(gpts)
            gx, gy, gz = x[gi], y[gi], z[gi]
            x0, y0, c, nx, ny = _point_grid_shape(gx, gy)
            counts, pord = _point_grid(gx, gy, x0, y0, c, nx, ny)
            _nearest_test(np.nonzero(redo & out)[0], qx, qy, qz, gx, gy, gz, gi, counts, pord, x0, y0, c, nx, ny,
                          dist, ang, open_)
        acc = _accept(alive, redo, open_, dist, ang, p.iteration_distance, amax)
        if len(acc) == 0:
            break
        new = todo[acc]
        ground[new] = True
        n_live -= len(acc)
        gpts.append(new)
        tin.insert(_sorted(new, x, y, z, oy))
    if p.final_distance > 0 and n_live:
        if tin.nv != nv_seen and tin.nv >= 3:
            refresh(0.0)
        fin = alive & ~out & (np.nan_to_num(dist, nan=np.inf) <= p.final_distance)
        ground[todo[fin]] = True
    tin.dt = None  # freed by this thread (startinpy's DT is unsendable), whoever holds this frame
    return ground
