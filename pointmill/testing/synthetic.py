"""Synthetic LiDAR scenes with known truth, for tests, benchmarks and the demo (not product code).

:func:`make_scene` builds an analytic world (terrain, buildings, trees) whose truth surfaces
evaluate exactly; :func:`sample_points` flies a seeded survey over it; :func:`write_tiles`
writes LAS/LAZ tiles. Same arguments, bit-identical arrays. Conventions: DESIGN.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from datetime import date
from functools import cached_property
from pathlib import Path
from typing import Callable

import numba
import numpy as np

from pointmill.workers.chunk import (
    CLASS_BUILDING,
    CLASS_GROUND,
    CLASS_LOW_VEG,
    CLASS_NOISE,
    CLASS_UNCLASSIFIED,
)

__all__ = [
    "Building",
    "Tree",
    "Terrain",
    "Scene",
    "KINDS",
    "DEFAULT_BOUNDS",
    "ZONE_BOUNDARY_BOUNDS",
    "make_scene",
    "sample_points",
    "write_tiles",
    "write_scene",
    "demo_city",
]

# EPSG:25832 (ETRS89 / UTM 32N). x = 500 km is the zone's central meridian (9° E); this
# 400 m square lies at 51.44° N, 9.00° E, in northern Hesse between Korbach and Kassel.
DEFAULT_BOUNDS = (500000.0, 5700000.0, 500400.0, 5700400.0)
# EPSG:25832 coordinates at 11.93° E, 50.96° N, between Gera and Zeitz, just west of the
# UTM 32/33 boundary (12° E), where the states' surveys really do switch between
# EPSG:25832 and EPSG:25833: the natural place for mixed-CRS tests.
ZONE_BOUNDARY_BOUNDS = (706000.0, 5650000.0, 706400.0, 5650400.0)

KINDS = ("urban", "forest", "steep", "flat")

# Default maximum terrain slope (degrees) of each kind.
_MAX_SLOPE = {"urban": 10.0, "forest": 15.0, "steep": 29.5, "flat": 1.0}
# Base elevation range (m) of each kind.
_BASE_Z = {"urban": (120.0, 320.0), "forest": (250.0, 600.0), "steep": (500.0, 1200.0), "flat": (80.0, 200.0)}

# Low vegetation (understory) heights: patches start at UNDERSTORY_MIN, capped at UNDERSTORY_MAX.
UNDERSTORY_MIN = 0.1
UNDERSTORY_MAX = 2.0

_GPS_EPOCH = 1.4e9 - 1e9  # adjusted standard GPS time (s), ~ 2024
_CREATION_DATE = date(2024, 6, 1)

Bounds = tuple[float, float, float, float]


# --------------------------------------------------------------------------- objects
@dataclass(frozen=True)
class Building:
    """A rectangular building with a flat or gabled roof (see the module docstring)."""

    kind: str  # "flat" | "gabled"
    cx: float
    cy: float
    width: float
    length: float
    angle: float
    height: float
    ridge: float = 0.0
    base: float | None = None  # absolute z of the ground it stands on; None: computed by Scene

    def __post_init__(self):
        if self.kind not in ("flat", "gabled"):
            raise ValueError(f"Building.kind must be 'flat' or 'gabled', not {self.kind!r}")
        if not (self.width > 0 and self.length > 0 and self.height > 0):
            raise ValueError("Building width, length and height must be positive")
        if self.kind == "flat" and self.ridge != 0:
            raise ValueError("a flat building has ridge 0")
        if self.ridge < 0:
            raise ValueError("Building.ridge must be >= 0")

    @property
    def top(self) -> float:
        """Absolute z of the highest point of the roof."""
        return float(self.base) + self.height + self.ridge

    def corners(self) -> np.ndarray:
        """The four footprint corners, absolute, anticlockwise, shape (4, 2)."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        hl, hw = self.length / 2, self.width / 2
        loc = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
        return np.column_stack([self.cx + loc[:, 0] * c - loc[:, 1] * s, self.cy + loc[:, 0] * s + loc[:, 1] * c])


@dataclass(frozen=True)
class Tree:
    """A tree with an ellipsoid crown whose apex is ``height`` above the ground at (x, y)."""

    x: float
    y: float
    height: float
    crown_radius: float
    crown_depth: float | None = None  # vertical extent of the crown; None: 0.6 * height

    def __post_init__(self):
        if not (self.height > 0 and self.crown_radius > 0):
            raise ValueError("Tree height and crown_radius must be positive")
        if self.crown_depth is not None and not (0 < self.crown_depth <= self.height):
            raise ValueError("Tree.crown_depth must be in (0, height]")


