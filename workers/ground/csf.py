"""CSF: cloth simulation filtering (Zhang, Qi, Wan, Wang, Xie, Wang & Yan 2016).

The point cloud is turned upside down and a cloth of particles (one per ``cloth_resolution``
cell) falls onto it under gravity (Verlet integration with damping, time step
``time_step``); internal springs pull each particle towards its neighbours (``rigidness``
1–3 sets how strongly, with the reference code's factors 1 − 0.7^r); a particle that
reaches the inverted surface sticks there. The cloth bridges the pits that objects make
in the inverted surface; points within ``class_threshold`` of the final cloth are ground.

Seam-free variant (``engine = "pointmill"``, the default). The reference code is global in
three ways, each replaced by a local rule so that a particle's fate depends only on
points within :meth:`CsfParams.neighbourhood` metres:

- it starts the cloth above the *global* lowest point; here each particle starts
  0.05 m above the highest inverted surface (lowest point) within ``start_radius`` m, so
  objects narrower than ``2·start_radius`` are bridged as in the reference;
- it stops when the *global* largest displacement falls below 0.005 m; here it runs a
  fixed number of ``iterations``;
- it fills empty cells by unbounded scan lines and runs the slope post-processing over
  whole connected regions; here empty cells are filled by local plane fits (reach
  ``start_radius``) and the post-processing grows at most ``smooth_steps`` cells;
- its cloth is one sheet, so a particle's fate depends, through the springs, on
  particles arbitrarily far away. Here the cloth is simulated in blocks of ``block``
  cells of the *global* grid, each with ``halo`` metres of cloth around it that is
  simulated too and thrown away. A particle's height then depends only on the surface
  within its block and halo, which is the same in every chunk: the reach is bounded by
  construction (:meth:`CsfParams.neighbourhood`), not by the convergence of the springs.

The spring step is a Jacobi (simultaneous) update over the 8 immediate and 8 distance-2
neighbours. The inverted surface holds each cell's lowest point (the reference takes
the point nearest the particle, which can be a canopy return).

``engine = "reference"`` runs the authors' C++ code from PyPI (``CSF``) instead, with its
stdout silenced at the file-descriptor level and ``exportCloth=False`` (else it writes
``cloth_nodes.txt`` into the working directory). It is *not* seam-free (global start
height and stopping rule) and is there for comparison.
"""
from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from typing import Literal

import numba
import numpy as np
from pydantic import Field

from ._raster import CellGrid, fill_planar
from .registry import GroundParams, register

# Jacobi spring relaxations per time step for rigidness 1, 2, 3 (the reference's
# sequential updates over 16 neighbours are much stiffer than one Jacobi sweep)
_SUBSTEPS = (0, 1, 3, 6)


class CsfParams(GroundParams):
    """Parameters of CSF (names and defaults of the reference implementation)."""

    cloth_resolution: float = Field(1.0, gt=0, le=10, description="particle spacing of the cloth (m)")
    rigidness: int = Field(3, ge=1, le=3, description="cloth stiffness: 1 steep slopes, 2 relief, 3 flat terrain")
    time_step: float = Field(0.65, gt=0, le=2, description="time step of the Verlet integration")
    class_threshold: float = Field(0.5, gt=0, le=10, description="points within this distance (m) of the cloth are ground")
    iterations: int = Field(40, ge=1, le=1000, description="simulation steps (fixed, for locality; the reference stops on convergence)")
    slope_smooth: bool = Field(True, description="post-processing: stick movable particles on smooth slopes next to stuck ones")
    smooth_threshold: float = Field(0.3, gt=0, le=10, description="height difference (m) between neighbour cells counted as smooth")
    smooth_steps: int = Field(10, ge=0, le=200, description="cells the post-processing may grow from stuck particles")
    start_radius: float = Field(30.0, gt=0, le=500, description="each particle starts above the lowest point within this radius (m)")
    block: int = Field(64, ge=4, le=1024, description="the cloth is simulated in blocks of this many cells of the global grid…")
    halo: float = Field(48.0, ge=0, le=500, description="…each with this much cloth (m) around it, simulated and thrown away")
    engine: Literal["pointmill", "reference"] = Field(
        "pointmill", description="pointmill: vectorised and seam-free; reference: the authors' C++ package (not seam-free)")
    last_returns_only: bool = Field(True, description="only last (and only) returns can be ground, when return numbers are given")

    def halo_cells(self) -> int:
        return math.ceil(self.halo / self.cloth_resolution - 1e-9)

    def neighbourhood(self) -> float:
        # a particle depends on the start heights and the inverted surface within its
        # block and halo (block − 1 + halo cells away); those depend on the lowest points
        # within 2·start_radius (plane fill, then the start window); then the point's
        # cell and the bilinear interpolation of the cloth: 2 cells
        r = self.cloth_resolution
        return (self.block - 1 + self.halo_cells() + 2 * math.ceil(self.start_radius / r - 1e-9) + 2) * r


