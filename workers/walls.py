"""Building walls of a height raster: fitted wall lines along the boundary chains, and their pieces.

A rasterised wall is a staircase of pixel edges, and one rasterised from real points is a
ragged one: where a wall passes close to a row of pixel centres, the pixels along it are
in or out at random, and their one-pixel teeth face along the wall. Counting edges (or
fitting a line within a disc around each edge, which a tooth tilts towards its own faces)
turns the teeth into frontal area whenever the wind runs along the wall: +35 % for a
wall 0.05 m from a row of centres and a wind along it. So walls are measured along their
boundary *chains* instead:

1. **Edges** (:func:`wall_edges`): pixel edges between a building pixel and a lower pixel
   (open ground, or a roof at least ``wall_step`` lower). Each is walked with its higher
   side on the left; at every pixel vertex an edge continues into the edge that shares its
   height range and turns most to the left (mutual choices only), so the edges form chains
   around each roof level (:func:`chains`).
2. **Corners**: at each chain vertex the directions of the straight-line fits of the
   ``corner_span`` vertices before and after it are compared; a turn of at least
   ``corner_angle`` that is the sharpest within half a span is a corner. Corners cut the
   chains into walls.
3. **Lines** (:func:`wall_lines`): each edge's wall line is fitted to the chain within
   ``radius`` vertices on either side, never past a corner: the direction from the
   vertices, then the line through the sub-pixel wall points of the window's edges
   (optionally moved by ``offset``, the Voronoi signed distance of the points, across the
   edge to where the building really ends), weighted by how much of each edge lies along
   the line.
4. **Pieces** (:func:`wall_pieces`): every edge is a piece of its wall of length
   ``L = nₑ·n̂`` (edge normal on the fitted normal: the teeth's faces, across the wall,
   have none), and at each corner the stretch between the chain's turning vertex and the
   intersection of the two fitted lines is added to both walls (the tip the raster cut
   off). The pieces of a straight wall add up to its true length, ragged or not.

Everything an edge's line depends on lies within :func:`reach` cells of it along its
chain, so a tile computed with that much buffer equals the same area computed as part of
a larger one.
"""
from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["wall_edges", "chains", "wall_lines", "wall_pieces", "roof_gradient", "reach", "edge_offsets"]

_CORNER_MIN_SIN = math.sin(math.radians(20.0))  # fitted walls meeting at a smaller angle are not a corner
_CORNER_MAX_DIST = 4.0  # cells: a corner further than this from the chain's turning vertex is not trusted


def reach(radius: int, corner_span: int) -> int:
    """Cells along a chain that an edge's wall line depends on (window, corner tests, their maxima)."""
    return int(radius) + int(corner_span) + int(corner_span) // 2 + 2


# ----------------------------------------------------------------------------- edges
def wall_edges(h: np.ndarray, wall_step: float) -> dict:
    """Wall edges of a height raster (building height, 0 = no building, NaN = no data).

    An edge separates a building pixel from a non-building one, or two building pixels
    whose heights differ by at least ``wall_step``; edges touching a no-data pixel are left
    out. Returns a dict of 1-D arrays: ``q``, ``e`` (doubled-grid position: row 2r+1 /
    col 2c+2 for the edge east of pixel (r, c), row 2r+2 / col 2c+1 for the edge south of
    it), ``nx``, ``ny`` (outward normal of the higher side, east/north), ``lo``, ``hi``
    (heights on both sides), ``orow``, ``ocol`` (the higher pixel, which owns the edge),
    ``lrow``, ``lcol`` (the lower pixel).
    """
    nodata = np.isnan(h)
    hz = np.where(nodata, 0.0, h)
    bld = hz > 0
    out = {k: [] for k in ("q", "e", "nx", "ny", "lo", "hi", "orow", "ocol", "lrow", "lcol")}
    for axis in (1, 0):
        if axis == 1:  # pixel (r, c) and its east neighbour (r, c+1)
            a, b = hz[:, :-1], hz[:, 1:]
            ok = ~(nodata[:, :-1] | nodata[:, 1:])
            ba, bb = bld[:, :-1], bld[:, 1:]
        else:  # pixel (r, c) and its south neighbour (r+1, c)
            a, b = hz[:-1, :], hz[1:, :]
            ok = ~(nodata[:-1, :] | nodata[1:, :])
            ba, bb = bld[:-1, :], bld[1:, :]
        is_wall = ok & ((ba != bb) | (ba & bb & (np.abs(a - b) >= wall_step)))
        r, c = np.nonzero(is_wall)
        av, bv = a[r, c], b[r, c]
        first_hi = av > bv
        if axis == 1:
            out["q"].append(2 * r + 1)
            out["e"].append(2 * c + 2)
            out["nx"].append(np.where(first_hi, 1.0, -1.0))
            out["ny"].append(np.zeros(len(r)))
            out["orow"].append(r)
            out["ocol"].append(np.where(first_hi, c, c + 1))
            out["lrow"].append(r)
            out["lcol"].append(np.where(first_hi, c + 1, c))
        else:
            out["q"].append(2 * r + 2)
            out["e"].append(2 * c + 1)
            out["nx"].append(np.zeros(len(r)))
            out["ny"].append(np.where(first_hi, -1.0, 1.0))
            out["orow"].append(np.where(first_hi, r, r + 1))
            out["ocol"].append(c)
            out["lrow"].append(np.where(first_hi, r + 1, r))
            out["lcol"].append(c)
        out["lo"].append(np.minimum(av, bv))
        out["hi"].append(np.maximum(av, bv))
    res = {k: np.concatenate(v) for k, v in out.items()}
    for k in ("q", "e", "orow", "ocol", "lrow", "lcol"):
        res[k] = res[k].astype(np.int64)
    return res