@dataclass(frozen=True, eq=False)
class Terrain:
    """Smooth analytic terrain: base + plane + sinusoids + Gaussian hills.

    Evaluated in local coordinates u = x - origin[0], v = y - origin[1]. ``waves`` rows are
    (kx, ky, phase, amplitude): amplitude * sin(kx u + ky v + phase); ``bumps`` rows are
    (u0, v0, sigma, amplitude): amplitude * exp(-r² / 2 sigma²).
    """

    origin: tuple[float, float]
    base: float
    gx: float = 0.0
    gy: float = 0.0
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    bumps: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def local(self, u, v) -> np.ndarray:
        u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
        out = np.empty(u.shape, np.float64)
        _terrain_kernel(u.ravel(), v.ravel(), self.base, self.gx, self.gy, np.ascontiguousarray(self.waves, np.float64),
                        np.ascontiguousarray(self.bumps, np.float64), out.reshape(-1))
        return out

    def gradient_local(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(u, np.float64)
        v = np.asarray(v, np.float64)
        dx = np.full(np.broadcast(u, v).shape, self.gx)
        dy = np.full(dx.shape, self.gy)
        for kx, ky, ph, a in self.waves:
            c = a * np.cos(kx * u + ky * v + ph)
            dx = dx + kx * c
            dy = dy + ky * c
        for u0, v0, s, a in self.bumps:
            du, dv = u - u0, v - v0
            e = (-a / (s * s)) * np.exp((du * du + dv * dv) * (-0.5 / (s * s)))
            dx = dx + e * du
            dy = dy + e * dv
        return dx, dy

    def __call__(self, x, y) -> np.ndarray:
        return self.local(np.asarray(x, np.float64) - self.origin[0], np.asarray(y, np.float64) - self.origin[1])

    def slope_deg(self, x, y) -> np.ndarray:
        """Exact (analytic) slope in degrees at absolute coordinates."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        dx, dy = self.gradient_local(x - self.origin[0], y - self.origin[1])
        return np.degrees(np.arctan(np.hypot(dx, dy)))

    def scaled(self, factor: float) -> "Terrain":
        """The same shape with its relief (not its base) multiplied by ``factor``."""
        w = self.waves.copy()
        w[:, 3] *= factor
        b = self.bumps.copy()
        b[:, 3] *= factor
        return replace(self, gx=self.gx * factor, gy=self.gy * factor, waves=w, bumps=b)


# --------------------------------------------------------------------------- cell index
class _CellIndex:
    """Objects binned by bounding box on a regular grid, read by the kernels below.

    CSR layout: the objects overlapping cell c are ``ids[start[c] : start[c] + count[c]]``.
    """

    def __init__(self, bbox: np.ndarray, cell: float):
        self.cell = float(cell)
        n = len(bbox)
        if n == 0:
            self.gx0 = self.gy0 = 0.0
            self.nx = self.ny = 1
            self.count = np.zeros(1, np.int32)
            self.start = np.zeros(1, np.int64)
            self.ids = np.zeros(0, np.int32)
            self.kmax = 0
            return
        self.gx0 = math.floor(bbox[:, 0].min() / cell) * cell
        self.gy0 = math.floor(bbox[:, 1].min() / cell) * cell
        ix0 = np.floor((bbox[:, 0] - self.gx0) / cell).astype(np.int64)
        iy0 = np.floor((bbox[:, 1] - self.gy0) / cell).astype(np.int64)
        ix1 = np.floor((bbox[:, 2] - self.gx0) / cell).astype(np.int64)
        iy1 = np.floor((bbox[:, 3] - self.gy0) / cell).astype(np.int64)
        self.nx = int(ix1.max()) + 1
        self.ny = int(iy1.max()) + 1
        wx = ix1 - ix0 + 1
        m = wx * (iy1 - iy0 + 1)
        obj = np.repeat(np.arange(n), m)
        k = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m)
        cx = ix0[obj] + k % wx[obj]
        cy = iy0[obj] + k // wx[obj]
        cid = cy * self.nx + cx
        order = np.argsort(cid, kind="stable")
        self.ids = obj[order].astype(np.int32)
        count = np.bincount(cid, minlength=self.nx * self.ny)
        self.start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
        self.count = count.astype(np.int32)
        self.kmax = int(count.max())


# --------------------------------------------------------------------------- kernels
# One pass per point, no temporaries: the truth is evaluated for millions of points.
@numba.njit(cache=True, nogil=True)
def _terrain_kernel(u, v, base, gx, gy, waves, bumps, out):
    nw, nb = waves.shape[0], bumps.shape[0]
    for i in range(u.shape[0]):
        ui, vi = u[i], v[i]
        z = base + gx * ui + gy * vi
        for k in range(nw):
            z += waves[k, 3] * math.sin(waves[k, 0] * ui + waves[k, 1] * vi + waves[k, 2])
        for k in range(nb):
            du = ui - bumps[k, 0]
            dv = vi - bumps[k, 1]
            z += bumps[k, 3] * math.exp((du * du + dv * dv) * (-0.5 / (bumps[k, 2] * bumps[k, 2])))
        out[i] = z


@numba.njit(cache=True, nogil=True)
def _building_kernel(u, v, gx0, gy0, inv_cell, nx, ny, count, start, ids, bu, bv, bcos, bsin, bhl, bhw, beave,
                     bridge, idx, z, edge):
    for i in range(u.shape[0]):
        idx[i] = -1
        z[i] = np.nan
        edge[i] = np.inf
        fx = math.floor((u[i] - gx0) * inv_cell)
        fy = math.floor((v[i] - gy0) * inv_cell)
        if fx < 0 or fy < 0 or fx >= nx or fy >= ny:
            continue
        c = int(fy) * nx + int(fx)
        s0 = start[c]
        for q in range(count[c]):
            k = ids[s0 + q]
            du = u[i] - bu[k]
            dv = v[i] - bv[k]
            along = abs(du * bcos[k] + dv * bsin[k])
            across = abs(dv * bcos[k] - du * bsin[k])
            if along <= bhl[k] and across <= bhw[k]:
                idx[i] = k
                z[i] = beave[k] + bridge[k] * (1.0 - across / bhw[k])
                edge[i] = min(bhl[k] - along, bhw[k] - across)
                break


@numba.njit(cache=True, nogil=True)
def _canopy_kernel(u, v, gx0, gy0, inv_cell, nx, ny, count, start, ids, tu, tv, inv_r2, ta, tzc, top, bot, tid, rho2):
    for i in range(u.shape[0]):
        best = -np.inf
        low = np.inf
        kb = -1
        qb = 1.0
        fx = math.floor((u[i] - gx0) * inv_cell)
        fy = math.floor((v[i] - gy0) * inv_cell)
        if fx >= 0 and fy >= 0 and fx < nx and fy < ny:
            c = int(fy) * nx + int(fx)
            s0 = start[c]
            for q in range(count[c]):
                k = ids[s0 + q]
                du = u[i] - tu[k]
                dv = v[i] - tv[k]
                r2 = (du * du + dv * dv) * inv_r2[k]
                if r2 < 1.0:
                    h = ta[k] * math.sqrt(1.0 - r2)
                    zt = tzc[k] + h
                    if zt > best:
                        best = zt
                        kb = k
                        qb = r2
                    if tzc[k] - h < low:
                        low = tzc[k] - h
        if kb < 0:
            top[i] = np.nan
            bot[i] = np.nan
        else:
            top[i] = best
            bot[i] = low
        tid[i] = kb
        rho2[i] = qb


# --------------------------------------------------------------------------- scene
@dataclass(eq=False)
class Scene:
    """A synthetic world with exact ground truth. All coordinates are absolute, in ``crs``.

    Building and tree lists are treated as immutable once the scene is built (derived
    arrays and indices are cached).
    """

    bounds: Bounds
    crs: str
    seed: int
    kind: str
    buildings: list[Building]
    trees: list[Tree]
    ground: Terrain | None = None
    understory: Terrain | None = None  # low vegetation height field (see low_vegetation)
    voids: list[tuple[float, float, float]] = field(default_factory=list)  # (cx, cy, radius): no returns

    def __post_init__(self):
        self.bounds = tuple(float(b) for b in self.bounds)
        if not (self.bounds[2] > self.bounds[0] and self.bounds[3] > self.bounds[1]):
            raise ValueError(f"empty scene bounds {self.bounds}")
        if self.ground is None:
            self.ground = Terrain(origin=(self.bounds[0], self.bounds[1]), base=0.0)
        self.buildings = [self._with_base(b) for b in self.buildings]
        self.trees = list(self.trees)
        self.voids = [tuple(float(c) for c in v) for v in self.voids]

    def __repr__(self) -> str:
        return (f"Scene(kind={self.kind!r}, seed={self.seed}, bounds={self.bounds}, crs={self.crs!r}, "
                f"{len(self.buildings)} buildings, {len(self.trees)} trees)")

    def _with_base(self, b: Building) -> Building:
        if b.base is not None:
            return b
        # highest terrain on a 9 x 9 sample of the footprint
        s = np.linspace(-0.5, 0.5, 9)
        lu, lw = np.meshgrid(s * b.length, s * b.width)
        c, sn = math.cos(b.angle), math.sin(b.angle)
        x = b.cx + lu * c - lw * sn
        y = b.cy + lu * sn + lw * c
        return replace(b, base=float(self.terrain(x, y).max()))

    # -- origin and derived arrays
    @property
    def origin(self) -> tuple[float, float]:
        return (self.bounds[0], self.bounds[1])

    @property
    def area(self) -> float:
        b = self.bounds
        return (b[2] - b[0]) * (b[3] - b[1])

    @cached_property
    def _b(self) -> dict[str, np.ndarray]:
        ox, oy = self.origin
        bl = self.buildings
        a = {
            "u": np.array([b.cx - ox for b in bl], np.float64),
            "v": np.array([b.cy - oy for b in bl], np.float64),
            "hl": np.array([b.length / 2 for b in bl], np.float64),
            "hw": np.array([b.width / 2 for b in bl], np.float64),
            "cos": np.array([math.cos(b.angle) for b in bl], np.float64),
            "sin": np.array([math.sin(b.angle) for b in bl], np.float64),
            "eave": np.array([b.base + b.height for b in bl], np.float64),
            "ridge": np.array([b.ridge for b in bl], np.float64),
        }
        ex = np.abs(a["hl"] * a["cos"]) + np.abs(a["hw"] * a["sin"])
        ey = np.abs(a["hl"] * a["sin"]) + np.abs(a["hw"] * a["cos"])
        a["bbox"] = np.column_stack([a["u"] - ex, a["v"] - ey, a["u"] + ex, a["v"] + ey]).reshape(-1, 4)
        return a

    @cached_property
    def _bindex(self) -> _CellIndex:
        return _CellIndex(self._b["bbox"], 4.0)

    @cached_property
    def _t(self) -> dict[str, np.ndarray]:
        ox, oy = self.origin
        tr = self.trees
        u = np.array([t.x - ox for t in tr], np.float64)
        v = np.array([t.y - oy for t in tr], np.float64)
        h = np.array([t.height for t in tr], np.float64)
        r = np.array([t.crown_radius for t in tr], np.float64)
        d = np.array([0.6 * t.height if t.crown_depth is None else t.crown_depth for t in tr], np.float64)
        apex = self.ground.local(u, v) + h if len(tr) else np.zeros(0)
        a = d / 2
        return {"u": u, "v": v, "r": r, "inv_r2": 1.0 / (r * r) if len(tr) else r, "a": a, "zc": apex - a, "apex": apex,
                "bbox": np.column_stack([u - r, v - r, u + r, v + r]).reshape(-1, 4)}

    @cached_property
    def _tindex(self) -> _CellIndex:
        return _CellIndex(self._t["bbox"], 2.0)

    # -- truth surfaces
    def terrain(self, x, y) -> np.ndarray:
        """True ground height at absolute coordinates (vectorised)."""
        return self.ground(x, y)

    def in_void(self, x, y) -> np.ndarray:
        """True where the survey has no returns (water, very dark surfaces): inside a void."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        out = np.zeros(x.shape, bool)
        for cx, cy, r in self.voids:
            out |= (x - cx) ** 2 + (y - cy) ** 2 < r * r
        return out

    def terrain_slope_deg(self, x, y) -> np.ndarray:
        """Exact terrain slope in degrees."""
        return self.ground.slope_deg(x, y)

    def _building_local(self, u, v):
        """(index, roof z, distance to the footprint's edge) for flat arrays of local
        coordinates: -1 / NaN / inf outside every footprint."""
        b, ix = self._b, self._bindex
        idx = np.empty(len(u), np.int32)
        z = np.empty(len(u), np.float64)
        edge = np.empty(len(u), np.float64)
        _building_kernel(u, v, ix.gx0, ix.gy0, 1.0 / ix.cell, ix.nx, ix.ny, ix.count, ix.start, ix.ids,
                         b["u"], b["v"], b["cos"], b["sin"], b["hl"], b["hw"], b["eave"], b["ridge"], idx, z, edge)
        return idx, z, edge

    def building_index(self, x, y) -> np.ndarray:
        """Index into ``buildings`` of the footprint containing each point, -1 outside."""
        u, v = self._loc(x, y)
        return self._building_local(u.ravel(), v.ravel())[0].reshape(u.shape)

    def _roof_local(self, u, v):
        idx, z, _ = self._building_local(u, v)
        return z, idx

    def roof(self, x, y) -> np.ndarray:
        """Absolute roof z, NaN outside buildings."""
        u, v = self._loc(x, y)
        return self._roof_local(u.ravel(), v.ravel())[0].reshape(u.shape)

    def _canopy_local(self, u, v):
        """(top z, lowest crown-bottom z, tree index, rho² of that tree) for flat arrays of
        local coordinates; NaN, NaN, -1, 1 outside every crown."""
        t, ix = self._t, self._tindex
        n = len(u)
        top = np.empty(n)
        bot = np.empty(n)
        tid = np.empty(n, np.int32)
        rho2 = np.empty(n)
        _canopy_kernel(u, v, ix.gx0, ix.gy0, 1.0 / ix.cell, ix.nx, ix.ny, ix.count, ix.start, ix.ids,
                       t["u"], t["v"], t["inv_r2"], t["a"], t["zc"], top, bot, tid, rho2)
        return top, bot, tid, rho2

    def canopy(self, x, y) -> np.ndarray:
        """Absolute top-of-canopy z, NaN outside every crown."""
        u, v = self._loc(x, y)
        return self._canopy_local(u.ravel(), v.ravel())[0].reshape(u.shape)

    def tree_index(self, x, y) -> np.ndarray:
        """Index of the tree whose crown is highest at each point, -1 outside every crown."""
        u, v = self._loc(x, y)
        return self._canopy_local(u.ravel(), v.ravel())[2].reshape(u.shape)

    def _lowveg_local(self, u, v) -> np.ndarray:
        if self.understory is None:
            return np.zeros(np.shape(u))
        h = self.understory.local(u, v)
        return np.where(h >= UNDERSTORY_MIN, np.minimum(h, UNDERSTORY_MAX), 0.0)

    def low_vegetation(self, x, y) -> np.ndarray:
        """Height above the terrain of the low vegetation (understory, shrubs, tall grass)
        at each point: 0 where there is none, else between UNDERSTORY_MIN and UNDERSTORY_MAX.
        It lies under tree crowns too; it is part of the surface, not of the terrain."""
        u, v = self._loc(x, y)
        return self._lowveg_local(u.ravel(), v.ravel()).reshape(u.shape)

    def _surface_local(self, u, v) -> np.ndarray:
        z = self.ground.local(u, v) + self._lowveg_local(u, v)
        z = np.fmax(z, self._roof_local(u, v)[0])
        return np.fmax(z, self._canopy_local(u, v)[0])

    def surface(self, x, y) -> np.ndarray:
        """True top surface: max(terrain + low vegetation, roof, canopy)."""
        u, v = self._loc(x, y)
        return self._surface_local(u.ravel(), v.ravel()).reshape(u.shape)

    def tree_tops(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stem positions and absolute apex z of every tree."""
        ox, oy = self.origin
        t = self._t
        return t["u"] + ox, t["v"] + oy, t["apex"].copy()

    def building_tops(self) -> np.ndarray:
        """Absolute z of each building's highest roof point."""
        return np.array([b.top for b in self.buildings], np.float64)

    # -- grids of truth
    def cell_centres(self, cell: float, bounds: Bounds | None = None) -> tuple[np.ndarray, np.ndarray]:
        """North-up meshgrid (row 0 = north) of cell centres on the global grid floor(x / cell).

        ``bounds`` (default: the scene bounds) is snapped outwards to whole cells.
        """
        b = self.bounds if bounds is None else bounds
        i0, j0 = math.floor(b[0] / cell + 1e-9), math.floor(b[1] / cell + 1e-9)
        i1, j1 = math.ceil(b[2] / cell - 1e-9), math.ceil(b[3] / cell - 1e-9)
        xs = (np.arange(i0, i1) + 0.5) * cell
        ys = (np.arange(j1 - 1, j0 - 1, -1) + 0.5) * cell
        return np.meshgrid(xs, ys)

    def truth_rasters(self, cell: float, bounds: Bounds | None = None) -> dict[str, np.ndarray]:
        """Truth sampled at cell centres (see :meth:`cell_centres`): ``dtm`` (terrain),
        ``dsm`` (surface), ``chm`` (dsm - dtm), ``building`` (index, -1 none), ``tree``
        (index, -1 none), ``lowveg`` (low vegetation height), ``open`` (no building, crown
        or low vegetation within one cell), ``void`` (no data there), ``x``, ``y``."""
        X, Y = self.cell_centres(cell, bounds)
        u, v = self._loc(X, Y)
        uf, vf = u.ravel(), v.ravel()
        dtm = self.ground.local(uf, vf)
        low = self._lowveg_local(uf, vf)
        roof, bidx = self._roof_local(uf, vf)
        can, _, tidx, _ = self._canopy_local(uf, vf)
        dsm = np.fmax(np.fmax(dtm + low, roof), can)
        occ = ((bidx >= 0) | (tidx >= 0) | (low > 0)).reshape(u.shape)
        from scipy.ndimage import binary_dilation

        open_ = ~binary_dilation(occ, iterations=1)
        sh = u.shape
        return {"x": X, "y": Y, "dtm": dtm.reshape(sh), "dsm": dsm.reshape(sh), "chm": (dsm - dtm).reshape(sh),
                "building": bidx.reshape(sh), "tree": tidx.reshape(sh), "lowveg": low.reshape(sh), "open": open_,
                "void": self.in_void(X, Y)}

    def _loc(self, x, y):
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        x, y = np.broadcast_arrays(x, y)
        return x - self.bounds[0], y - self.bounds[1]


# --------------------------------------------------------------------------- generation
def _make_terrain(rng: np.random.Generator, kind: str, bounds: Bounds, max_slope_deg: float) -> Terrain:
    x0, y0, x1, y1 = bounds
    w, h = x1 - x0, y1 - y0
    base = float(rng.uniform(*_BASE_Z[kind]))
    origin = (x0, y0)
    if kind == "flat":
        ang = rng.uniform(0, 2 * np.pi)
        g = math.tan(math.radians(max_slope_deg))
        # the plane passes through `base` at the scene centre
        gx, gy = g * math.cos(ang), g * math.sin(ang)
        return Terrain(origin, base - gx * w / 2 - gy * h / 2, gx, gy)
    lam = {"urban": (250.0, 1200.0), "forest": (180.0, 800.0), "steep": (140.0, 600.0)}[kind]
    nw = 7
    lams = np.exp(rng.uniform(np.log(lam[0]), np.log(lam[1]), nw))
    dirs = rng.uniform(0, 2 * np.pi, nw)
    k = 2 * np.pi / lams
    # amplitude ∝ wavelength^1.3: long waves carry the relief, short ones add texture
    amp = (lams / lam[0]) ** 1.3 * rng.uniform(0.5, 1.0, nw)
    waves = np.column_stack([k * np.cos(dirs), k * np.sin(dirs), rng.uniform(0, 2 * np.pi, nw), amp])
    nb = 4
    sig = rng.uniform(0.12, 0.35, nb) * max(w, h, 300.0)
    bumps = np.column_stack([rng.uniform(-0.1, 1.1, nb) * w, rng.uniform(-0.1, 1.1, nb) * h, sig,
                             rng.choice([-1.0, 1.0], nb) * rng.uniform(0.5, 1.5, nb) * sig / lam[0] * amp.mean() * 3])
    t = Terrain(origin, base, 0.0, 0.0, waves, bumps)
    # scale the relief so that the steepest slope over the scene (plus a 100 m buffer) is
    # exactly max_slope_deg: the gradient is linear in the relief amplitude.
    m = 100.0
    step = max(1.0, max(w, h) / 1500.0)
    gu = np.arange(-m, w + m + step / 2, step)
    gv = np.arange(-m, h + m + step / 2, step)
    gmax = 0.0
    for rows in np.array_split(gv, max(1, len(gv) * len(gu) // 2_000_000 + 1)):
        U, V = np.meshgrid(gu, rows)
        dx, dy = t.gradient_local(U, V)
        gmax = max(gmax, float(np.sqrt((dx * dx + dy * dy).max())))
    if gmax == 0 or max_slope_deg == 0:
        return t.scaled(0.0)
    return t.scaled(math.tan(math.radians(max_slope_deg)) / gmax)


def _segments_1d(rng, lo, hi, block, street):
    """Alternating streets and blocks along one axis covering [lo, hi].

    Returns (block_lo, block_hi, street_centre, street_width)."""
    n = int((hi - lo) / (block[0] + street[0])) + 3
    bw = rng.uniform(*block, n)
    sw = rng.uniform(*street, n + 1)
    start = lo - rng.uniform(0.3, 1.0) * block[1]
    # street i, then block i
    widths = np.empty(2 * n + 1)
    widths[0::2] = sw
    widths[1::2] = bw
    edges = start + np.concatenate([[0.0], np.cumsum(widths)])
    s_lo, s_hi = edges[0:-1:2], edges[1::2]
    b_lo, b_hi = edges[1:-1:2], edges[2::2]
    keep = (b_hi > lo) & (b_lo < hi)
    return b_lo[keep], b_hi[keep], (s_lo + s_hi) / 2, s_hi - s_lo


def _lots(rng, blocks, target):
    """Split blocks (n, 4: x0, y0, x1, y1) into a regular grid of lots near ``target`` size.

    ``target`` is (n, 2) per block. Returns lots (m, 4) and their block index (m,)."""
    bw = blocks[:, 2] - blocks[:, 0]
    bh = blocks[:, 3] - blocks[:, 1]
    nlx = np.maximum(1, np.round(bw / target[:, 0])).astype(np.int64)
    nly = np.maximum(1, np.round(bh / target[:, 1])).astype(np.int64)
    m = nlx * nly
    bid = np.repeat(np.arange(len(blocks)), m)
    k = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m)
    i = k % nlx[bid]
    j = k // nlx[bid]
    lw = bw[bid] / nlx[bid]
    lh = bh[bid] / nly[bid]
    x0 = blocks[bid, 0] + i * lw
    y0 = blocks[bid, 1] + j * lh
    return np.column_stack([x0, y0, x0 + lw, y0 + lh]), bid


def _buildings_in_lots(rng, lots, setback, p_rot, eave_range, p_gabled, bounds, edge_margin=3.0):
    """One building per lot (where it fits). Returns a dict of arrays."""
    n = len(lots)
    wav = lots[:, 2] - lots[:, 0] - 2 * setback
    hav = lots[:, 3] - lots[:, 1] - 2 * setback
    wav = np.minimum(wav, 60.0)
    hav = np.minimum(hav, 60.0)
    bx = np.maximum(8.0, wav * rng.uniform(0.55, 1.0, n))
    by = np.maximum(8.0, hav * rng.uniform(0.55, 1.0, n))
    along_x = bx >= by
    L = np.where(along_x, bx, by)
    W = np.where(along_x, by, bx)
    ang = np.where(along_x, 0.0, np.pi / 2)
    # some buildings rotated, shrunk to stay inside the lot
    rot = rng.random(n) < p_rot
    d = rng.uniform(-np.pi / 4, np.pi / 4, n)
    ang2 = ang + d
    c, s = np.abs(np.cos(ang2)), np.abs(np.sin(ang2))
    ex, ey = L * c + W * s, L * s + W * c
    f = np.minimum(1.0, np.minimum(wav / ex, hav / ey))
    ok_rot = rot & (W * f >= 8.0)
    L = np.where(ok_rot, L * f, L)
    W = np.where(ok_rot, W * f, W)
    ang = np.where(ok_rot, ang2, ang)
    c, s = np.abs(np.cos(ang)), np.abs(np.sin(ang))
    ex, ey = L * c + W * s, L * s + W * c
    fits = (ex <= wav + 1e-9) & (ey <= hav + 1e-9) & (W >= 8.0)
    cx = (lots[:, 0] + lots[:, 2]) / 2 + rng.uniform(-0.5, 0.5, n) * np.maximum(wav - ex, 0)
    cy = (lots[:, 1] + lots[:, 3]) / 2 + rng.uniform(-0.5, 0.5, n) * np.maximum(hav - ey, 0)
    x0, y0, x1, y1 = bounds
    inside = (cx - ex / 2 >= x0 + edge_margin) & (cx + ex / 2 <= x1 - edge_margin) & \
             (cy - ey / 2 >= y0 + edge_margin) & (cy + ey / 2 <= y1 - edge_margin)
    gab = (rng.random(n) < p_gabled) & (W <= 20.0)
    eave = eave_range[0] + (eave_range[1] - eave_range[0]) * rng.random(n) ** 2
    pitch = np.radians(rng.uniform(25.0, 45.0, n))
    ridge = np.where(gab, W / 2 * np.tan(pitch), 0.0)
    ridge = np.minimum(ridge, np.maximum(40.0 - eave, 0.0))
    gab &= ridge > 0.5
    ridge = np.where(gab, ridge, 0.0)
    keep = fits & inside
    ang = np.mod(ang, np.pi)
    return {"cx": cx[keep], "cy": cy[keep], "width": W[keep], "length": L[keep], "angle": ang[keep],
            "height": eave[keep], "ridge": ridge[keep], "gabled": gab[keep]}


def _concat(ds):
    return {k: np.concatenate([d[k] for d in ds]) for k in ds[0]}


def _crown_clear_of_buildings(tx, ty, tr, b: dict, margin=1.0) -> np.ndarray:
    """Mask of trees whose crown stays ``margin`` m clear of every building footprint."""
    if len(b["cx"]) == 0 or len(tx) == 0:
        return np.ones(len(tx), bool)
    from scipy.spatial import cKDTree

    half_diag = np.hypot(b["length"], b["width"]).max() / 2
    tree = cKDTree(np.column_stack([b["cx"], b["cy"]]))
    reach = float(tr.max() + margin + half_diag)
    lists = tree.query_ball_point(np.column_stack([tx, ty]), reach)
    cnt = np.fromiter((len(l) for l in lists), np.int64, len(lists))
    ti = np.repeat(np.arange(len(tx)), cnt)
    bi = np.fromiter((j for l in lists for j in l), np.int64, int(cnt.sum()))
    du = tx[ti] - b["cx"][bi]
    dv = ty[ti] - b["cy"][bi]
    c, s = np.cos(b["angle"][bi]), np.sin(b["angle"][bi])
    a = np.maximum(np.abs(du * c + dv * s) - b["length"][bi] / 2, 0)
    w = np.maximum(np.abs(dv * c - du * s) - b["width"][bi] / 2, 0)
    bad = np.hypot(a, w) < tr[ti] + margin
    ok = np.ones(len(tx), bool)
    ok[ti[bad]] = False
    return ok


def _thin_trees(rng, tx, ty, th, tr, spacing=0.8):
    """Keep a maximal set of trees with d_ij >= max(spacing (r_i + r_j), max(r_i, r_j) + 0.5),
    taller trees first.

    Luby-style rounds: a tree wins when it beats every still-active rival; winners
    knock out their rivals. Vectorised over pairs from a KD-tree."""
    n = len(tx)
    if n == 0:
        return np.zeros(0, bool)
    from scipy.spatial import cKDTree

    pairs = cKDTree(np.column_stack([tx, ty])).query_pairs(max(2 * spacing, 1.0) * float(tr.max()) + 0.5,
                                                                    output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        d = np.hypot(tx[i] - tx[j], ty[i] - ty[j])
        # crowns may interlock, but neither apex comes within 0.5 m of the other's crown
        conflict = d < np.maximum(spacing * (tr[i] + tr[j]), np.maximum(tr[i], tr[j]) + 0.5)
        i, j = i[conflict], j[conflict]
    else:
        i = j = np.zeros(0, np.int64)
    prio = th + rng.uniform(0, 6.0, n)
    active = np.ones(n, bool)
    keep = np.zeros(n, bool)
    while active.any():
        live = active[i] & active[j]
        li, lj = i[live], j[live]
        blocked = np.zeros(n, bool)
        blocked[li[prio[lj] > prio[li]]] = True
        blocked[lj[prio[li] > prio[lj]]] = True
        win = active & ~blocked
        keep |= win
        lose = np.zeros(n, bool)
        lose[lj[win[li]]] = True
        lose[li[win[lj]]] = True
        active &= ~win & ~lose
    return keep


def _tree_shape(rng, h, conifer):
    n = len(h)
    r = np.where(conifer, 0.12 * h + rng.uniform(0.6, 1.2, n), 0.2 * h + rng.uniform(0.8, 1.6, n))
    r = np.clip(r, 1.2, 6.0)
    depth = h * np.where(conifer, rng.uniform(0.6, 0.8, n), rng.uniform(0.45, 0.65, n))
    depth = np.minimum(depth, h - 1.0)
    return r, depth


def _urban_objects(rng, bounds, kind):
    x0, y0, x1, y1 = bounds
    if kind == "flat":
        block, street = (60.0, 100.0), (18.0, 28.0)
    else:
        block, street = (50.0, 110.0), (14.0, 24.0)
    bx0, bx1, scx, sw_x = _segments_1d(rng, x0, x1, block, street)
    by0, by1, scy, sw_y = _segments_1d(rng, y0, y1, block, street)
    BX0, BY0 = np.meshgrid(bx0, by0)
    BX1, BY1 = np.meshgrid(bx1, by1)
    blocks = np.column_stack([BX0.ravel(), BY0.ravel(), BX1.ravel(), BY1.ravel()])
    nbk = len(blocks)
    if kind == "flat":
        btype = rng.choice(4, nbk, p=[0.0, 0.35, 0.35, 0.30])  # 0 big, 1 medium, 2 houses, 3 park
    else:
        btype = rng.choice(4, nbk, p=[0.25, 0.35, 0.28, 0.12])
    tgt_lo = np.array([45.0, 20.0, 12.0, 1e9])[btype]
    tgt_hi = np.array([70.0, 32.0, 18.0, 1e9])[btype]
    target = np.column_stack([rng.uniform(tgt_lo, tgt_hi), rng.uniform(tgt_lo, tgt_hi)])
    parts = []
    specs = {  # setback, p_rot, eave range, p_gabled
        0: (4.0, 0.15, (10.0, 40.0), 0.0),
        1: (3.0, 0.25, (5.0, 25.0), 0.3),
        2: (2.0, 0.2, (3.0, 9.0), 0.85),
    }
    for t, (sb, prot, er, pg) in specs.items():
        sel = blocks[btype == t]
        if len(sel) == 0:
            continue
        if kind == "flat":  # one building per block, well inside it: open ground all round
            lots = sel[rng.random(len(sel)) < 0.7]
            sb = rng.uniform(10.0, 25.0, len(lots))
        else:
            lots, _ = _lots(rng, sel, target[btype == t])
        parts.append(_buildings_in_lots(rng, lots, sb, prot, er, pg, bounds))
    b = _concat(parts) if parts else None
    if b is None or len(b["cx"]) == 0:
        b = {k: np.zeros(0) for k in ("cx", "cy", "width", "length", "angle", "height", "ridge")}
        b["gabled"] = np.zeros(0, bool)
    # trees: street rows, parks, yards
    cand = []
    spacing = rng.uniform(8.0, 14.0)
    for centres, widths, horizontal in ((scy, sw_y, True), (scx, sw_x, False)):
        for c, w in zip(centres, widths):
            if rng.random() < 0.35:
                continue
            lo, hi = (x0, x1) if horizontal else (y0, y1)
            s = np.arange(lo + rng.uniform(0, spacing), hi, spacing)
            for side in (-1.0, 1.0):
                off = c + side * (w / 2 - 2.5)
                s2 = s[rng.random(len(s)) < 0.75]
                other = np.full(len(s2), off)
                pos = np.column_stack([s2, other] if horizontal else [other, s2])
                cand.append(pos)
    park = blocks[btype == 3]
    yards = blocks[(btype == 1) | (btype == 2)]
    for bl, dens in ((park, 1 / 60.0), (yards, 1 / 400.0)):
        for q in bl:
            area = (q[2] - q[0]) * (q[3] - q[1])
            m = rng.poisson(area * dens * (0.3 if kind == "flat" else 1.0))
            cand.append(np.column_stack([rng.uniform(q[0], q[2], m), rng.uniform(q[1], q[3], m)]))
    cand = np.concatenate(cand) if cand else np.zeros((0, 2))
    if kind == "flat":
        cand = cand[rng.random(len(cand)) < 0.08]
    tx, ty = cand[:, 0], cand[:, 1]
    nt = len(tx)
    th = 5.0 + 17.0 * rng.random(nt) ** 1.3
    conifer = rng.random(nt) < 0.2
    tr, td = _tree_shape(rng, th, conifer)
    inb = (tx > x0 + 1) & (tx < x1 - 1) & (ty > y0 + 1) & (ty < y1 - 1)
    ok = inb & _crown_clear_of_buildings(tx, ty, tr, b)
    tx, ty, th, tr, td = tx[ok], ty[ok], th[ok], tr[ok], td[ok]
    keep = _thin_trees(rng, tx, ty, th, tr)
    trees = (tx[keep], ty[keep], th[keep], tr[keep], td[keep])
    return b, trees


def _make_understory(rng, bounds, cover=0.25, gain=1.0) -> Terrain:
    """Patchy low vegetation: a thresholded sum of short sinusoids (wavelengths 6–30 m).

    The sum is roughly N(0, 1); heights are gain * (sum - threshold), kept where they
    reach UNDERSTORY_MIN, so about ``cover`` of the ground carries low vegetation."""
    from statistics import NormalDist

    nk = 5
    lam = rng.uniform(6.0, 30.0, nk)
    d = rng.uniform(0, 2 * np.pi, nk)
    k = 2 * np.pi / lam
    waves = np.column_stack([k * np.cos(d), k * np.sin(d), rng.uniform(0, 2 * np.pi, nk),
                             np.full(nk, gain / math.sqrt(nk / 2))])
    thr = NormalDist().inv_cdf(1.0 - cover) - UNDERSTORY_MIN / gain
    return Terrain((bounds[0], bounds[1]), -gain * thr, 0.0, 0.0, waves)


def _forest_trees(rng, bounds):
    x0, y0, x1, y1 = bounds
    w, h = x1 - x0, y1 - y0
    n = rng.poisson(w * h / 7.0)
    tx = rng.uniform(x0, x1, n)
    ty = rng.uniform(y0, y1, n)
    # stand height varies smoothly: old stands, young regrowth, a clearing or two
    u, v = tx - x0, ty - y0
    stand = np.full(n, 17.0)
    for _ in range(3):
        lam = rng.uniform(150, 500)
        d = rng.uniform(0, 2 * np.pi)
        amp, phase = rng.uniform(3.0, 5.0), rng.uniform(0, 2 * np.pi)
        stand += amp * np.sin(2 * np.pi / lam * (u * np.cos(d) + v * np.sin(d)) + phase)
    keep = np.ones(n, bool)
    for _ in range(rng.integers(1, 3)):
        cu, cv, rr = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(15, 35)
        keep &= np.hypot(u - cu, v - cv) > rr
    th = np.clip(np.maximum(stand, 8.0) * rng.uniform(0.5, 1.25, n), 4.0, 30.0)
    r = rng.random(n)  # a few veterans over the canopy, and regrowth beneath it
    th = np.where(r < 0.04, rng.uniform(24.0, 30.0, n), np.where(r > 0.9, rng.uniform(4.0, 8.0, n), th))
    conifer = rng.random(n) < 0.6
    tr, td = _tree_shape(rng, th, conifer)
    tx, ty, th, tr, td = tx[keep], ty[keep], th[keep], tr[keep], td[keep]
    k = _thin_trees(rng, tx, ty, th, tr)
    return tx[k], ty[k], th[k], tr[k], td[k]


def make_scene(seed: int = 0, bounds: Bounds = DEFAULT_BOUNDS, kind: str = "urban", crs: str = "EPSG:25832",
               max_slope_deg: float | None = None, voids: int = 0) -> Scene:
    """A seeded synthetic scene.

    kinds: ``urban`` (rolling terrain, max slope 10°, dense flat and gabled buildings
    8–60 m across and 3–40 m high, street, park and yard trees), ``forest`` (rolling
    terrain, max 15°, dense trees 4–30 m), ``steep`` (the forest on slopes up to 29.5°),
    ``flat`` (a plane tilted 1°, a few buildings and trees with open ground between).
    ``max_slope_deg`` overrides the kind's maximum terrain slope (reached exactly,
    inside the bounds plus a 100 m margin). ``voids`` adds that many round data voids
    (radius 10–30 m, like ponds or black roofs) where the survey records no returns.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    bounds = tuple(float(b) for b in bounds)
    if not (bounds[2] > bounds[0] and bounds[3] > bounds[1]):
        raise ValueError(f"empty scene bounds {bounds}")
    slope = _MAX_SLOPE[kind] if max_slope_deg is None else float(max_slope_deg)
    if not 0 <= slope < 60:
        raise ValueError(f"max_slope_deg must be in [0, 60), not {slope}")
    rng = np.random.default_rng([int(seed), KINDS.index(kind)])
    terrain = _make_terrain(rng, kind, bounds, slope)
    buildings: list[Building] = []
    if kind in ("urban", "flat"):
        b, (tx, ty, th, tr, td) = _urban_objects(rng, bounds, kind)
        order = np.lexsort((b["cx"], b["cy"]))
        for i in order:
            buildings.append(Building("gabled" if b["gabled"][i] else "flat", float(b["cx"][i]), float(b["cy"][i]),
                                      float(b["width"][i]), float(b["length"][i]), float(b["angle"][i]),
                                      float(b["height"][i]), float(b["ridge"][i])))
        understory = None
    else:
        tx, ty, th, tr, td = _forest_trees(rng, bounds)
        understory = _make_understory(rng, bounds)
    order = np.lexsort((tx, ty))
    trees = [Tree(float(tx[i]), float(ty[i]), float(th[i]), float(tr[i]), float(td[i])) for i in order]
    vrng = np.random.default_rng([int(seed), KINDS.index(kind), 99])
    vr = vrng.uniform(10.0, 30.0, int(voids))
    vx = vrng.uniform(bounds[0] + vr, bounds[2] - vr)
    vy = vrng.uniform(bounds[1] + vr, bounds[3] - vr)
    return Scene(bounds, crs, int(seed), kind, buildings, trees, terrain, understory,
                 [(float(a), float(b), float(c)) for a, b, c in zip(vx, vy, vr)])


# --------------------------------------------------------------------------- survey
_FLY_HEIGHT = 1000.0  # m above ground
_SPEED = 60.0  # m/s
_STRIP = 250.0  # m, strip width (across track)
_LINE_RATE = 150.0  # scan lines per second


def _pulse_grid(w, h, density, win=None):
    """Cells of the jittered pulse grid in acquisition order, with each pulse's strip and
    time since the survey's start. ``win`` = (i0, i1, j0, j1) restricts it to a block of
    cells (half-open ranges) without changing anything else.

    West-east flight lines, strips of ``_STRIP`` m stacked northwards, flown alternately
    eastwards and westwards; each grid column of a strip is one scan line."""
    q = math.sqrt(density)
    nx, ny = max(1, int(round(w * q))), max(1, int(round(h * q)))
    sx, sy = w / nx, h / ny
    if win is None:
        i0, i1, j0, j1 = 0, nx, 0, ny
    else:
        i0, i1, j0, j1 = max(0, win[0]), min(nx, win[1]), max(0, win[2]), min(ny, win[3])
    nstrip = max(1, int(math.ceil(h / _STRIP - 1e-9)))
    row_strip = np.minimum(((np.arange(ny) + 0.5) * sy // _STRIP).astype(np.int64), nstrip - 1)
    first = np.searchsorted(row_strip, np.arange(nstrip + 1))
    strip_dur = w / _SPEED + 90.0  # line plus turn
    I, J, S, T = [np.zeros(0, np.int32)], [np.zeros(0, np.int32)], [np.zeros(0, np.int16)], [np.zeros(0)]
    for st in range(nstrip):
        f0, f1 = int(first[st]), int(first[st + 1])
        r0, r1 = max(f0, j0), min(f1, j1)
        if r1 <= r0 or i1 <= i0:
            continue
        nr = r1 - r0
        cols = np.arange(i0, i1, dtype=np.int32) if st % 2 == 0 else np.arange(i1 - 1, i0 - 1, -1, dtype=np.int32)
        rank = cols if st % 2 == 0 else (nx - 1 - cols)
        rows = np.arange(r0, r1, dtype=np.int32)
        I.append(np.repeat(cols, nr))
        J.append(np.tile(rows, len(cols)))
        S.append(np.full(len(cols) * nr, st, np.int16))
        line = np.repeat(rank, nr) + np.tile((rows - f0 + 0.5) / (f1 - f0), len(cols))  # scan line + position
        T.append(st * strip_dur + line * (sx / _SPEED))
    return np.concatenate(I), np.concatenate(J), np.concatenate(S), np.concatenate(T), sx, sy, nx, ny


@numba.njit(cache=True, nogil=True)
def _cell_jitter(I, J, nx, key, ju, jv):
    """Uniform [0, 1) jitter of each grid cell, a pure function of (key, cell): splitmix64."""
    for n in range(I.shape[0]):
        c = (np.uint64(J[n]) * np.uint64(nx) + np.uint64(I[n])) * np.uint64(2) + key
        for m in range(2):
            z = c + np.uint64(m) + np.uint64(0x9E3779B97F4A7C15)
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = z ^ (z >> np.uint64(31))
            r = (z >> np.uint64(11)) * (1.0 / 9007199254740992.0)
            if m == 0:
                ju[n] = r
            else:
                jv[n] = r


def sample_points(scene: Scene, density: float = 12.0, seed: int | None = None, outlier_fraction: float = 0.01,
                  noise_sd: float = 0.03, window: Bounds | None = None) -> dict[str, np.ndarray]:
    """Simulate an airborne survey of ``scene``.

    Pulses fall at ``density`` per m² on a jittered grid (one pulse per cell of
    1/density m²: uniform coverage, exact density). Each pulse's first return is on the
    true top surface. Pulses into a crown give 1–4 returns: the first on the canopy, the
    intermediate ones inside the crown, the last on the ground with a probability that
    grows towards the crown's rim. Noise N(0, noise_sd) is added to every z. Then
    ``outlier_fraction`` of the final points are single-return outliers on the line of
    sight of random pulses, half high (10–100 m above the surface, "birds") and half low
    (5–50 m below the ground, multipath).

    Returns arrays: x, y, z (float64, absolute), classification (uint8 truth: 2 ground,
    6 roof, 3/4/5 vegetation < 0.5 / < 2 / >= 2 m above ground, 7 outlier),
    return_number, number_of_returns (uint8), intensity (uint16), gps_time (float64),
    point_source_id (uint16, flight line), scan_angle (float32, degrees), ground (bool:
    within 0.15 m of the true terrain and not an outlier). Points are in acquisition
    (gps_time) order, the returns of a pulse consecutive. ``seed`` (default: derived
    from the scene's) seeds the survey independently of the scene.

    ``window`` (absolute xmin, ymin, xmax, ymax) samples only the part of the survey inside
    it and returns the points with x in [xmin, xmax) and y in [ymin, ymax): memory bounded
    by the window. Pulse positions and times do not depend on the window, so windows that
    tile the scene give exactly the pulses of the whole survey; the returns, noise and
    outliers are drawn per window (seeded by its position).
    """
    if not density > 0:
        raise ValueError(f"density must be positive, not {density}")
    if not 0 <= outlier_fraction < 0.5:
        raise ValueError(f"outlier_fraction must be in [0, 0.5), not {outlier_fraction}")
    if not noise_sd >= 0:
        raise ValueError(f"noise_sd must be >= 0, not {noise_sd}")
    x0, y0, x1, y1 = scene.bounds
    w, h = x1 - x0, y1 - y0
    base_key = [scene.seed, 1 if seed is None else 2, 0 if seed is None else int(seed), int(round(density * 1000))]
    win = None
    if window is not None:
        q = math.sqrt(density)
        csx, csy = w / max(1, int(round(w * q))), h / max(1, int(round(h * q)))
        win = (math.floor((window[0] - x0) / csx) - 1, math.ceil((window[2] - x0) / csx) + 1,
               math.floor((window[1] - y0) / csy) - 1, math.ceil((window[3] - y0) / csy) + 1)
        rng = np.random.default_rng(base_key + [3, win[0] + 2 ** 31, win[2] + 2 ** 31])
    else:
        rng = np.random.default_rng(base_key)
    I, J, strip, t_rel, sx, sy, nx, ny = _pulse_grid(w, h, density, win)
    n = len(I)
    key = np.uint64(int(np.random.SeedSequence(base_key).generate_state(1, np.uint64)[0]))
    u = np.empty(n)
    v = np.empty(n)
    _cell_jitter(I, J, nx, key, u, v)
    u += I
    u *= sx
    v += J
    v *= sy
    del I, J
    if scene.voids:
        seen = ~scene.in_void(u + x0, v + y0)
        u, v, strip, t_rel = u[seen], v[seen], strip[seen], t_rel[seen]
        n = len(u)
    t_pulse = _GPS_EPOCH + (scene.seed % 1000) * 86400.0 + t_rel
    del t_rel
    across = v - (strip.astype(np.float64) + 0.5) * _STRIP

    g = scene.ground
    tz = g.local(u, v)
    hu = scene._lowveg_local(u, v)
    gz = tz + hu  # the ground as seen from above: terrain or low vegetation
    _, rz, edge = scene._building_local(u, v)
    ctop, cbot, tid, rho2 = scene._canopy_local(u, v)
    is_roof = ~np.isnan(rz)
    is_can = ~is_roof & (ctop > gz + 0.05)  # NaN compares False
    z1 = np.where(is_roof, rz, np.where(is_can, ctop, gz))
    kind1 = np.where(is_roof, 1, np.where(is_can | (hu > 0), 2, 0)).astype(np.int8)  # 0 ground 1 roof 2 veg 3 outlier
    del rz

    # --- returns of pulses into crowns
    c = np.flatnonzero(is_can)
    m = len(c)
    top = ctop[c]
    lo = np.maximum(cbot[c], gz[c] + 0.1)
    del ctop, cbot
    nret = rng.choice(np.array([1, 2, 3, 4], np.uint8), m, p=[0.2, 0.38, 0.28, 0.14])
    nret = np.where(top - lo > 0.3, nret, 1).astype(np.uint8)
    last_ground = (nret >= 2) & (rng.random(m) < 0.35 + 0.5 * rho2[c])
    n_in = nret.astype(np.int64) - 1 - last_ground
    U = rng.random((3, m))
    a_, b_ = np.minimum(U[0], U[1]), np.maximum(U[0], U[1])  # three-element sorting network
    c_ = np.maximum(b_, U[2])
    b_ = np.minimum(b_, U[2])
    U = np.column_stack([np.minimum(a_, b_), np.maximum(a_, b_), c_])
    del a_, b_, c_
    nr = np.ones(n, np.uint8)
    nr[c] = nret
    # pulses into tall enough low vegetation: half of them also return from the ground;
    # so do most pulses whose footprint (~0.3 m) straddles a roof's edge
    d = np.flatnonzero(~is_roof & ~is_can & (hu >= 0.6))
    d = d[rng.random(len(d)) < 0.5]
    e = np.flatnonzero(edge < 0.15)
    e = e[rng.random(len(e)) < 0.7]
    del edge
    d = np.concatenate([d, e])
    nr[d] = 2

    # --- outliers on the line of sight of random pulses, after that pulse's returns
    npts = n + int(n_in.sum()) + int(last_ground.sum()) + len(d)
    n_out = int(round(outlier_fraction / (1.0 - outlier_fraction) * npts))
    po = np.sort(rng.integers(0, n, n_out))
    nper = np.bincount(po, minlength=n)
    slots = nr.astype(np.int64) + nper
    off = np.cumsum(slots) - slots
    N = int(slots[-1] + off[-1]) if n else 0
    del slots

    X = np.empty(N); Y = np.empty(N); Zt = np.empty(N); TZ = np.empty(N)
    RN = np.empty(N, np.uint8); KD = np.empty(N, np.int8); P = np.empty(N, np.int64)
    # first returns
    X[off] = u; Y[off] = v; Zt[off] = z1; TZ[off] = tz; RN[off] = 1; KD[off] = kind1; P[off] = np.arange(n)
    del z1, kind1
    for k in range(3):
        s = np.flatnonzero(n_in > k)
        p = c[s]
        pos = off[p] + k + 1
        X[pos] = u[p]; Y[pos] = v[p]; TZ[pos] = tz[p]; P[pos] = p
        Zt[pos] = top[s] - (top[s] - lo[s]) * U[s, k]
        RN[pos] = k + 2; KD[pos] = 2
    s = np.flatnonzero(last_ground)
    p = c[s]
    pos = off[p] + nret[s].astype(np.int64) - 1
    X[pos] = u[p]; Y[pos] = v[p]; Zt[pos] = gz[p]; TZ[pos] = tz[p]; P[pos] = p
    RN[pos] = nret[s]; KD[pos] = np.where(hu[p] > 0, 2, 0)
    pos = off[d] + 1
    X[pos] = u[d]; Y[pos] = v[d]; Zt[pos] = tz[d]; TZ[pos] = tz[d]; P[pos] = d; RN[pos] = 2; KD[pos] = 0
    if n_out:
        first_of = np.searchsorted(po, po)
        pos = off[po] + nr[po].astype(np.int64) + (np.arange(n_out) - first_of)
        ou = np.clip(u[po] + rng.uniform(-0.5, 0.5, n_out), 0.0, np.nextafter(w, 0))
        ov = np.clip(v[po] + rng.uniform(-0.5, 0.5, n_out), 0.0, np.nextafter(h, 0))
        otz = g.local(ou, ov)
        osurf = scene._surface_local(ou, ov)
        high = rng.random(n_out) < 0.5
        X[pos] = ou; Y[pos] = ov; TZ[pos] = otz; P[pos] = po; RN[pos] = 1; KD[pos] = 3
        Zt[pos] = np.where(high, osurf + rng.uniform(10.0, 100.0, n_out), otz - rng.uniform(5.0, 50.0, n_out))
    del u, v, tz, gz, hu
    NR = nr[P]
    NR[KD == 3] = 1
    GT = t_pulse[P]
    del t_pulse

    # --- truth class, noise, intensity
    hag = Zt - TZ
    cls = np.full(N, CLASS_GROUND, np.uint8)
    cls[KD == 1] = CLASS_BUILDING
    veg = KD == 2
    hv = hag[veg]
    cls[veg] = CLASS_LOW_VEG + (hv >= 0.5).astype(np.uint8) + (hv >= 2.0).astype(np.uint8)
    cls[KD == 3] = CLASS_NOISE
    Z = Zt + rng.normal(0.0, noise_sd, N) if noise_sd > 0 else Zt
    del Zt
    ground = (np.abs(Z - TZ) <= 0.15) & (KD != 3)
    base_int = np.array([22000.0, 14000.0, 9000.0, 2500.0], np.float32)[KD]
    inten = base_int / RN * rng.uniform(0.75, 1.25, N).astype(np.float32)
    # absolute; the last ulp below the far edge stays inside the scene (and its tiles)
    X += x0
    Y += y0
    np.minimum(X, np.nextafter(x1, x0), out=X)
    np.minimum(Y, np.nextafter(y1, y0), out=Y)
    if window is not None:
        keep = (X >= window[0]) & (X < window[2]) & (Y >= window[1]) & (Y < window[3])
        P = P[keep]
        X, Y, Z, cls, RN, NR, inten, GT, ground = (a[keep] for a in (X, Y, Z, cls, RN, NR, inten, GT, ground))
    return {
        "x": X,
        "y": Y,
        "z": Z,
        "classification": cls,
        "return_number": RN,
        "number_of_returns": NR,
        "intensity": np.clip(inten, 1, 65535).astype(np.uint16),
        "gps_time": GT,
        "point_source_id": (strip[P] + 1).astype(np.uint16),
        "scan_angle": np.degrees(np.arctan2(across[P], _FLY_HEIGHT)).astype(np.float32),
        "ground": ground,
    }


# --------------------------------------------------------------------------- writing
def _crs_obj(crs):
    import pyproj

    return pyproj.CRS.from_user_input(crs)


def _header(crs, offsets, scale):
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    hdr = laspy.LasHeader(point_format=6, version="1.4")
    hdr.scales = np.array([scale, scale, scale])
    hdr.offsets = np.asarray(offsets, np.float64)
    hdr.system_identifier = "pointmill synthetic"
    hdr.generating_software = "pointmill workers.synthetic"
    hdr.creation_date = _CREATION_DATE
    hdr.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    # LAS 1.4 asks for OGC WKT (1); pyproj's WKT1_GDAL keeps the EPSG authority.
    hdr.vlrs.append(WktCoordinateSystemVlr(crs.to_wkt("WKT1_GDAL")))
    hdr.global_encoding.wkt = True
    return hdr


def write_tiles(scene: Scene, pts: dict[str, np.ndarray], out_dir, tile: float = 200.0,
                crs_of: Callable[[int, int], str | None] | None = None, classes: str = "none", laz: bool = True,
                scale: float = 0.001, laz_backend=None, transform: Callable | None = None) -> list[Path]:
    """Write ``pts`` as one LAS 1.4 point-format-6 file per tile of an origin-aligned grid.

    Tile (ti, tj) covers [ti*tile, (ti+1)*tile) x [tj*tile, (tj+1)*tile) in the scene CRS and
    is written to ``{kind}_{ti}_{tj}.laz`` (``.las`` with ``laz=False``). ``crs_of(ti, tj)``
    may return another CRS for a tile: its points are then transformed into it with pyproj
    (always_xy, horizontal only). The CRS goes into a WKT VLR. ``classes``: ``"none"``
    writes class 1 for every point (a raw cloud; outliers not flagged), ``"truth"`` the
    truth classes, ``"ground"`` class 2 for truth ground and 1 for the rest. Offsets are the
    tile's south-west corner floored to 1 m (in the tile's CRS), z offset 0; scales
    ``scale``. ``transform(crs, x, y, z) -> (x, y, z)``, when given, replaces that default
    for tiles whose CRS is not the scene's: e.g. to write heights in the file's own vertical
    datum with exactly the operation a reader will invert. A coordinate that would round onto a
    tile's east or north edge is written one scale step inside it, so that each file of the
    scene's CRS holds its half-open tile, as national tile deliveries do. Returns the paths,
    sorted by (tj, ti).
    """
    import laspy
    import pyproj

    if classes not in ("none", "truth", "ground"):
        raise ValueError(f"classes must be 'none', 'truth' or 'ground', not {classes!r}")
    if not tile > 0:
        raise ValueError(f"tile must be positive, not {tile}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    x, y = pts["x"], pts["y"]
    ti = np.floor(x / tile).astype(np.int64)
    tj = np.floor(y / tile).astype(np.int64)
    i0, j0 = int(ti.min()), int(tj.min())
    nti = int(ti.max()) - i0 + 1
    key = (tj - j0) * nti + (ti - i0)
    order = np.argsort(key.astype(np.int16) if nti * (int(tj.max()) - j0 + 1) < 32000 else key, kind="stable")
    counts = np.bincount(key, minlength=nti * (int(tj.max()) - j0 + 1))
    ends = np.cumsum(counts)
    scene_crs = _crs_obj(scene.crs)
    transformers: dict[str, pyproj.Transformer] = {}
    if classes == "truth":
        cls_all = pts["classification"]
    elif classes == "ground":
        cls_all = np.where(pts["ground"], CLASS_GROUND, CLASS_UNCLASSIFIED).astype(np.uint8)
    else:
        cls_all = None
    ext = ".laz" if laz else ".las"
    backend = laspy.LazBackend.Lazrs if laz_backend is None else laz_backend
    paths = []
    for k in np.flatnonzero(counts):
        sel = order[ends[k] - counts[k]: ends[k]]
        a, bj = int(k % nti) + i0, int(k // nti) + j0
        target = crs_of(a, bj) if crs_of is not None else None
        px, py, pz = x[sel], y[sel], pts["z"][sel]
        crs = scene_crs
        if target is not None:
            tcrs = _crs_obj(target)
            if not tcrs.equals(scene_crs):
                if transform is not None:
                    px, py, pz = (np.asarray(v, np.float64) for v in transform(target, px, py, pz))
                else:
                    key_ = tcrs.to_wkt()
                    if key_ not in transformers:
                        transformers[key_] = pyproj.Transformer.from_crs(scene_crs, tcrs, always_xy=True)
                    px, py = transformers[key_].transform(px, py)
                crs = tcrs
        if crs is scene_crs:
            off = (a * tile, bj * tile)
            off = (math.floor(off[0]), math.floor(off[1]))
        else:
            off = (math.floor(float(px.min())), math.floor(float(py.min())))
        hdr = _header(crs, (off[0], off[1], 0.0), scale)
        rec = laspy.ScaleAwarePointRecord.zeros(len(sel), header=hdr)
        X = np.round((px - off[0]) / scale).astype(np.int64)
        Y = np.round((py - off[1]) / scale).astype(np.int64)
        if crs is scene_crs:  # the file holds its tile's half-open square: nothing rounds onto its east/north edge
            np.minimum(X, math.ceil(((a + 1) * tile - off[0]) / scale - 1e-9) - 1, out=X)
            np.minimum(Y, math.ceil(((bj + 1) * tile - off[1]) / scale - 1e-9) - 1, out=Y)
        rec["X"] = X.astype(np.int32)
        rec["Y"] = Y.astype(np.int32)
        rec["Z"] = np.round(pz / scale).astype(np.int32)
        rec["intensity"] = pts["intensity"][sel]
        rec["return_number"] = pts["return_number"][sel]
        rec["number_of_returns"] = pts["number_of_returns"][sel]
        rec["classification"] = np.full(len(sel), CLASS_UNCLASSIFIED, np.uint8) if cls_all is None else cls_all[sel]
        rec["gps_time"] = pts["gps_time"][sel]
        if "point_source_id" in pts:
            rec["point_source_id"] = pts["point_source_id"][sel]
        if "scan_angle" in pts:
            rec["scan_angle"] = np.round(pts["scan_angle"][sel] / 0.006).astype(np.int16)
        las = laspy.LasData(hdr, rec)
        path = out_dir / f"{scene.kind}_{a}_{bj}{ext}"
        las.write(str(path), laz_backend=backend) if laz else las.write(str(path))
        paths.append(path)
    return paths


def write_scene(out_dir, seed: int = 0, kind: str = "urban", bounds: Bounds = DEFAULT_BOUNDS, density: float = 12.0,
                tile: float = 200.0, crs_of=None, classes: str = "none", crs: str = "EPSG:25832",
                max_slope_deg: float | None = None, outlier_fraction: float = 0.01, noise_sd: float = 0.03,
                laz: bool = True, per_tile: bool | None = None, voids: int = 0) -> tuple[Scene, list[Path]]:
    """make_scene + sample_points + write_tiles in one call.

    ``per_tile`` samples and writes one tile at a time (``sample_points(window=tile)``), so
    memory stays bounded for scenes of any size; by default it is used above 20 M pulses.
    """
    scene = make_scene(seed=seed, bounds=bounds, kind=kind, crs=crs, max_slope_deg=max_slope_deg, voids=voids)
    if per_tile is None:
        per_tile = scene.area * density > 20e6
    if not per_tile:
        pts = sample_points(scene, density=density, outlier_fraction=outlier_fraction, noise_sd=noise_sd)
        return scene, write_tiles(scene, pts, out_dir, tile=tile, crs_of=crs_of, classes=classes, laz=laz)
    x0, y0, x1, y1 = scene.bounds
    paths = []
    for tj in range(math.floor(y0 / tile), math.ceil(y1 / tile)):
        for ti in range(math.floor(x0 / tile), math.ceil(x1 / tile)):
            win = (max(x0, ti * tile), max(y0, tj * tile), min(x1, (ti + 1) * tile), min(y1, (tj + 1) * tile))
            if win[2] <= win[0] or win[3] <= win[1]:
                continue
            pts = sample_points(scene, density=density, outlier_fraction=outlier_fraction, noise_sd=noise_sd,
                                window=win)
            if len(pts["x"]):
                paths += write_tiles(scene, pts, out_dir, tile=tile, crs_of=crs_of, classes=classes, laz=laz)
    return scene, paths


def demo_city(out_dir, seed: int = 0, density: float = 8.0) -> tuple[Scene, list[Path]]:
    """The demo's city: 800 m x 800 m of urban scene in EPSG:25832 as 16 LAZ tiles of 200 m,
    about 5.6 M points at 8 pulses/m² (raw cloud: class 1 everywhere)."""
    x0, y0 = DEFAULT_BOUNDS[0], DEFAULT_BOUNDS[1]
    return write_scene(out_dir, seed=seed, kind="urban", bounds=(x0, y0, x0 + 800.0, y0 + 800.0), density=density,
                       tile=200.0, classes="none")