PRESETS = {
    # Zhang et al. 2016: rigidness 3 for flat (urban) scenes, 2 for relief, 1 for steep slopes
    "urban": dict(rigidness=3, cloth_resolution=1.0, class_threshold=0.5),
    "rural": dict(rigidness=2, cloth_resolution=1.0, class_threshold=0.5),
    "forest": dict(rigidness=2, cloth_resolution=1.0, class_threshold=0.5, start_radius=20.0),
    "steep": dict(rigidness=1, cloth_resolution=1.0, class_threshold=0.5, start_radius=15.0),
}


@numba.njit(cache=True, nogil=True)
def _springs(pos, nxt, movable, move):
    nr, nc = pos.shape
    for i in range(nr):
        for j in range(nc):
            if not movable[i, j]:
                nxt[i, j] = pos[i, j]
                continue
            s = 0.0
            k = 0
            for di in range(-2, 3):
                ii = i + di
                if ii < 0 or ii >= nr:
                    continue
                for dj in range(-2, 3):
                    if di == 0 and dj == 0:
                        continue
                    adi = di if di > 0 else -di
                    adj = dj if dj > 0 else -dj
                    # the 8 immediate neighbours and the 8 at distance 2 (rows, columns, diagonals)
                    if (adi == 2 or adj == 2) and not (adi == 0 or adj == 0 or adi == adj):
                        continue
                    jj = j + dj
                    if jj < 0 or jj >= nc:
                        continue
                    v = pos[ii, jj]
                    if v != v:  # no particle there
                        continue
                    s += v
                    k += 1
            p = pos[i, j]
            nxt[i, j] = p + move * (s / k - p) if k > 0 else p


@numba.njit(cache=True, nogil=True)
def _simulate(hv, start, iterations, accel, move, smooth, smooth_thr, smooth_steps, substeps):
    """Cloth over the inverted surface ``hv`` (NaN = no surface); returns its heights."""
    nr, nc = hv.shape
    pos = start.copy()
    old = start.copy()
    movable = np.ones((nr, nc), np.bool_)
    for i in range(nr):
        for j in range(nc):
            if start[i, j] != start[i, j]:  # NaN start: no particle
                movable[i, j] = False
    nxt = pos.copy()
    for _ in range(iterations):
        # Verlet step with damping 0.01 (the reference's DAMPING)
        for i in range(nr):
            for j in range(nc):
                if movable[i, j]:
                    p = pos[i, j]
                    nxt[i, j] = p + (p - old[i, j]) * 0.99 + accel
                    old[i, j] = p
                else:
                    nxt[i, j] = pos[i, j]
        pos, nxt = nxt, pos
        # springs: move towards the mean of the 16 neighbours (Jacobi), ``substeps`` times
        for _s in range(substeps):
            _springs(pos, nxt, movable, move)
            pos, nxt = nxt, pos
        # collision with the inverted surface
        for i in range(nr):
            for j in range(nc):
                h = hv[i, j]
                if movable[i, j] and h == h and pos[i, j] < h:
                    pos[i, j] = h
                    old[i, j] = h
                    movable[i, j] = False
    if smooth:
        for _ in range(smooth_steps):
            stick = np.zeros((nr, nc), np.bool_)
            for i in range(nr):
                for j in range(nc):
                    h = hv[i, j]
                    if not movable[i, j] or h != h:
                        continue
                    for d in range(4):
                        ii = i + (1 if d == 0 else -1 if d == 1 else 0)
                        jj = j + (1 if d == 2 else -1 if d == 3 else 0)
                        if ii < 0 or ii >= nr or jj < 0 or jj >= nc:
                            continue
                        if not movable[ii, jj] and abs(h - hv[ii, jj]) < smooth_thr:
                            stick[i, j] = True
                            break
            any_stuck = False
            for i in range(nr):
                for j in range(nc):
                    if stick[i, j]:
                        pos[i, j] = hv[i, j]
                        movable[i, j] = False
                        any_stuck = True
            if not any_stuck:
                break
    return pos


