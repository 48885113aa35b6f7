"""A small mosaic with known values for the viewer's tests (tiles, point query, exports).

EPSG:25832, 150 m x 100 m of 1 m cells in 50 m tiles (3 x 2 Zarr chunks), from
(500000, 5700000). The DTM is the plane 100 + 0.05 u + 0.02 v (u, v: metres east and north
of the south-west corner) and has no data east of u = 120; the DSM adds a 12 m block
(u 20..40, v 60..80); the CHM is their difference. The morphology grid has 25 m cells
(6 x 4) and four wind directions: lambda_p = (row + col) / 10, lambda_f[d] = lambda_p · (d + 1) / 10.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

X0, Y0 = 500000.0, 5700000.0
W, H = 150.0, 100.0
CELL, TILE, MCELL = 1.0, 50.0, 25.0
CRS = "EPSG:25832"
NODATA_EAST = 120.0


def truth():
    ny, nx = int(H / CELL), int(W / CELL)
    u = (np.arange(nx) + 0.5) * CELL
    v = H - (np.arange(ny) + 0.5) * CELL
    U, V = np.meshgrid(u, v)
    dtm = (100.0 + 0.05 * U + 0.02 * V).astype(np.float32)
    dtm[U >= NODATA_EAST] = np.nan
    block = (U >= 20) & (U < 40) & (V >= 60) & (V < 80)
    dsm = np.where(block, dtm + 12.0, dtm).astype(np.float32)
    chm = (dsm - dtm).astype(np.float32)
    filled = np.where(np.isnan(dtm), 255, (U > 100).astype(np.uint8)).astype(np.uint8)
    my, mx = int(H / MCELL), int(W / MCELL)
    r, c = np.meshgrid(np.arange(my), np.arange(mx), indexing="ij")
    lp = ((r + c) / 10.0).astype(np.float32)
    dirs = np.array([0.0, 90.0, 180.0, 270.0])
    lf = np.stack([lp * (d + 1) / 10.0 for d in range(len(dirs))]).astype(np.float32)
    return {"dsm": dsm, "dtm": dtm, "chm": chm, "dtm_filled": filled, "lambda_p": lp, "lambda_f": lf,
            "lambda_f_mean": lf.mean(axis=0), "directions": dirs}


def make_mosaic(path, *, dtm_offset: float = 0.0, overviews: bool = True) -> dict:
    """Write the mosaic at ``path`` (a new mosaic, tile by tile, then its overviews); returns its truth."""
    from pointmill.catalog.grid import MosaicLayout, TileGrid
    from pointmill.workers.morphology import MorphologyParams
    from pointmill.workers.morphology_stage import morphology_arrays
    from pointmill.workers.overviews import update_overviews
    from pointmill.workers.writer import MosaicWriter, create_mosaic, mosaic_arrays

    layout = MosaicLayout.covering(TileGrid(TILE, CELL), (X0, Y0, X0 + W, Y0 + H))
    params = MorphologyParams(cell=MCELL, directions=4)
    extra, grid, attrs = morphology_arrays(layout, params)
    arrays = mosaic_arrays(layout, ["dsm", "dtm", "chm"], extra)
    mid = create_mosaic(path, layout, CRS, arrays, grids=[grid], attrs=attrs, overwrite=True)
    t = truth()
    if dtm_offset:
        t["dtm"] = t["dtm"] + np.float32(dtm_offset)
        t["dsm"] = t["dsm"] + np.float32(dtm_offset)
    w = MosaicWriter(path, layout, mid)
    n, m = int(TILE / CELL), int(TILE / MCELL)
    for ti, tj in layout.tiles():
        r, c = (layout.tj1 - tj), (ti - layout.ti0)
        tile = {k: t[k][r * n:(r + 1) * n, c * n:(c + 1) * n] for k in ("dsm", "dtm", "chm", "dtm_filled")}
        tile.update({k: t[k][..., r * m:(r + 1) * m, c * m:(c + 1) * m]
                     for k in ("lambda_p", "lambda_f", "lambda_f_mean")})
        w.write_tile(ti, tj, tile)
    if overviews:
        update_overviews(str(path))
    return t


def cell_centre(row: int, col: int, res: float = CELL) -> tuple[float, float]:
    return X0 + (col + 0.5) * res, Y0 + H - (row + 0.5) * res


def finished_job(store, output: Path, **spec):
    """A job record in ``store`` that succeeded writing ``output``."""
    from pointmill.service.machine import JobState

    job = store.create_job({"output": str(output), "crs": CRS, "products": ["dsm", "dtm", "chm", "morphology"],
                            "cell": CELL, "tile": TILE, **spec}, output=str(output), name="viewer-test")
    store.claim(job.id)
    store.set_state(job.id, JobState.SUCCEEDED, report={"state": "succeeded"})
    return store.get_job(job.id)


def touch_metadata(path, ahead_ns: int = 10**9) -> None:
    """Move the mosaic's metadata mtime forward, as a rewrite by another process would."""
    import os

    for name in ("zarr.json", ".zmetadata"):
        f = Path(path) / name
        if f.exists():
            t = f.stat().st_mtime_ns + ahead_ns
            os.utime(f, ns=(t, t))