def edge_offsets(edges: dict, offset: np.ndarray | None) -> np.ndarray:
    """Sub-pixel position of each building/ground edge, in cells along its outward normal.

    ``offset`` is a raster of the signed distance (m, positive inside buildings) from each
    pixel centre to the boundary between building and other points (NaN where unknown):
    the wall lies where it crosses zero between the two pixel centres, linearly
    interpolated, so that the edge moves by t − ½ cell with t = d_in / (d_in − d_out) in
    [0, 1]. 0 for roof steps, unknown distances and edges whose sides disagree with it.
    """
    n = len(edges["q"])
    if offset is None or n == 0:
        return np.zeros(n)
    off = np.asarray(offset, np.float64)
    a = off[edges["orow"], edges["ocol"]]
    b = off[edges["lrow"], edges["lcol"]]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = a / (a - b)
    good = np.isfinite(t) & (a > 0) & (b < 0) & (edges["lo"] <= 0)
    return np.where(good, np.clip(t, 0.0, 1.0) - 0.5, 0.0)


# ----------------------------------------------------------------------------- chains
@numba.njit(cache=True, nogil=True)
def _first(q, e, a, b):
    """Edge a comes before edge b by position (row, then column of the doubled grid)."""
    return q[a] < q[b] or (q[a] == q[b] and e[a] < e[b])


@numba.njit(cache=True, nogil=True)
def _link(q, e, nx, ny, lo, hi, width):
    """Successor and predecessor of every directed edge (higher side on the left).

    At the vertex where edge i ends, it may continue into an edge starting there whose
    height range overlaps its own by at least half the larger one; it prefers the largest
    overlap, then the sharpest left turn (keeping the higher side 4-connected), then
    position. A link holds when the successor prefers i back, so chains never branch."""
    n = q.shape[0]
    # outgoing edges by start vertex: a hash on the doubled grid
    nslot = 1
    while nslot < 4 * n + 16:
        nslot *= 2
    head = np.full(nslot, -1, np.int64)
    key = np.empty(n, np.int64)
    nxt = np.full(n, -1, np.int64)
    for i in range(n):
        sq = q[i] + int(nx[i])  # start vertex: midpoint − half the travel direction (−ny, nx)
        se = e[i] + int(ny[i])
        k = sq * (2 * width + 8) + se
        key[i] = k
        hsh = (k * 2654435761) & (nslot - 1)
        while head[hsh] >= 0 and key[head[hsh]] != k:
            hsh = (hsh + 1) & (nslot - 1)
        nxt[i] = head[hsh]
        head[hsh] = i
    best_out = np.full(n, -1, np.int64)
    score_out = np.full(n, -1e300)
    for i in range(n):
        tq = q[i] - int(nx[i])  # end vertex
        te = e[i] - int(ny[i])
        k = tq * (2 * width + 8) + te
        hsh = (k * 2654435761) & (nslot - 1)
        while head[hsh] >= 0 and key[head[hsh]] != k:
            hsh = (hsh + 1) & (nslot - 1)
        j = head[hsh]
        while j >= 0:
            ov = min(hi[i], hi[j]) - max(lo[i], lo[j])
            span = max(hi[i] - lo[i], hi[j] - lo[j])
            if ov >= 0.5 * span:
                turn = (-ny[i]) * nx[j] - nx[i] * (-ny[j])  # cross product of the travel directions
                s = ov / span * 10.0 + turn
                b = best_out[i]
                if s > score_out[i] or (s == score_out[i] and b >= 0 and _first(q, e, j, b)):
                    score_out[i] = s
                    best_out[i] = j
            j = nxt[j]
    best_in = np.full(n, -1, np.int64)
    score_in = np.full(n, -1e300)
    for i in range(n):
        j = best_out[i]
        if j < 0:
            continue
        b = best_in[j]
        if score_out[i] > score_in[j] or (score_out[i] == score_in[j] and b >= 0 and _first(q, e, i, b)):
            score_in[j] = score_out[i]
            best_in[j] = i
    succ = np.full(n, -1, np.int64)
    pred = np.full(n, -1, np.int64)
    for j in range(n):
        i = best_in[j]
        if i >= 0:
            succ[i] = j
            pred[j] = i
    return succ, pred


