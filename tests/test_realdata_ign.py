"""The six contiguous IGN LiDAR HD urban tiles as one job (skipped without ../shared/data)."""
from __future__ import annotations

import numpy as np
import pytest
import zarr
from scipy import ndimage

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.service.job import run_serial
from pointmill.service.spec import JobSpec

from .conftest import SHARED_DATA

IGN = sorted((SHARED_DATA / "ign").glob("test_data_770*_LA93_IGN69.laz")) if SHARED_DATA.exists() else []
pytestmark = [pytest.mark.realdata,
              pytest.mark.skipif(len(IGN) != 6, reason="IGN sample tiles (../shared/data/ign) not available")]


@pytest.fixture(scope="module")
def ign_mosaic(tmp_path_factory):
    root = tmp_path_factory.mktemp("ign")
    with Catalog(root / "c.sqlite") as cat:
        res = scan(cat, IGN)
    assert not res.quarantined and len(res.added) == 6
    spec = JobSpec.parse({"catalog": str(root / "c.sqlite"), "output": str(root / "ign.zarr"), "crs": "EPSG:2154",
                          "tile": 50.0, "cell": 0.5})
    results = run_serial(spec)
    # the tiles end exactly at 770650 and 6277600, and points lie on those lines: the data's
    # closed extent adds a row and a column of tiles that hold them
    assert len(results) == 12 and sum(r.status == "done" for r in results) >= 6 + 5
    return zarr.open_group(spec.output, mode="r")


def test_dtm_agrees_with_vendor_ground(ign_mosaic):
    import laspy

    g = ign_mosaic
    xs, ys = np.asarray(g["x"][:]), np.asarray(g["y"][:])
    dtm = np.asarray(g["dtm"][:], np.float64)
    errs = []
    for f in IGN:
        las = laspy.read(str(f))
        m = np.asarray(las.classification) == 2
        x, y, z = np.asarray(las.x)[m], np.asarray(las.y)[m], np.asarray(las.z)[m]
        # linear interpolation of the DTM (values at cell centres) at each vendor ground point
        d = ndimage.map_coordinates(dtm, [(ys[0] - y) / 0.5, (x - xs[0]) / 0.5], order=1, mode="nearest")
        errs.append(z - d)
    e = np.abs(np.concatenate(errs))
    assert len(e) > 150_000
    assert np.median(e) <= 0.02, np.median(e)         # PDAL smrf + TIN: 0.018 m
    assert np.percentile(e, 95) <= 0.09, np.percentile(e, 95)  # PDAL: 0.088 m


def test_no_gaps_at_tile_joins(ign_mosaic):
    import laspy

    g = ign_mosaic
    xs, ys = np.asarray(g["x"][:]), np.asarray(g["y"][:])
    dtm = np.asarray(g["dtm"][:])
    dsm = np.asarray(g["dsm"][:])
    assert dtm.shape == (300, 400)  # 200 × 300 cells of data, and the tiles of its north and east edges
    assert np.isfinite(dtm[100:, :300]).all()
    # cells that hold at least one input point (noise classes aside)
    has = np.zeros(dsm.shape, bool)
    for f in IGN:
        las = laspy.read(str(f))
        keep = ~np.isin(np.asarray(las.classification), (7, 18))
        c = np.floor((np.asarray(las.x)[keep] - (xs[0] - 0.25)) / 0.5).astype(int)
        r = np.ceil(((ys[0] + 0.25) - np.asarray(las.y)[keep]) / 0.5).astype(int) - 1  # cells are [y0, y1)
        ok = (r >= 0) & (r < 300) & (c >= 0) & (c < 400)
        has[r[ok], c[ok]] = True
    assert has[100:, :300].mean() > 0.8
    # the points on the data's east and north edges (x = 770650, y = 6277600) are in the mosaic
    assert has[:, 300].sum() > 10 and has[99, :].sum() > 10
    # a cell whose only points the noise stage flagged stays empty: rare, and no likelier at joins
    missing = ~np.isfinite(dsm) & has
    assert missing.mean() < 0.001, missing.sum()
    # the cells along the tile joins (every 100 cells = 50 m) in particular, and no step there
    joins = np.zeros(dsm.shape, bool)
    joins[:, [99, 100, 199, 200]] = True
    joins[[199, 200], :] = True
    assert (joins & has).sum() > 800
    assert missing[joins].sum() <= max(1, 3 * missing.mean() * joins.sum()), missing[joins].sum()
    for j in (100, 200):
        step = np.abs(dtm[100:, j] - dtm[100:, j - 1])  # the rows of the data
        inner = np.abs(dtm[100:, j - 3] - dtm[100:, j - 4])
        assert np.median(step) <= np.median(inner) + 0.02
