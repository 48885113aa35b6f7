"""Transformation planning: no-op, accuracy, ballpark refusal, Helmert worked examples, real geoid grids."""
import os
import pickle
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyproj
import pytest

from pointmill.catalog.errors import CRSError, OptionError
from pointmill.catalog.transform import apply_transform, plan_transform, transform_bounds

PROJ_DATA_DEB = Path("/usr/share/proj")  # Debian's proj-data package
EGM96_GTX = PROJ_DATA_DEB / "egm96_15.gtx"


@pytest.fixture(autouse=True)
def _no_network():
    pyproj.network.set_network_enabled(False)


def test_same_crs_is_noop_and_leaves_arrays_alone():
    plan = plan_transform("EPSG:25832", pyproj.CRS.from_epsg(25832).to_wkt())
    assert plan.noop and plan.pipeline is None and not plan.vertical
    x = np.array([500000.0]); y = np.array([5e6]); z = np.array([10.0])
    ox, oy, oz = apply_transform(plan, x, y, z)
    assert ox is x and oy is y and oz is z and x[0] == 500000.0


def test_utm32_to_utm33_exact_and_rebuilt_from_pipeline():
    plan = plan_transform("EPSG:32632", "EPSG:32633", cell=0.5)
    assert not plan.noop and plan.accuracy == 0.0 and not plan.vertical and plan.warnings == ()
    plan2 = pickle.loads(pickle.dumps(plan))
    rng = np.random.default_rng(1)
    x = rng.uniform(600000, 800000, 1000); y = rng.uniform(5.2e6, 5.8e6, 1000); z = rng.uniform(0, 500, 1000)
    ref = pyproj.Transformer.from_crs(32632, 32633, always_xy=True).transform(x, y, z)
    xi, yi, zi = x.copy(), y.copy(), z.copy()
    ox, oy, oz = apply_transform(plan2, xi, yi, zi)
    assert ox is xi  # in place
    np.testing.assert_allclose(ox, ref[0], atol=1e-6)
    np.testing.assert_allclose(oy, ref[1], atol=1e-6)
    np.testing.assert_array_equal(oz, z)


def test_nad83_to_wgs84_null_transformation_warns_against_cell():
    plan = plan_transform("EPSG:26910", "EPSG:32610", cell=1.0)
    assert plan.accuracy == 4.0
    assert any("worse than the 1 m cell size" in w for w in plan.warnings)
    assert any("more accurate operation" in w and "us_noaa" in w for w in plan.warnings)
    coarse = plan_transform("EPSG:26910", "EPSG:32610", cell=5.0)
    assert not any("worse than" in w for w in coarse.warnings)
    assert coarse.summary()["accuracy_m"] == 4.0


def test_ballpark_vertical_is_refused_and_grid_named(tmp_path):
    # EGM2008 geoid grid is not in the wheel nor in Debian's proj-data: PROJ would silently use a ballpark
    with pytest.raises(CRSError) as err:
        plan_transform("EPSG:4979", "EPSG:4326+3855", grid_dir=tmp_path)
    msg = str(err.value)
    assert "us_nga_egm08_25.tif" in msg and "ballpark" in msg and str(tmp_path) in msg


@pytest.mark.cluster
def test_egm96_refused_without_grid_in_clean_process():
    # a fresh process without /usr/share/proj: EGM96 is missing too, and must be named
    code = textwrap.dedent("""
        import pyproj
        pyproj.network.set_network_enabled(False)
        from pointmill.catalog.transform import plan_transform
        from pointmill.catalog.errors import CRSError
        try:
            plan_transform("EPSG:4979", "EPSG:4326+5773")
        except CRSError as e:
            print("REFUSED", e)
        else:
            print("ACCEPTED")
    """)
    env = {k: v for k, v in os.environ.items() if k not in ("PROJ_DATA", "PROJ_LIB", "PROJ_NETWORK")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60).stdout
    assert out.startswith("REFUSED") and "egm96_15" in out and "PROJ_DATA" in out


