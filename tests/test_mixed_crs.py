"""A catalogue in three CRSs and two height systems mosaics into one seam-free grid.

Synthetic 50 m files near 12° E / 51.5° N (where UTM zones 32 and 33 meet, in the old east
German networks), delivered in a diagonal pattern so that every join is between two CRSs:

- ETRS89 / UTM 32N + DHHN92 height (EPSG:25832+5783), the mosaic's own CRS;
- ETRS89 / UTM 33N + SNN76 height (EPSG:25833+5785): heights in another vertical datum,
  carried to DHHN92 by PROJ's EPSG vertical offset-and-slope operations (no grid), about 0.14 m
  here, so a skipped vertical shift would show as a step at every one of its joins;
- DHDN / 3-degree Gauss-Kruger zone 4 + DHHN92 height (EPSG:31468+5783): another datum
  (Bessel ellipsoid, 7-parameter Helmert).

Each file's points are written with the exact inverse of the operation the reader applies
(heights included), so the scene's terrain is the truth in the mosaic CRS.
"""
from __future__ import annotations

import laspy
import numpy as np
import pytest
import zarr
from pyproj import CRS

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.catalog.transform import apply_transform, plan_transform
from pointmill.service.job import prepare_job, run_serial
from pointmill.service.spec import JobSpec
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

MOSAIC = "EPSG:25832+5783"
CRSS = ("EPSG:25832+5783", "EPSG:25833+5785", "EPSG:31468+5783")
BOUNDS = (707800.0, 5709000.0, 708000.0, 5709200.0)  # 4 × 4 files of 50 m, 2 × 2 chunks of 100 m
FILE = 50.0


def _wkt(crs: str) -> str:
    return CRS.from_user_input(crs).to_wkt("WKT2_2019")


def _crs_index(ti: int, tj: int) -> int:
    return (ti + tj) % 3  # neighbours east and north always differ


def _to_file(target, x, y, z):
    """Scene (mosaic CRS) → file CRS: the inverse of the reader's own operation, heights included."""
    plan = plan_transform(_wkt(target), _wkt(MOSAIC))
    if plan.noop:
        return x, y, z
    return plan.transformer().transform(x, y, z, direction="INVERSE")


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixed")
    scene = make_scene(seed=12, bounds=BOUNDS, kind="urban")
    pts = sample_points(scene, density=8.0, seed=12)
    paths = write_tiles(scene, pts, root / "tiles", tile=FILE, crs_of=lambda ti, tj: CRSS[_crs_index(ti, tj)],
                        transform=_to_file)
    db = root / "c.sqlite"
    with Catalog(db) as cat:
        res = scan(cat, [root / "tiles"])
    spec = JobSpec.parse({"catalog": str(db), "output": str(root / "m.zarr"), "crs": MOSAIC, "area": list(BOUNDS),
                          "tile": 100.0, "cell": 1.0})
    prepared = prepare_job(spec, create_output=False)
    results = run_serial(spec)
    return scene, pts, paths, db, res, prepared, results, zarr.open_group(spec.output, mode="r")


def test_catalogue_holds_three_crs_and_heights_really_in_snn76(mixed):
    scene, pts, paths, db, res, prepared, results, _ = mixed
    assert len(paths) == 16 and not res.quarantined
    with Catalog(db) as cat:
        recs = {r.path: r for r in cat.files()}
    assert len({r.crs_wkt for r in recs.values()}) == 3
    mosaic_wkt = prepared.context.crs_wkt
    ti = np.floor(pts["x"] / FILE).astype(int)
    tj = np.floor(pts["y"] / FILE).astype(int)
    seen = set()
    for p in paths:
        a, b = (int(v) for v in p.stem.split("_")[1:3])
        k = _crs_index(a, b)
        if k in seen:
            continue
        seen.add(k)
        rec = recs[str(p)]
        assert CRS.from_wkt(rec.crs_wkt).name == CRS.from_user_input(CRSS[k]).name, (p.name, rec.crs_wkt[:80])
        las = laspy.read(str(p))
        sel = (ti == a) & (tj == b)  # write_tiles keeps the points' order within a file
        fx, fy, fz = (np.asarray(v, np.float64) for v in (las.x, las.y, las.z))
        dz_file = fz - pts["z"][sel]
        # the reader's operation brings every point back onto the truth, to the 1 mm of the LAS scale
        plan = plan_transform(rec.effective_crs, mosaic_wkt)
        x, y, z = apply_transform(plan, fx, fy, fz)
        err = np.abs(np.c_[x - pts["x"][sel], y - pts["y"][sel], z - pts["z"][sel]]).max(axis=0)
        assert (err <= 1.5e-3).all(), (CRSS[k], err)
        if k == 1:  # SNN76 heights lie about 0.14 m below DHHN92 here; the plan changes heights
            assert plan.vertical and "SNN76" in plan.description
            assert -0.15 < dz_file.mean() < -0.12 and dz_file.std() < 1e-3
        else:
            assert not plan.vertical and np.abs(dz_file).max() < 1e-3
    assert seen == {0, 1, 2}
    vert = [v for v in prepared.report_extras["transforms"].values() if v["vertical"]]
    assert len(vert) == 1 and "SNN76" in vert[0]["description"]


