"""Analytic building arrays with exact morphology: cube arrays as point clouds, and their truth.

:func:`cube_array` builds a :class:`~pointmill.testing.synthetic.Scene` of flat-roofed
square blocks (side ``b``, gap ``w``, height ``h``) on flat ground, the array shifted by
``offset`` metres (in x and y) from the job area's south-west corner and rotated
``rotation`` degrees anticlockwise about that shifted corner. :func:`exact_morphology`
gives, by polygon clipping, every morphology cell's exact λp, λf(θ) (meteorological θ)
and wall area index; a wall on a cell boundary belongs to the cell its building lies in,
as in :func:`pointmill.workers.morphology.tile_morphology`. :func:`run_array` writes the
scene's points as LAZ, runs the whole pipeline on them and returns the mosaic's layers.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .synthetic import Building, Scene, Terrain, sample_points, write_tiles

__all__ = ["AREA", "cube_array", "exact_morphology", "run_array", "run_arrays", "shifted_area", "interior_errors"]

# a 200 m job area (four 100 m morphology cells) in EPSG:25832, one 200 m tile
AREA = (500000.0, 5700000.0, 500200.0, 5700200.0)
MARGIN = 30.0  # m of scene around the area: more than the morphology stage's reach
SPACING = 600.0  # m between the areas of the scenes of one job (:func:`run_arrays`): beyond the chunks' buffers


def shifted_area(k: int, spacing: float = SPACING):
    """:data:`AREA` moved ``k * spacing`` metres east: the ``k``-th scene of a :func:`run_arrays` job."""
    return (AREA[0] + k * spacing, AREA[1], AREA[2] + k * spacing, AREA[3])


def _polygons(offset, rotation, b, w, extent, area=AREA):
    import shapely
    from shapely.geometry import Polygon, box

    period = b + w
    ox, oy = area[0] + offset, area[1] + offset
    c, s = math.cos(math.radians(rotation)), math.sin(math.radians(rotation))
    n = int(math.hypot(extent[2] - extent[0], extent[3] - extent[1]) / period) + 3
    region = box(*extent)
    out = []
    for i in range(-n, n + 1):
        for j in range(-n, n + 1):
            u = np.array([0, b, b, 0]) + i * period
            v = np.array([0, 0, b, b]) + j * period
            p = Polygon(np.column_stack([ox + u * c - v * s, oy + u * s + v * c]))
            if p.intersects(region):
                out.append(shapely.geometry.polygon.orient(p, 1.0))
    return out


def cube_array(offset: float = 0.0, rotation: float = 0.0, b: float = 10.0, w: float = 10.0, h: float = 10.0,
               margin: float = MARGIN, ground: float = 150.0, area=AREA):
    """(scene, polygons) of a cube array covering ``area`` plus ``margin`` (see the module docstring).

    Blocks whose footprint leaves the scene are dropped from the scene (not from the
    area: the margin is wider than a block). Another ``area`` (:func:`shifted_area`) gives the
    same array, translated."""
    x0, y0, x1, y1 = area[0] - margin, area[1] - margin, area[2] + margin, area[3] + margin
    polys = [p for p in _polygons(offset, rotation, b, w, (x0, y0, x1, y1), area)
             if p.bounds[0] >= x0 and p.bounds[1] >= y0 and p.bounds[2] <= x1 and p.bounds[3] <= y1]
    bl = []
    for p in polys:
        c = p.centroid
        bl.append(Building("flat", c.x, c.y, b, b, math.radians(rotation), h, 0.0, ground))
    scene = Scene((x0, y0, x1, y1), "EPSG:25832", 0, "flat", bl, [], Terrain(origin=(x0, y0), base=ground))
    return scene, polys


def exact_morphology(polys, heights, theta_deg, mcell: float = 100.0, area=AREA):
    """Exact per-cell (λp, λf(θ), wall area index) of flat-roofed polygons on flat ground.

    North-up (m, m) arrays over ``area`` (and (ndir, m, m) for λf)."""
    import shapely
    from shapely.geometry import box

    m = int(round((area[2] - area[0]) / mcell))
    t = np.radians(np.asarray(theta_deg, np.float64))
    wv = np.column_stack([np.sin(t), np.cos(t)])
    lp = np.zeros((m, m))
    lf = np.zeros((len(t), m, m))
    wai = np.zeros((m, m))
    cells = [(i, j, box(area[0] + j * mcell, area[3] - (i + 1) * mcell, area[0] + (j + 1) * mcell,
                        area[3] - i * mcell)) for i in range(m) for j in range(m)]
    for p, z in zip(polys, np.broadcast_to(heights, (len(polys),))):
        ring = np.asarray(shapely.geometry.polygon.orient(p, 1.0).exterior.coords)
        for i, j, cb in cells:
            if not p.intersects(cb):
                continue
            lp[i, j] += p.intersection(cb).area
            for a, bb in zip(ring[:-1], ring[1:]):
                d = (bb - a) / np.linalg.norm(bb - a)
                nrm = np.array([d[1], -d[0]])  # outward (anticlockwise ring)
                inward = 1e-7 * nrm
                seg = shapely.LineString([a - inward, bb - inward]).intersection(cb)
                if seg.length > 0:
                    lf[:, i, j] += z * seg.length * np.maximum(0.0, wv @ nrm)
                    wai[i, j] += z * seg.length
    a = mcell * mcell
    return lp / a, lf / a, wai / a


def run_array(scene, out_dir, density: float, directions, *, seed: int = 0, use_classes: bool = True,
              noise: bool = True, cell: float = 0.5, mcell: float = 100.0, tile: float = 200.0,
              laz: bool = True) -> dict:
    """Sample ``scene`` at ``density`` pts/m², write it as LAZ (truth classes; LAS with
    ``laz=False``: the same points, decoded faster), run the whole pipeline (catalogue scan,
    job, mosaic) over :data:`AREA` and return the morphology layers."""
    return run_arrays([(scene, AREA)], out_dir, density, directions, seed=seed, use_classes=use_classes,
                      noise=noise, cell=cell, mcell=mcell, tile=tile, laz=laz)[0]


def run_arrays(scenes, out_dir, density: float, directions, *, seed: int = 0, use_classes: bool = True,
               noise: bool = True, cell: float = 0.5, mcell: float = 100.0, tile: float = 200.0,
               laz: bool = True) -> list[dict]:
    """:func:`run_array` for several ``(scene, area)`` pairs in one job: each scene sampled on its
    own (the same seed: the points of a scene alone, translated with it), all written into one
    folder, scanned and run as one job over the box of the areas, and each area's morphology
    cells cut out of the mosaic. The areas (e.g. :func:`shifted_area`) lie on the tile grid, far
    enough apart that no chunk's buffer reaches another scene: each area's chunks read what they
    read when the scene runs alone, and the seam-free pipeline gives every cell what a job of
    that scene alone gives it. Only the areas' tiles run (``only_tiles``): a tile between, whose
    buffer reaches a scene, would cost as much as one of them."""
    import zarr

    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.service.job import run_serial
    from pointmill.service.spec import JobSpec

    out_dir = Path(out_dir)
    for scene, _ in scenes:
        pts = sample_points(scene, density=density, seed=seed, outlier_fraction=0.0)
        write_tiles(scene, pts, out_dir / "tiles", tile=100.0, classes="truth", laz=laz)
        del pts
    with Catalog(out_dir / "c.sqlite") as cat:
        scan(cat, [out_dir / "tiles"])
    areas = [a for _, a in scenes]
    box = (min(a[0] for a in areas), min(a[1] for a in areas), max(a[2] for a in areas), max(a[3] for a in areas))
    spec = JobSpec.parse({"catalog": str(out_dir / "c.sqlite"), "output": str(out_dir / "m.zarr"),
                          "crs": "EPSG:25832", "area": list(box), "tile": tile, "cell": cell,
                          "products": ["dsm", "dtm", "morphology"], "noise": {"enabled": noise},
                          "morphology": {"cell": mcell, "directions": list(map(float, directions)),
                                         "use_classes": use_classes}})
    buf = spec.effective_buffer()
    for i, a in enumerate(areas):
        assert all(v % tile == 0 for v in a), f"area {a} is not on the {tile:g} m tile grid"
        for b in areas[i + 1:]:  # the areas with their chunks' buffers and the scenes' margins do not meet
            gap = max(b[0] - a[2], a[0] - b[2], b[1] - a[3], a[1] - b[3])
            assert gap > buf + 2 * MARGIN, f"areas {a} and {b} only {gap:g} m apart"
    tiles = {(int(round(x / tile)), int(round(y / tile))) for a in areas
             for x in np.arange(a[0], a[2], tile) for y in np.arange(a[1], a[3], tile)}
    done = run_serial(spec, only_tiles=tiles)
    assert len(done) == len(tiles), (len(done), len(tiles))
    g = zarr.open_group(spec.output, mode="r")
    m = g["morphology"]  # the coarse layers live in the mosaic's morphology group
    full = {k: np.asarray(m[k][:], np.float64) for k in ("lambda_p", "lambda_f", "wall_area_index")}
    out = []
    for a in areas:  # north-up: row 0 is the box's north edge
        r0, c0 = int(round((box[3] - a[3]) / mcell)), int(round((a[0] - box[0]) / mcell))
        rs = slice(r0, r0 + int(round((a[3] - a[1]) / mcell)))
        cs = slice(c0, c0 + int(round((a[2] - a[0]) / mcell)))
        out.append({k: v[..., rs, cs] for k, v in full.items()})
    return out


def interior_errors(got: dict, lp, lf, wai) -> dict:
    """Relative errors (got / exact − 1) of λp (m, m), λf (ndir, m, m) and the wall area index."""
    return {"lambda_p": got["lambda_p"] / lp - 1.0, "lambda_f": got["lambda_f"] / lf - 1.0,
            "wall_area_index": got["wall_area_index"] / wai - 1.0}