@numba.njit(cache=True, nogil=True)
def _simulate_blocks(hv, start, iterations, accel, move, smooth, smooth_thr, smooth_steps, substeps,
                     row0, col0, block, halo):
    """:func:`_simulate` on each ``block``² cells of the global grid (row0/col0: global
    indices of row/column 0) with ``halo`` cells of cloth around it, keeping the block."""
    nr, nc = hv.shape
    out = np.empty_like(start)
    for bi in range(row0 // block, (row0 + nr - 1) // block + 1):
        r0 = max(bi * block - row0, 0)
        r1 = min((bi + 1) * block - row0, nr)
        w0 = max(r0 - halo, 0)
        w1 = min(r1 + halo, nr)
        for bj in range(col0 // block, (col0 + nc - 1) // block + 1):
            c0 = max(bj * block - col0, 0)
            c1 = min((bj + 1) * block - col0, nc)
            v0 = max(c0 - halo, 0)
            v1 = min(c1 + halo, nc)
            core = hv[r0:r1, c0:c1]
            if not np.isfinite(core).any():  # no surface: no point can need this block's cloth
                out[r0:r1, c0:c1] = np.nan
                continue
            sub = _simulate(hv[w0:w1, v0:v1].copy(), start[w0:w1, v0:v1].copy(), iterations, accel, move,
                            smooth, smooth_thr, smooth_steps, substeps)
            out[r0:r1, c0:c1] = sub[r0 - w0:r1 - w0, c0 - v0:c1 - v0]
    return out


def _block_grid(x, y, res, origin, reach, block, halo) -> CellGrid:
    """The cloth's grid: every block of the global grid within ``reach`` cells of the points
    (where the start heights and the filled surface can exist), each with its whole halo, so
    that a block's window is the same in every chunk, however far the chunk's points reach."""
    ox, oy = float(origin[0]), float(origin[1])
    gx = np.floor((np.asarray(x, np.float64) + ox) / res).astype(np.int64)
    gy = np.floor((np.asarray(y, np.float64) + oy) / res).astype(np.int64)
    c0 = (int(gx.min()) - reach) // block * block - halo
    c1 = ((int(gx.max()) + reach) // block + 1) * block + halo
    r0 = (int(gy.min()) - reach) // block * block - halo
    r1 = ((int(gy.max()) + reach) // block + 1) * block + halo
    col, row = gx - c0, gy - r0
    return CellGrid(res, c0, r0, r1 - r0, c1 - c0, col, row, row * (c1 - c0) + col, (ox, oy))


def _cloth(x, y, z, cand, p: CsfParams, origin=(0.0, 0.0)):
    """(grid, cloth height in *original* z) for the seam-free engine."""
    res = p.cloth_resolution
    reach = max(1, math.ceil(p.start_radius / res))
    grid = _block_grid(x, y, res, origin, 2 * reach + 2, p.block, p.halo_cells())
    zmin = grid.reduce_min(z, cand)
    zfill = fill_planar(zmin, reach)
    inv = -zfill  # inverted surface: the lowest point becomes the highest
    valid = np.isfinite(inv)
    from scipy import ndimage

    top = ndimage.maximum_filter(np.where(valid, inv, -np.inf), size=2 * reach + 1, mode="constant", cval=-np.inf)
    # particles only where there is a surface (the lowest points, plane-filled up to
    # start_radius): a rule on the data, so the grid's extent does not matter
    start = np.where(np.isfinite(top) & valid, top + 0.05, np.nan)
    hv = np.where(valid, inv, np.nan)
    accel = -0.2 * p.time_step * p.time_step
    cloth = _simulate_blocks(hv, start, p.iterations, accel, 1.0, p.slope_smooth, p.smooth_threshold,
                             p.smooth_steps, _SUBSTEPS[p.rigidness], grid.row0, grid.col0, p.block, p.halo_cells())
    cloth = np.where(np.isfinite(start), -cloth, np.nan)
    return grid, cloth


@contextlib.contextmanager
def _quiet_fd():
    """Silence C/C++ writes to stdout (fd 1), which ``contextlib.redirect_stdout`` cannot."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _reference(x, y, z, cand, p: CsfParams) -> np.ndarray:
    import CSF  # the authors' package (cloth-simulation-filter)

    idx = np.nonzero(cand)[0]
    out = np.zeros(len(x), bool)
    if len(idx) == 0:
        return out
    c = CSF.CSF()
    c.params.bSloopSmooth = p.slope_smooth
    c.params.cloth_resolution = p.cloth_resolution
    c.params.rigidness = p.rigidness
    c.params.time_step = p.time_step
    c.params.class_threshold = p.class_threshold
    c.params.interations = max(p.iterations, 500)
    pts = np.column_stack([x[idx], y[idx], z[idx]])
    ground, non = CSF.VecInt(), CSF.VecInt()
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp, _quiet_fd():
        os.chdir(tmp)  # belt and braces: nothing lands in the caller's directory
        try:
            c.setPointCloud(pts)
            c.do_filtering(ground, non, False)
        finally:
            os.chdir(cwd)
    out[idx[np.asarray(ground, dtype=np.int64)]] = True
    return out


@register("csf", CsfParams, description="Cloth Simulation Filter: a cloth dropped on the inverted cloud",
          reference="Zhang et al. 2016, Remote Sens. 8(6):501", presets=PRESETS)
def csf(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: CsfParams | None = None, *,
        return_number=None, number_of_returns=None, origin=(0.0, 0.0), **_ignored) -> np.ndarray:
    """Boolean ground mask of the points (float64 local coordinates)."""
    from .smrf import candidates

    params = params or CsfParams()
    n = len(x)
    cand = candidates(n, return_number, number_of_returns, params.last_returns_only)
    if not cand.any():  # also when there are no points at all
        return np.zeros(n, bool)
    if params.engine == "reference":
        return _reference(x, y, z, cand, params)
    grid, cloth = _cloth(x, y, z, cand, params, origin)
    cz = grid.bilinear(cloth, x, y)
    with np.errstate(invalid="ignore"):
        return cand & (np.abs(z - cz) < params.class_threshold)