def _grid(g):
    return np.meshgrid(np.asarray(g["x"][:]), np.asarray(g["y"][:]))


def test_dtm_continuous_across_every_join_between_crs(mixed):
    scene, pts, paths, db, res, prepared, results, g = mixed
    assert len(results) == 4
    gx, gy = _grid(g)
    dtm = np.asarray(g["dtm"][:], np.float64)
    truth = scene.terrain(gx, gy)
    assert dtm.shape == (200, 200) and np.isfinite(dtm[2:-2, 2:-2]).all()
    open_ = (scene.building_index(gx, gy) < 0) & ~np.isfinite(scene.canopy(gx, gy))
    x0, y1 = BOUNDS[0], BOUNDS[3]
    col_ti = np.floor((x0 + np.arange(200) + 0.5) / FILE).astype(int)   # file column of each mosaic column
    row_tj = np.floor((y1 - np.arange(200) - 0.5) / FILE).astype(int)   # file row of each mosaic row

    def steps(axis, k):
        """DTM step minus the true step between cells k-1 and k along ``axis`` (1: west→east at column k,
        0: north→south at row k), open cells only, with the (from, to) CRS of the files on either side."""
        if axis == 1:
            j = (dtm[:, k] - dtm[:, k - 1]) - (truth[:, k] - truth[:, k - 1])
            ok = open_[:, k] & open_[:, k - 1]
            frm = _crs_index(col_ti[k - 1], row_tj)
            to = _crs_index(col_ti[k], row_tj)
        else:
            j = (dtm[k, :] - dtm[k - 1, :]) - (truth[k, :] - truth[k - 1, :])
            ok = open_[k, :] & open_[k - 1, :]
            frm = _crs_index(col_ti, row_tj[k - 1])
            to = _crs_index(col_ti, row_tj[k])
        ok[:2] = ok[-2:] = False
        return j[ok], frm[ok], to[ok]

    joins = [steps(1, c) for c in (50, 100, 150)] + [steps(0, r) for r in (50, 100, 150)]
    interior = np.concatenate([steps(1, c)[0] for c in (25, 75, 125, 175)] +
                              [steps(0, r)[0] for r in (25, 75, 125, 175)])
    j_all = np.concatenate([j for j, _, _ in joins])
    frm = np.concatenate([f for _, f, _ in joins])
    to = np.concatenate([t for _, _, t in joins])
    assert (frm != to).all()  # every join is between two CRSs
    figures = {}
    for a in range(3):
        for b in range(3):
            m = (frm == a) & (to == b)
            if a == b:
                continue
            s = j_all[m]
            assert len(s) > 60, (a, b, len(s))
            figures[(CRSS[a], CRSS[b])] = (float(np.mean(s)), float(np.median(np.abs(s))),
                                           float(np.percentile(np.abs(s), 95)))
            # no systematic step between any two CRSs (a skipped 0.14 m datum shift would be one)
            assert abs(np.mean(s)) <= 0.01, (CRSS[a], CRSS[b], figures[(CRSS[a], CRSS[b])])
            assert np.median(np.abs(s)) <= 0.05, (CRSS[a], CRSS[b], figures[(CRSS[a], CRSS[b])])
    # the joins are no rougher than the inside of the files (interpolation noise sets the floor)
    p95_join, p95_in = np.percentile(np.abs(j_all), 95), np.percentile(np.abs(interior), 95)
    assert p95_join <= p95_in + 0.01, (p95_join, p95_in, figures)
    print(f"join steps by CRS pair (mean, median |.|, p95 |.|) m: {figures}; p95 joins {p95_join:.3f} "
          f"vs inside {p95_in:.3f}")


def test_dtm_right_in_every_crs(mixed):
    scene, pts, paths, db, res, prepared, results, g = mixed
    gx, gy = _grid(g)
    dtm = np.asarray(g["dtm"][:], np.float64)
    err = dtm - scene.terrain(gx, gy)
    open_ = (scene.building_index(gx, gy) < 0) & ~np.isfinite(scene.canopy(gx, gy))
    k = _crs_index(np.floor(gx / FILE).astype(int), np.floor(gy / FILE).astype(int))
    inner = np.zeros_like(open_)
    inner[2:-2, 2:-2] = True
    out = {}
    for c in range(3):
        m = open_ & inner & (k == c)
        assert m.sum() > 3000
        out[CRSS[c]] = (float(np.mean(err[m])), float(np.sqrt(np.mean(err[m] ** 2))))
        assert abs(out[CRSS[c]][0]) <= 0.02, out      # no datum bias in any CRS's files
        assert out[CRSS[c]][1] <= 0.10, out           # open-ground RMSE
    print(f"DTM error on open ground by file CRS (mean, RMSE) m: {out}")