def test_vertical_shift_without_grid_dhhn2016_to_dhhn92():
    # a vertical transformation between height systems that PROJ does with an offset, no grid needed
    plan = plan_transform("EPSG:25832+7837", "EPSG:25832+5783")
    assert plan.vertical and plan.accuracy is not None and plan.accuracy <= 0.5
    x, y, z = np.array([560000.0]), np.array([5650000.0]), np.array([100.0])
    apply_transform(plan, x, y, z)
    assert abs(x[0] - 560000.0) < 1e-6 and 0.0 < abs(z[0] - 100.0) < 0.1


def test_heights_in_us_feet_are_converted_to_metres():
    plan = plan_transform("EPSG:2991+6360", "EPSG:2991")
    assert plan.vertical and any("US survey foot to metre" in w for w in plan.warnings)
    x, y, z = np.array([637000.0]), np.array([850000.0]), np.array([1000.0])
    apply_transform(plan, x, y, z)
    assert x[0] == pytest.approx(637000.0, abs=1e-6)
    assert z[0] == pytest.approx(1000.0 * 1200.0 / 3937.0, abs=1e-9)
    # same vertical datum, different units: PROJ's own unit conversion
    plan2 = plan_transform("EPSG:2991+6360", "EPSG:2991+5703")
    z2 = np.array([1000.0])
    apply_transform(plan2, np.array([637000.0]), np.array([850000.0]), z2)
    assert z2[0] == pytest.approx(304.8006096, abs=1e-6)


# EPSG Guidance Note 7-2, methods 1033 (position vector) and 1032 (coordinate frame):
# WGS 72 -> WGS 84, tZ = +4.5 m, rZ = +0.554" (PV) / -0.554" (CF), dS = +0.219 ppm
GN72_SRC = (3657660.66, 255768.55, 5201382.11)
GN72_DST = (3657660.78, 255778.43, 5201387.75)


@pytest.mark.parametrize("convention,rz", [("position_vector", 0.554), ("coordinate_frame", -0.554)])
def test_helmert_epsg_guidance_note_7_2_geocentric(convention, rz):
    helmert = dict(tx=0, ty=0, tz=4.5, rx=0, ry=0, rz=rz, s=0.219, convention=convention)
    plan = plan_transform("EPSG:4984", "EPSG:4978", helmert=helmert)  # WGS 72 / WGS 84 geocentric
    plan = pickle.loads(pickle.dumps(plan))
    x, y, z = (np.array([v]) for v in GN72_SRC)
    apply_transform(plan, x, y, z)
    np.testing.assert_allclose([x[0], y[0], z[0]], GN72_DST, atol=0.01)


def test_helmert_guidance_note_geographic_and_wrong_convention_differs():
    # same example through geographic coordinates: 55N 4E h=0 on WGS 72 -> 55 00 00.090 N, 4 00 00.554 E
    good = plan_transform("EPSG:4322", "EPSG:4979", helmert=dict(tz=4.5, rz=0.554, s=0.219,
                                                                convention="position_vector"))
    x, y, z = np.array([4.0]), np.array([55.0]), np.array([0.0])
    apply_transform(good, x, y, z)
    assert (x[0] - 4.0) * 3600 == pytest.approx(0.554, abs=0.001)
    assert (y[0] - 55.0) * 3600 == pytest.approx(0.090, abs=0.001)
    wrong = plan_transform("EPSG:4322", "EPSG:4979", helmert=dict(tz=4.5, rz=0.554, s=0.219,
                                                                 convention="coordinate_frame"))
    x2, y2, z2 = np.array([4.0]), np.array([55.0]), np.array([0.0])
    apply_transform(wrong, x2, y2, z2)
    assert (x2[0] - 4.0) * 3600 == pytest.approx(-0.554, abs=0.001)


