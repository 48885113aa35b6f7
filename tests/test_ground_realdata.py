"""Ground filters on the shared real samples (skipped when ../shared/data is absent).

ISPRS filter-test samples (hand-labelled), IGN urban tiles (vendor classes) and forest
tiles (vendor ground is a subset of the truth, so the DTM is scored instead of kappa).
"""
from __future__ import annotations

import numpy as np
import pytest

from .conftest import SHARED_DATA as DATA
pytestmark = [pytest.mark.realdata,
              pytest.mark.skipif(not (DATA / "isprs").is_dir(), reason="../shared/data is absent")]

# Zhang et al. 2016 (CSF) total errors, and PDAL filters.smrf with defaults (per cent)
CSF_PAPER = {"samp12": 2.97, "samp31": 1.61, "samp52": 3.93}
PDAL_SMRF = {"samp12": 3.15, "samp31": 3.39, "samp52": 4.45}


def _run(path, method, preset=None):
    from pointmill.workers.ground import resolve
    from pointmill.workers.lasfile import evaluate_file
    from pointmill.workers.noise import NoiseParams

    return evaluate_file(path, method, resolve(method, preset), noise_params=NoiseParams())


@pytest.fixture(scope="module")
def isprs():
    out = {}
    for s in CSF_PAPER:
        f = DATA / "isprs" / f"{s}-utm.laz"
        out[s] = {m: _run(f, m) for m in ("smrf", "pmf", "csf", "ptin")}
    return out


@pytest.mark.parametrize("s", [
    "samp12",
    pytest.param("samp31", marks=pytest.mark.xfail(strict=True, reason=(
        "issue #10: openings and the cloth that ignore the grid's extent cost sample 31 about 0.8 point "
        "(best default: CSF 2.28 %, was 1.51 %; the paper: 1.61 %)"))),
    "samp52",
])
def test_isprs_best_default_beats_csf_paper(isprs, s):
    target = CSF_PAPER[s]
    best = min(isprs[s].values(), key=lambda r: r["total"])
    assert best["total"] < target, (s, {m: round(r["total"], 2) for m, r in isprs[s].items()})


def test_isprs_smrf_defaults_beat_pdal_smrf(isprs):
    for s, pdal in PDAL_SMRF.items():
        assert isprs[s]["smrf"]["total"] < pdal, (s, isprs[s]["smrf"])


def _ign():
    return sorted((DATA / "ign").glob("test_data_770*_LA93_IGN69.laz"))


def test_ign_urban_kappa():
    files = _ign()
    assert len(files) == 6
    default = np.mean([_run(f, "smrf")["kappa"] for f in files])
    urban = np.mean([_run(f, "smrf", "urban")["kappa"] for f in files])
    assert default >= 0.93  # PDAL's SMRF with defaults: 0.94
    assert urban >= 0.95


@pytest.mark.parametrize("name", ["lidr/Topography.laz", "lasr/bcts_1.laz"])
def test_forest_dtm_against_vendor_ground(name):
    import laspy

    from pointmill.workers import raster
    from pointmill.workers.ground import classify_ground, resolve
    from pointmill.workers.lasfile import read_metric
    from pointmill.workers.noise import classify_noise

    las = laspy.read(str(DATA / name))
    x, y, z, _ = read_metric(las)
    cls = np.asarray(las.classification)
    keep = ~np.isin(cls, (7, 18))
    x, y, z, cls = x[keep], y[keep], z[keep], cls[keep]
    rn = np.asarray(las.return_number)[keep]
    nr = np.asarray(las.number_of_returns)[keep]
    noise = classify_noise(x, y, z)
    g = np.zeros(len(x), bool)
    k = ~noise
    g[k] = classify_ground(x[k], y[k], z[k], "smrf", resolve("smrf"), return_number=rn[k], number_of_returns=nr[k])
    x0, y0 = np.floor(x.min()), np.floor(y.min())
    win = raster.RasterWindow(tile=float(np.ceil(max(x.max() - x0, y.max() - y0) + 1)), cell=0.5, buffer=0.0)
    lx, ly = x - x0, y - y0
    dtm = raster.dtm(win, lx[g], ly[g], z[g]).z
    ref = cls == 2
    err = np.abs(z[ref] - raster.sample_bilinear(win, dtm, lx[ref], ly[ref]))
    assert np.median(err) <= 0.15
    assert np.percentile(err, 95) <= 0.5