@numba.njit(cache=True, nogil=True)
def _order(succ, pred):
    """Edges in chain order: (order, start of each chain in it, and whether each is a ring)."""
    n = succ.shape[0]
    seen = np.zeros(n, np.bool_)
    order = np.empty(n, np.int64)
    starts = np.empty(n + 1, np.int64)
    ring = np.zeros(n, np.bool_)
    m = 0
    c = 0
    for i in range(n):  # open chains, from their first edge
        if pred[i] >= 0:
            continue
        starts[c] = m
        j = i
        while j >= 0 and not seen[j]:
            seen[j] = True
            order[m] = j
            m += 1
            j = succ[j]
        c += 1
    for i in range(n):  # rings
        if seen[i]:
            continue
        starts[c] = m
        ring[c] = True
        j = i
        while not seen[j]:
            seen[j] = True
            order[m] = j
            m += 1
            j = succ[j]
        c += 1
    starts[c] = m
    return order, starts[:c + 1], ring[:c]


def chains(edges: dict, shape: tuple[int, int]):
    """(order, starts, ring): the wall edges in chain order (see the module docstring)."""
    q, e = edges["q"], edges["e"]
    succ, pred = _link(q, e, edges["nx"].astype(np.float64), edges["ny"].astype(np.float64),
                       edges["lo"].astype(np.float64), edges["hi"].astype(np.float64), int(shape[1]))
    return _order(succ, pred)


# ----------------------------------------------------------------------------- line fits
@numba.njit(cache=True, nogil=True, inline="always")
def _vid(t, nv, ring):
    return t % nv if ring else t


@numba.njit(cache=True, nogil=True)
def _pca(vx, vy, a, cnt, nv, ring, ox, oy):
    """Straight-line fit of vertices a .. a+cnt−1 (modulo nv on a ring), relative to (ox, oy):
    mean, unit direction along the chain, minor and major variances. Positions are
    half-integers relative to a vertex, so the sums are exact and do not depend on the raster."""
    sx = 0.0
    sy = 0.0
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    for t in range(cnt):
        j = _vid(a + t, nv, ring)
        x = vx[j] - ox
        y = vy[j] - oy
        sx += x
        sy += y
        sxx += x * x
        sxy += x * y
        syy += y * y
    mx = sx / cnt
    my = sy / cnt
    A = sxx / cnt - mx * mx
    C = syy / cnt - my * my
    B = sxy / cnt - mx * my
    major = 0.5 * math.atan2(2.0 * B, A - C)
    ux = math.cos(major)
    uy = math.sin(major)
    j0 = _vid(a, nv, ring)
    j1 = _vid(a + cnt - 1, nv, ring)
    # orient along the chain: its displacement over the window (unwrapped step by step on rings)
    dx = 0.0
    dy = 0.0
    for t in range(cnt - 1):
        p = _vid(a + t, nv, ring)
        s = _vid(a + t + 1, nv, ring)
        dx += vx[s] - vx[p]
        dy += vy[s] - vy[p]
    if j0 == j1:
        dx = dy = 0.0
    if ux * dx + uy * dy < 0:
        ux = -ux
        uy = -uy
    half = 0.5 * (A - C)
    root = math.sqrt(half * half + B * B)
    return mx, my, ux, uy, 0.5 * (A + C) - root, 0.5 * (A + C) + root