def test_helmert_options_are_validated():
    with pytest.raises(OptionError) as e:
        plan_transform("EPSG:4984", "EPSG:4978", helmert=dict(tz=4.5))
    assert e.value.field == "helmert.convention"
    with pytest.raises(OptionError) as e:
        plan_transform("EPSG:4984", "EPSG:4978", helmert=dict(tz=4.5, dz=1, convention="position_vector"))
    assert e.value.field == "helmert.dz"
    with pytest.raises(OptionError) as e:
        plan_transform("EPSG:4984", "EPSG:4978", helmert=dict(tz="a lot", convention="position_vector"))
    assert e.value.field == "helmert.tz"


# NGA's EGM96 sample geoid heights (readme.txt / OUTINTPT.DAT of the EGM96 15' grid)
EGM96_SAMPLES = [(38.6281550, 269.7791550, -31.628), (-14.6212170, 305.0211140, -2.969),
                 (46.8743190, 102.4487290, -43.575), (-23.6174460, 133.8747120, 15.871),
                 (-0.4667440, 0.0023000, 17.329)]


@pytest.mark.skipif(not EGM96_GTX.exists(), reason="EGM96 grid absent: apt-get install -y proj-data "
                                                   "(installs /usr/share/proj/egm96_15.gtx)")
def test_egm96_vertical_shift_with_real_grid(tmp_path):
    grid_dir = tmp_path / "grids"
    grid_dir.mkdir()
    shutil.copy(EGM96_GTX, grid_dir / EGM96_GTX.name)
    plan = plan_transform("EPSG:4979", "EPSG:4326+5773", grid_dir=grid_dir)
    assert plan.vertical and plan.accuracy == 1.0 and "EGM96" in plan.description
    lat = np.array([s[0] for s in EGM96_SAMPLES]); lon = np.array([(s[1] + 180) % 360 - 180 for s in EGM96_SAMPLES])
    n_ref = np.array([s[2] for s in EGM96_SAMPLES])
    h = np.full(len(lat), 100.0)
    apply_transform(pickle.loads(pickle.dumps(plan)), lon, lat, h)
    # orthometric height H = h - N. PROJ interpolates the 15' grid bilinearly while NGA's reference values
    # are interpolated bicubically (up to 5.6 cm apart here); a skipped shift would be off by 3-44 m.
    np.testing.assert_allclose(100.0 - h, n_ref, atol=0.08)


def test_transform_bounds_densified():
    # a 2 x 2 degree box around the central meridian: in UTM its southern edge sags in the middle,
    # so the corners alone overestimate ymin
    b = transform_bounds("EPSG:4326", "EPSG:32632", (8.0, 50.0, 10.0, 52.0), densify=21)
    t = pyproj.Transformer.from_crs(4326, 32632, always_xy=True)
    lon = np.linspace(8, 10, 201)
    _, ytop = t.transform(lon, np.full_like(lon, 52.0))
    _, ybot = t.transform(lon, np.full_like(lon, 50.0))
    _, ycorner = t.transform([8.0, 10.0], [50.0, 50.0])
    assert b[1] == pytest.approx(ybot.min(), abs=1.0) and ybot.min() < min(ycorner) - 100
    assert b[3] == pytest.approx(ytop.max(), abs=1.0)
    assert transform_bounds("EPSG:25832+7837", "EPSG:25832", (1, 2, 0, 3, 4, 9)) == (1, 2, 3, 4)


def test_points_outside_grid_coverage_raise():
    plan = plan_transform("EPSG:25832+7837", "EPSG:25832+5783")
    # DHHN offsets are defined only for Germany; PROJ still evaluates the polynomial, so use a UTM
    # point far outside the projection domain instead
    with pytest.raises(CRSError, match="could not be transformed"):
        apply_transform(plan, np.array([1e12]), np.array([1e12]), np.array([0.0]))
