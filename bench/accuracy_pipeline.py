"""Accuracy figures of the DSM/DTM/CHM pipeline, as asserted in tests/test_pipeline.py and
tests/test_realdata_ign.py, printed instead of asserted.

    python bench/accuracy_pipeline.py

Synthetic city (seed 7, 300 m × 300 m, 10 pts/m², buildings up to 60 m across): seam
difference 1 vs 9 chunks, DTM RMSE (open ground, all cells), CHM median errors over
building footprints and at tree tops. IGN LiDAR HD tiles (when ../shared/data exists):
median and 95th percentile of |z − DTM| at the vendor's ground points.
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pointmill.catalog.db import Catalog  # noqa: E402
from pointmill.catalog.scan import scan  # noqa: E402
from pointmill.service.job import run_serial  # noqa: E402
from pointmill.service.spec import JobSpec  # noqa: E402
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles  # noqa: E402

BOUNDS = (499800.0, 5699700.0, 500100.0, 5700000.0)


def run(root, db, tile, name, **kw):
    spec = JobSpec.parse({"catalog": str(db), "output": str(root / name), "crs": "EPSG:25832",
                          "area": list(BOUNDS), "tile": tile, "cell": 1.0, **kw})
    t0 = time.perf_counter()
    res = run_serial(spec)
    return zarr.open_group(spec.output, mode="r"), len(res), time.perf_counter() - t0


def main() -> int:
    root = Path(tempfile.mkdtemp(prefix="pointmill-acc-"))
    scene = make_scene(seed=7, bounds=BOUNDS, kind="urban")
    pts = sample_points(scene, density=10.0, seed=7)
    write_tiles(scene, pts, root / "tiles", tile=100.0)
    db = root / "c.sqlite"
    with Catalog(db) as cat:
        scan(cat, [root / "tiles"])
    g1, n1, t1 = run(root, db, 300.0, "one.zarr")
    g9, n9, t9 = run(root, db, 100.0, "nine.zarr")
    print(f"synthetic city: {len(pts['x']):,} points; 1 chunk {t1:.1f} s, {n9} chunks {t9:.1f} s")
    for name in ("dsm", "dtm", "chm"):
        a, b = np.asarray(g1[name][:]), np.asarray(g9[name][:])
        print(f"  seam: max |{name}(1 chunk) - {name}({n9} chunks)| = {np.nanmax(np.abs(a - b)):.2e} m, "
              f"NaN cells equal: {np.array_equal(np.isnan(a), np.isnan(b))}")
    for label, kw in (("defaults (SMRF window 18 m)", {}), ("preset urban", {"ground": {"preset": "urban"}})):
        g, _, _ = run(root, db, 300.0, f"acc{len(kw)}.zarr", **kw)
        gx, gy = np.meshgrid(np.asarray(g["x"][:]), np.asarray(g["y"][:]))
        dtm = np.asarray(g["dtm"][:], np.float64)
        err = dtm - scene.terrain(gx, gy)
        covered = (scene.building_index(gx, gy) >= 0) | np.isfinite(scene.canopy(gx, gy))
        chm = np.asarray(g["chm"][:], np.float64)
        bidx = scene.building_index(gx, gy)
        inner = ndimage.binary_erosion(bidx >= 0) & (bidx >= 0)
        b_err = np.abs(chm - (scene.roof(gx, gy) - scene.terrain(gx, gy)))[inner]
        tx, ty, tz = scene.tree_tops()
        col = np.floor(tx - (gx[0, 0] - 0.5)).astype(int)
        row = np.floor((gy[0, 0] + 0.5) - ty).astype(int)
        ok = (col >= 1) & (col < 299) & (row >= 1) & (row < 299) & (scene.building_index(tx, ty) < 0)
        lm = ndimage.maximum_filter(np.nan_to_num(chm, nan=-1), size=3)
        t_err = np.abs(lm[row[ok], col[ok]] - (tz - scene.terrain(tx, ty))[ok])
        print(f"  {label}: DTM RMSE open {np.sqrt(np.nanmean(err[~covered] ** 2)):.3f} m, "
              f"all {np.sqrt(np.nanmean(err ** 2)):.3f} m; CHM median |err| buildings {np.median(b_err):.3f} m, "
              f"tree tops {np.median(t_err):.3f} m ({ok.sum()} trees)")

    data = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ign"
    ign = sorted(data.glob("test_data_770*_LA93_IGN69.laz"))
    if len(ign) == 6:
        import laspy

        with Catalog(root / "ign.sqlite") as cat:
            scan(cat, ign)
        spec = JobSpec.parse({"catalog": str(root / "ign.sqlite"), "output": str(root / "ign.zarr"),
                              "crs": "EPSG:2154", "tile": 50.0, "cell": 0.5})
        run_serial(spec)
        g = zarr.open_group(spec.output, mode="r")
        xs, ys = np.asarray(g["x"][:]), np.asarray(g["y"][:])
        dtm = np.asarray(g["dtm"][:], np.float64)
        errs = []
        for f in ign:
            las = laspy.read(str(f))
            m = np.asarray(las.classification) == 2
            x, y, z = np.asarray(las.x)[m], np.asarray(las.y)[m], np.asarray(las.z)[m]
            errs.append(z - ndimage.map_coordinates(dtm, [(ys[0] - y) / 0.5, (x - xs[0]) / 0.5], order=1,
                                                    mode="nearest"))
        e = np.abs(np.concatenate(errs))
        print(f"IGN 6 tiles, 0.5 m: |z - DTM| at {len(e):,} vendor ground points: median {np.median(e):.4f} m, "
              f"95th percentile {np.percentile(e, 95):.4f} m (PDAL smrf + TIN: 0.018 / 0.088)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
