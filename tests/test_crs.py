"""CRS from LAS headers: every CRS case among the real sample files, plus synthetic headers."""
from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest

from pointmill.catalog.crs import FileCRS, check_plausible, crs_from_header, file_crs_from_user
from pointmill.catalog.errors import CRSError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _header(name):
    path = DATA / name
    if not path.exists():
        pytest.skip(f"sample data {path} not present")
    with laspy.open(path) as r:
        return r.header


# (file, source, label, horizontal unit, vertical unit or None, problem substring or None)
REAL_CASES = [
    # feet / US survey feet
    ("pdal/4_6_crop.las", "geotiff-vlr", "EPSG:2903+6360", "US survey foot", "US survey foot", None),
    ("pdal/autzen_trim.laz", "wkt-vlr", "NAD_1983_HARN_Lambert_Conformal_Conic", "foot", None, None),
    ("pdal/test1_4.las", "wkt-vlr", "EPSG:2903", "US survey foot", None, None),
    ("laspy/1_4_w_evlr.las", "wkt-vlr", "EPSG:2903", "US survey foot", None, None),
    # compound CRSs
    ("pdal/1.2-with-color.copc.laz", "wkt-vlr", "EPSG:2991+6360", "metre", "US survey foot", None),
    ("misc/autzen_test.copc.laz", "wkt-vlr", "EPSG:2992+6360", "foot", "US survey foot", None),
    ("misc/certainty3d-color-utm-feet-navd88.las", "geotiff-vlr", "EPSG:8718", "US survey foot", "US survey foot", None),
    ("lasr/bcts_1.laz", "geotiff-vlr", "EPSG:3005+5713", "metre", "metre", None),
    # both WKT and GeoTIFF
    ("laspy/file_with_both_wkt_and_geotiff_vlrs.las", "wkt-vlr", "EPSG:6880", "US survey foot", None, None),
    ("pdal/hexbin-crop.las", "wkt-vlr", "EPSG:32642", "metre", None, None),
    # plain
    ("ign/test_data_77050_627755_LA93_IGN69.laz", "wkt-vlr", "EPSG:2154", "metre", None, None),
    ("isprs/samp12-utm.laz", "geotiff-vlr", "EPSG:32632", "metre", "metre", None),
    ("pdal/autzen-dd.las", "geotiff-vlr", "EPSG:4326", "degree", None, None),
    ("laspy/fullwave.laz", "wkt-vlr", "EPSG:32723", "metre", None, None),
    # wrong tag: COPC tagged geocentric EPSG:4978 holding UTM 12N metres
    ("pdal/lone-star.copc.laz", "wkt-vlr", "EPSG:4978", "metre", None, "geocentric"),
    # empty WKT
    ("pdal/warsaw_small.las", "none", "none", None, None, "WKT VLR is empty"),
    # missing
    ("pdal/sample_c.las", "none", "none", None, None, "no CRS"),
    ("pdal/simple.laz", "none", "none", None, None, "no CRS"),
    ("ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz", "none", "none", None, None, "no CRS"),
    ("ign/test_noepsg_043500_629205_IGN69.laz", "none", "none", None, None, "no EPSG CRS code"),
]


@pytest.mark.realdata
@pytest.mark.parametrize("name,source,label,hunit,vunit,problem", REAL_CASES, ids=[c[0] for c in REAL_CASES])
def test_real_file_crs(name, source, label, hunit, vunit, problem):
    fc = crs_from_header(_header(name))
    assert fc.source == source
    assert fc.label == label
    assert fc.horizontal_unit == hunit
    if vunit is not None:
        assert fc.vertical_unit == vunit
    if problem is None:
        assert fc.problem is None, fc.problem
        assert fc.usable
        crs = pyproj.CRS.from_wkt(fc.wkt)  # valid WKT2
        assert crs.is_compound == ("+" in label or label == "EPSG:8718")
    else:
        assert fc.problem is not None and problem in fc.problem
        assert not fc.usable


@pytest.mark.realdata
def test_lone_star_problem_says_projected_and_assign_fixes_it():
    h = _header("pdal/lone-star.copc.laz")
    fc = crs_from_header(h)
    assert "look like projected" in fc.problem
    fixed = crs_from_header(h, assume="EPSG:32612")
    assert fixed.source == "assumed" and fixed.problem is None and fixed.epsg == 32612
    assert any("EPSG:4978" in w for w in fixed.warnings)
    bounds = (*h.mins, *h.maxs)
    assigned = file_crs_from_user("EPSG:32612", bounds)
    assert assigned.source == "assigned" and assigned.usable


