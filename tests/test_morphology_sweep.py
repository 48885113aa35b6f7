"""λp, λf(θ) and the wall area index from point clouds, through the whole pipeline, against closed form.

Cube arrays (b = w = h = 10 m, spacing 20 m, λp = 0.25) shifted by 0, 2.5, 5 and 7.3 m and
rotated by 0, 5, 10, 22.5, 30 and 45°, surveyed at 4.94 pts/m² (a jittered 0.45 m grid
that does not line up with the 0.5 m cells) and 11 pts/m², written as LAS, scanned and run
as a job (0.5 m cells, 100 m morphology cells, winds every 22.5°): every cell within 2 %.
Each scene runs once for all 16 winds. The default lane runs the hardest arrays (walls
0.05 m from a row of pixel centres, along the wind); the full sweep is marked slow: one job per
density and offset holds the six rotated arrays, 600 m apart (``run_arrays``: each scene
sampled alone and only its tile run, so every cell gets what a job of that scene alone gives it:
seam-free, and equal bit for bit when checked, at 11 pts/m² and offset 7.3 m).
``python bench/bench_lambda_f.py --seed 1`` prints the same figures as a table. The
survey seed is fixed (1: the method was developed on seed 0); the margin is thin: the
worst cell is 1.87 % with seed 1, 1.77 % with seed 0 and 2.28 % with seed 3 (a 5°
rotated array, wind from the south), so another seed can fail by a few tenths.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from pointmill.testing.arrays import AREA, cube_array, exact_morphology, run_array, run_arrays, shifted_area

WINDS = np.arange(16) * 22.5
DENSITIES = (1 / 0.45 ** 2, 11.0)
OFFSETS = (0.0, 2.5, 5.0, 7.3)
ROTATIONS = (0.0, 5.0, 10.0, 22.5, 30.0, 45.0)
TOL = 0.02


def errors(got, polys, area, where: str) -> tuple[list[str], np.ndarray]:
    """(the failures of one array, its λf errors) against the closed form of ``polys`` over ``area``."""
    lp, lf, wai = exact_morphology(polys, 10.0, WINDS, area=area)
    assert lp.shape == (2, 2) and np.allclose(lp.mean(), 0.25, atol=0.01)
    e_lp = np.abs(got["lambda_p"] / lp - 1.0)
    e_lf = np.abs(got["lambda_f"] / lf - 1.0)
    e_w = np.abs(got["wall_area_index"] / wai - 1.0)
    worst = np.unravel_index(e_lf.argmax(), e_lf.shape)
    bad = []
    if e_lp.max() > TOL:
        bad.append(f"λp {where}: {e_lp.max():.4f}")
    if e_lf.max() > TOL:
        bad.append(f"λf {where}, wind {WINDS[worst[0]]}°: {e_lf.max():.4f}")
    if e_w.max() > TOL:
        bad.append(f"wall area index {where}: {e_w.max():.4f}")
    return bad, e_lf


def check_array(tmp_path, density, offset, rotation, seed=1):
    scene, polys = cube_array(offset, rotation)
    got = run_array(scene, tmp_path, density, WINDS, seed=seed, laz=False)  # LAS: the same points, read faster
    bad, e_lf = errors(got, polys, AREA, f"density {density:.2f}, offset {offset}, rotation {rotation}")
    assert not bad, "; ".join(bad)
    return e_lf


def check_arrays(tmp_path, density, offset, rotations, seed=1):
    """Every rotation's array at ``density`` and ``offset``, in one job; all failures named at once."""
    arrays = [cube_array(offset, rot, area=shifted_area(k)) for k, rot in enumerate(rotations)]
    got = run_arrays([(scene, shifted_area(k)) for k, (scene, _) in enumerate(arrays)], tmp_path, density, WINDS,
                     seed=seed, laz=False)
    bad = []
    for k, (rot, g, (_, polys)) in enumerate(zip(rotations, got, arrays)):
        bad += errors(g, polys, shifted_area(k), f"density {density:.2f}, offset {offset}, rotation {rot}")[0]
    assert not bad, "; ".join(bad)


@pytest.mark.parametrize("density,offset,rotation", [(DENSITIES[0], 7.3, 0.0)])
def test_ragged_walls_along_the_wind(tmp_path, density, offset, rotation):
    """The staircase bias's worst case (+34 % before): walls 0.05 m from a row of pixel centres."""
    e = check_array(tmp_path, density, offset, rotation)
    assert e[0].max() <= TOL and e[4].max() <= TOL  # winds along the walls (north, east)


@pytest.mark.slow
@pytest.mark.parametrize("density,offset", list(itertools.product(DENSITIES, OFFSETS)))
def test_cube_array_sweep(tmp_path, density, offset):
    check_arrays(tmp_path, density, offset, ROTATIONS)