@numba.njit(cache=True, nogil=True)
def _fit_chains(order, starts, ring, q, e, nx, ny, shift, K, m, corner_cos,
                out_nx, out_ny, out_cx, out_cy, out_len, out_ok, corners):
    """Corners and wall lines of every chain (see the module docstring); returns the corner count."""
    nch = starts.shape[0] - 1
    ncorner_all = 0
    for c in range(nch):
        s0 = starts[c]
        n = starts[c + 1] - s0
        rg = ring[c]
        nv = n if rg else n + 1
        vx = np.empty(nv)
        vy = np.empty(nv)
        for k in range(n):  # start vertex of each edge (doubled grid: x = e/2, y = −q/2, in cells)
            i = order[s0 + k]
            vx[k] = (e[i] + ny[i]) / 2.0
            vy[k] = -(q[i] + nx[i]) / 2.0
        if not rg:
            i = order[s0 + n - 1]
            vx[n] = (e[i] - ny[i]) / 2.0
            vy[n] = -(q[i] - nx[i]) / 2.0
        # cosine of the turn at each vertex between the fits of the m vertices before and after it
        turn = np.full(nv, 2.0)  # 2: not tested (too near an open chain's end, or the ring is too short)
        if (rg and nv >= 2 * m + 2) or (not rg and nv >= 2 * m + 1):
            for v in range(nv):
                if not rg and (v < m or v + m > nv - 1):
                    continue
                a0 = (v - m) % nv if rg else v - m
                _, _, ux1, uy1, _, _ = _pca(vx, vy, a0, m + 1, nv, rg, vx[v], vy[v])
                _, _, ux2, uy2, _, _ = _pca(vx, vy, v, m + 1, nv, rg, vx[v], vy[v])
                turn[v] = ux1 * ux2 + uy1 * uy2
        corner = np.zeros(nv, np.bool_)
        ncorner = 0
        h2 = max(1, m // 2)
        for v in range(nv):
            if turn[v] > corner_cos:
                continue
            best = True
            for d in range(-h2, h2 + 1):
                if d == 0:
                    continue
                u = v + d
                if rg:
                    u = u % nv
                elif u < 0 or u >= nv:
                    continue
                if turn[u] < turn[v] or (turn[u] == turn[v] and d < 0):
                    best = False
                    break
            if best:
                corner[v] = True
                ncorner += 1
                ea = order[s0 + ((v - 1) % n if rg else v - 1)]
                eb = order[s0 + (v % n)]
                corners[ncorner_all, 0] = ea
                corners[ncorner_all, 1] = eb
                ncorner_all += 1
        # previous and next corner of each vertex (indices unwrapped around rings)
        prev_c = np.empty(nv, np.int64)
        next_c = np.empty(nv, np.int64)
        if rg:
            if ncorner == 0:
                for v in range(nv):
                    prev_c[v] = v - nv
                    next_c[v] = v + nv
            else:
                last = -1
                for t in range(2 * nv):
                    if corner[t % nv]:
                        last = t
                    if t >= nv:
                        prev_c[t - nv] = last - nv
                nxt_ = -1
                for t in range(2 * nv - 1, -1, -1):
                    if corner[t % nv]:
                        nxt_ = t
                    if t < nv:
                        next_c[t] = nxt_
        else:
            last = 0
            for v in range(nv):
                if corner[v]:
                    last = v
                prev_c[v] = last
            nxt_ = nv - 1
            for v in range(nv - 1, -1, -1):
                if corner[v]:
                    nxt_ = v
                next_c[v] = nxt_
        for k in range(n):
            i = order[s0 + k]
            lo_v = prev_c[k]
            if rg:
                k1 = k + 1
                hi_v = next_c[k1 % nv] + (k1 - k1 % nv)
            else:
                hi_v = next_c[k + 1]
            a = max(lo_v, k - K)
            b = min(hi_v, k + 1 + K)
            if rg and b - a + 1 > nv:
                a = k - (nv - 2) // 2
                b = a + nv - 1
            cnt = b - a + 1
            if cnt < 3:
                continue
            ox = 0.5 * (vx[_vid(k, nv, rg)] + vx[_vid(k + 1, nv, rg)])  # the edge's midpoint
            oy = 0.5 * (vy[_vid(k, nv, rg)] + vy[_vid(k + 1, nv, rg)])
            mx, my, ux, uy, l2, l1 = _pca(vx, vy, _vid(a, nv, rg), cnt, nv, rg, ox, oy)
            # the line through the sub-pixel wall points of the window's edges, weighted by
            # (edge normal · fitted normal)²: the teeth's faces across the wall do not place it
            n0x = uy
            n0y = -ux
            sw = 0.0
            sx = 0.0
            sy = 0.0
            sxx = 0.0
            sxy = 0.0
            syy = 0.0
            for t in range(a, b):
                j = order[s0 + _vid(t, n, rg)]
                cw = nx[j] * n0x + ny[j] * n0y
                w = cw * cw
                px = 0.5 * (vx[_vid(t, nv, rg)] + vx[_vid(t + 1, nv, rg)]) - ox + shift[j] * nx[j]
                py = 0.5 * (vy[_vid(t, nv, rg)] + vy[_vid(t + 1, nv, rg)]) - oy + shift[j] * ny[j]
                sw += w
                sx += w * px
                sy += w * py
                sxx += w * px * px
                sxy += w * px * py
                syy += w * py * py
            if sw > 1.5:
                wmx = sx / sw
                wmy = sy / sw
                A2 = sxx / sw - wmx * wmx
                C2 = syy / sw - wmy * wmy
                B2 = sxy / sw - wmx * wmy
                maj = 0.5 * math.atan2(2.0 * B2, A2 - C2)
                vx2 = math.cos(maj)
                vy2 = math.sin(maj)
                if vx2 * ux + vy2 * uy < 0:
                    vx2 = -vx2
                    vy2 = -vy2
                ux = vx2
                uy = vy2
                mx = wmx
                my = wmy
            out_nx[i] = uy  # outward: right of the direction of travel (the higher side is on the left)
            out_ny[i] = -ux
            out_cx[i] = mx
            out_cy[i] = my
            out_len[i] = math.sqrt(12.0 * max(l1, 0.0))
            out_ok[i] = True
    return ncorner_all


def wall_lines(edges: dict, shape: tuple[int, int], radius: int, corner_span: int, corner_angle: float,
               offset: np.ndarray | None = None):
    """Fitted wall line of every edge (see the module docstring).

    Returns (nx, ny, cx, cy, length, corners): the fitted outward normal, the offset
    (cells, east/north) from the edge's midpoint to a point of its line, the length
    (cells) of chain the fit spans, and the (edge before, edge after) pairs of every
    corner, sorted by position. An edge whose chain is too short to fit keeps its own
    normal, and a length of 1.
    """
    n = len(edges["q"])
    q, e = edges["q"], edges["e"]
    nx = edges["nx"].astype(np.float64)
    ny = edges["ny"].astype(np.float64)
    order, starts, ring = chains(edges, shape)
    onx, ony = nx.copy(), ny.copy()
    ocx, ocy = np.zeros(n), np.zeros(n)
    olen = np.ones(n)
    ok = np.zeros(n, np.bool_)
    corners = np.zeros((n + 1, 2), np.int64)
    nc = _fit_chains(order, starts, ring, q, e, nx, ny, edge_offsets(edges, offset), int(radius), int(corner_span),
                     math.cos(math.radians(corner_angle)), onx, ony, ocx, ocy, olen, ok, corners)
    corners = corners[:nc]
    if nc:
        eb = corners[:, 1]  # the corner vertex is the start of the edge after it
        vq, ve = q[eb] + nx[eb].astype(np.int64), e[eb] + ny[eb].astype(np.int64)
        corners = corners[np.lexsort((ve, vq))]
    return onx, ony, ocx, ocy, olen, corners


def wall_pieces(h: np.ndarray, wall_step: float, b: int, n: int, radius: int, corner_span: int,
                corner_angle: float, offset: np.ndarray | None = None):
    """Wall pieces owned by the tile proper [b:b+n, b:b+n] of a buffered height raster.

    Returns arrays (L, Δh, nx, ny, fit length, owner row, owner col): L is the piece's
    length along its fitted wall (cells), Δh its height (m), (nx, ny) the fitted wall
    normal and the fit length how much chain (cells) it was fitted to. One piece per edge
    (L = nₑ·n̂) and, at every corner, one per wall for the stretch between the chain's
    turning vertex V and the intersection X of the two fitted lines (negative when the
    chain overshoots). A piece belongs to the cell of its edge's higher pixel.
    """
    edges = wall_edges(h, wall_step)
    orow, ocol = edges["orow"], edges["ocol"]
    mine = (orow >= b) & (orow < b + n) & (ocol >= b) & (ocol < b + n)
    gx, gy, cx, cy, flen, corners = wall_lines(edges, h.shape, radius, corner_span, corner_angle, offset)
    dh = edges["hi"] - edges["lo"]
    L = edges["nx"] * gx + edges["ny"] * gy
    pieces = [(L[mine], dh[mine], gx[mine], gy[mine], flen[mine], orow[mine], ocol[mine])]
    if len(corners):
        i1, i2 = corners[:, 0], corners[:, 1]
        q, e = edges["q"], edges["e"]
        Vq = q[i2] + edges["nx"][i2].astype(np.int64)
        Ve = e[i2] + edges["ny"][i2].astype(np.int64)
        n1 = np.column_stack([gx[i1], gy[i1]])
        n2 = np.column_stack([gx[i2], gy[i2]])
        # points of the two fitted lines relative to the vertex V (cells, east/north)
        m1 = np.column_stack([(e[i1] - Ve) / 2.0 + cx[i1], -(q[i1] - Vq) / 2.0 + cy[i1]])
        m2 = np.column_stack([(e[i2] - Ve) / 2.0 + cx[i2], -(q[i2] - Vq) / 2.0 + cy[i2]])
        det = n1[:, 0] * n2[:, 1] - n1[:, 1] * n2[:, 0]
        r1 = (n1 * m1).sum(1)
        r2 = (n2 * m2).sum(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            X = np.column_stack([(r1 * n2[:, 1] - r2 * n1[:, 1]) / det, (n1[:, 0] * r2 - n2[:, 0] * r1) / det])
        good = (np.abs(det) >= _CORNER_MIN_SIN) & np.all(np.isfinite(X), axis=1)
        X = np.where(good[:, None], X, 0.0)
        good &= (X * X).sum(1) <= _CORNER_MAX_DIST ** 2
        for ii, nn, sgn in ((i1, n1, -1.0), (i2, n2, 1.0)):
            body = sgn * np.column_stack([-nn[:, 1], nn[:, 0]])  # along the wall, from V into its edges
            a = -(X * body).sum(1)  # (V − X)·body: length of wall between the corner and V
            use = good & mine[ii]
            pieces.append((a[use], dh[ii][use], nn[use, 0], nn[use, 1], flen[ii][use], orow[ii][use],
                           ocol[ii][use]))
    return tuple(np.concatenate([p[k] for p in pieces]) for k in range(7))


# ----------------------------------------------------------------------------- roofs
def roof_gradient(hz: np.ndarray, bld: np.ndarray, wall_step: float, b: int, n: int, cell: float):
    """(∂h/∂east, ∂h/∂north) at the tile's pixels [b:b+n, b:b+n]: least-squares plane through
    the 3 × 3 building pixels around each one that lie on the same roof (less than
    ``wall_step`` from it); 0 where there are fewer than 4 of them or they are collinear."""
    gx = np.zeros((n, n))
    gy = np.zeros((n, n))
    _roof_gradient(np.ascontiguousarray(hz, np.float64), np.ascontiguousarray(bld), float(wall_step), int(b),
                   int(n), float(cell), gx, gy)
    return gx, gy


@numba.njit(cache=True, nogil=True)
def _roof_gradient(hz, bld, step, b, n, cell, gx, gy):
    for i in range(n):
        for j in range(n):
            r = b + i
            c = b + j
            if not bld[r, c]:
                continue
            hc = hz[r, c]
            W = X = Y = XX = YY = XY = H = XH = YH = 0.0
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    if not bld[r + dr, c + dc]:
                        continue
                    d = hz[r + dr, c + dc] - hc
                    if not abs(d) < step:
                        continue
                    x = float(dc)
                    y = float(-dr)
                    W += 1.0
                    X += x
                    Y += y
                    XX += x * x
                    YY += y * y
                    XY += x * y
                    H += d
                    XH += x * d
                    YH += y * d
            if W < 4:
                continue
            cxx = XX - X * X / W
            cyy = YY - Y * Y / W
            cxy = XY - X * Y / W
            cxh = XH - X * H / W
            cyh = YH - Y * H / W
            det = cxx * cyy - cxy * cxy
            if det <= 0.5:
                continue
            gx[i, j] = (cyy * cxh - cxy * cyh) / det / cell
            gy[i, j] = (cxx * cyh - cxy * cxh) / det / cell