@pytest.mark.realdata
def test_warsaw_empty_wkt_assumed_2180():
    h = _header("pdal/warsaw_small.las")
    fc = crs_from_header(h, assume="EPSG:2180")
    assert fc.source == "assumed" and fc.epsg == 2180 and fc.problem is None
    assert "empty" in fc.warnings[0]
    # a CRS that does not fit the coordinates is not accepted even when assumed
    bad = crs_from_header(h, assume="EPSG:4326")
    assert bad.problem is not None and "geographic" in bad.problem


@pytest.mark.realdata
def test_geotiff_wkt_disagreement_is_reported():
    fc = crs_from_header(_header("laspy/file_with_both_wkt_and_geotiff_vlrs.las"))
    assert any("disagree" in w and "32104" in w for w in fc.warnings)


# ---------------------------------------------------------------- synthetic headers

def _synthetic(crs, mins, maxs, version="1.4", point_format=6):
    h = laspy.LasHeader(point_format=point_format, version=version)
    if crs is not None:
        h.add_crs(pyproj.CRS.from_user_input(crs))
    h.offsets = np.array(mins, dtype=float)
    h.scales = np.array([0.01, 0.01, 0.01])
    h.mins = np.array(mins, dtype=float)
    h.maxs = np.array(maxs, dtype=float)
    return h


def test_synthetic_wkt_crs_round_trip():
    fc = crs_from_header(_synthetic("EPSG:25832", (500000, 5500000, 100), (501000, 5501000, 200)))
    assert (fc.source, fc.epsg, fc.problem, fc.horizontal_unit) == ("wkt-vlr", 25832, None, "metre")


def test_synthetic_compound_wkt():
    fc = crs_from_header(_synthetic("EPSG:25832+7837", (500000, 5500000, 100), (501000, 5501000, 200)))
    crs = pyproj.CRS.from_wkt(fc.wkt)
    assert crs.is_compound and [s.to_epsg() for s in crs.sub_crs_list] == [25832, 7837]
    assert fc.vertical_unit == "metre"


def test_synthetic_geotiff_crs_for_las12():
    fc = crs_from_header(_synthetic("EPSG:32633", (400000, 6000000, 0), (401000, 6001000, 50),
                                    version="1.2", point_format=1))
    assert fc.source == "geotiff-vlr" and fc.epsg == 32633 and fc.problem is None


def test_geographic_tag_on_metres_is_rejected():
    fc = crs_from_header(_synthetic("EPSG:4326", (500000, 5500000, 100), (501000, 5501000, 200)))
    assert fc.problem is not None and "±180" in fc.problem


def test_projected_tag_far_from_area_of_use_is_rejected():
    # Lambert-93 (France) tag on UTM 32N coordinates (Germany): maps south of the Mediterranean
    p = check_plausible(pyproj.CRS.from_epsg(2154), (500000, 5000000, 600000, 5100000))
    assert p is not None and "area of use" in p
    # and the right tag passes
    assert check_plausible(pyproj.CRS.from_epsg(32632), (500000, 5000000, 600000, 5100000)) is None


def test_projected_tag_on_degrees_is_rejected():
    p = check_plausible(pyproj.CRS.from_epsg(32632), (9.1, 48.2, 9.3, 48.4))
    assert p is not None and "degrees" in p


def test_geocentric_tag_accepts_real_ecef():
    # a point at 48N 9E, 300 m, in ECEF
    t = pyproj.Transformer.from_crs(4979, 4978, always_xy=True)
    x, y, z = t.transform(9.0, 48.0, 300.0)
    assert check_plausible(pyproj.CRS.from_epsg(4978), (x - 50, y - 50, z - 50, x + 50, y + 50, z + 50)) is None


def test_utm_slightly_outside_its_zone_is_accepted():
    # Eastern Germany in UTM 32N (15 deg E, 3 deg beyond the zone edge) is common practice
    t = pyproj.Transformer.from_crs(4326, 32632, always_xy=True)
    x, y = t.transform(14.9, 51.0)
    assert check_plausible(pyproj.CRS.from_epsg(32632), (x, y, x + 1000, y + 1000)) is None


def test_missing_crs_and_assume():
    h = _synthetic(None, (500000, 5500000, 100), (501000, 5501000, 200))
    fc = crs_from_header(h)
    assert fc == FileCRS(None, None, "none", fc.problem, fc.warnings) and "no CRS" in fc.problem
    fc2 = crs_from_header(h, assume="EPSG:25832")
    assert fc2.source == "assumed" and fc2.epsg == 25832 and fc2.usable


def test_bad_user_crs_text():
    with pytest.raises(CRSError, match="EPSG:99999999"):
        file_crs_from_user("EPSG:99999999", (0, 0, 1, 1))
