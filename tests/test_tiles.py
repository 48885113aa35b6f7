"""Map tiles: Web Mercator tile math, reprojection of known cells to the right pixels, colours and
transparency, overview level choice, hillshade against its definition, the point query, the cache."""
from __future__ import annotations

import io
import math
import warnings

import numpy as np
import pytest
from pyproj import Transformer

from pointmill.service import tiles as T

from .viewer_support import CRS, MCELL, NODATA_EAST, X0, Y0, H, cell_centre, make_mosaic, touch_metadata

TO_LL = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
TO_MERC = Transformer.from_crs(CRS, "EPSG:3857", always_xy=True)


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiles") / "m.zarr"
    truth = make_mosaic(path)
    return str(path), truth


@pytest.fixture(scope="module")
def src(mosaic):
    return T.open_source(mosaic[0])


def slippy(lon, lat, z):
    """The XYZ tile holding (lon, lat), from the closed-form spherical Mercator formulas."""
    n = 2 ** z
    x = (lon + 180.0) / 360.0 * n
    y = (1.0 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2.0 * n
    return int(x), int(y), x, y


def pixel_of(X, Y, z, tx, ty):
    """(row, col) of the pixel of tile z/tx/ty holding EPSG:3857 point (X, Y)."""
    xmin, _, _, ymax = T.tile_bounds(z, tx, ty)
    p = T.pixel_size(z)
    return int((ymax - Y) // p), int((X - xmin) // p)


def decode(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))


# -- tile math ----------------------------------------------------------------------------------------------
def test_tile_bounds_of_the_first_zooms():
    h = T.MERC_HALF
    assert T.tile_bounds(0, 0, 0) == (-h, -h, h, h)
    assert T.tile_bounds(1, 1, 0) == (0.0, 0.0, h, h)            # north-east quarter: y counts from the north
    assert T.tile_bounds(1, 0, 1) == (-h, -h, 0.0, 0.0)
    assert T.pixel_size(0) == pytest.approx(156543.03392804097)   # the usual 'metres per pixel at zoom 0'


@pytest.mark.parametrize("lon, lat, z", [(9.0011, 51.4516, 19), (2.2945, 48.8582, 15), (-122.4194, 37.7749, 12),
                                         (151.2093, -33.8688, 17), (0.0001, -0.0001, 3)])
def test_a_point_lies_in_the_tile_the_slippy_formula_names(lon, lat, z):
    tx, ty, fx, fy = slippy(lon, lat, z)
    X, Y = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True).transform(lon, lat)
    xmin, ymin, xmax, ymax = T.tile_bounds(z, tx, ty)
    assert xmin <= X < xmax and ymin <= Y < ymax
    # and its fractional position inside the tile is the same both ways (to 1e-6 of a tile)
    assert (X - xmin) / (xmax - xmin) == pytest.approx(fx - tx, abs=1e-6)
    assert (ymax - Y) / (ymax - ymin) == pytest.approx(fy - ty, abs=1e-6)


def test_bad_tiles_are_refused():
    with pytest.raises(T.TileError, match="does not exist"):
        T.check_tile(2, 4, 0)
    with pytest.raises(T.TileError, match="zoom"):
        T.check_tile(31, 0, 0)


@pytest.mark.parametrize("z", [8, 14, 19, 22])
def test_lattice_transform_is_within_a_hundredth_of_a_pixel(z):
    lon, lat = TO_LL.transform(X0 + 75, Y0 + 50)
    tx, ty, _, _ = slippy(lon, lat, z)
    ax, ay = T.tile_coords(CRS, z, tx, ty)
    ex, ey = T.tile_coords(CRS, z, tx, ty, exact=True)
    px = T.pixel_size(z) * math.cos(math.radians(lat))  # ground size of a pixel
    assert np.max(np.hypot(ax - ex, ay - ey)) < 0.01 * px


def test_choose_level():
    assert T.choose_level(0.3, 1.0, 5) == 0
    assert T.choose_level(1.0, 1.0, 5) == 0
    assert T.choose_level(1.99, 1.0, 5) == 0
    assert T.choose_level(2.0, 1.0, 5) == 1
    assert T.choose_level(7.9, 1.0, 5) == 2
    assert T.choose_level(1000.0, 1.0, 5) == 4   # clipped to the coarsest level


# -- reprojection: a known cell lands on the right pixels --------------------------------------------------
@pytest.mark.parametrize("row, col", [(0, 0), (29, 30), (63, 101), (99, 119)])
def test_a_cell_lands_on_its_pixels(src, mosaic, row, col):
    truth = mosaic[1]["dtm"]
    z = 21  # a pixel is about 4.7 cm: a 1 m cell covers about 21 x 21 pixels
    cx, cy = cell_centre(row, col)
    lon, lat = TO_LL.transform(cx, cy)
    tx, ty, _, _ = slippy(lon, lat, z)
    values, level = T.sample_tile(src, "dtm", z, tx, ty)
    assert level == 0
    X, Y = TO_MERC.transform(cx, cy)
    r, c = pixel_of(X, Y, z, tx, ty)
    assert values[r, c] == truth[row, col]
    # a point 0.4 m inside the cell's edges is still this cell; 0.1 m beyond its east edge is the next
    for dx, dy in [(0.4, 0.4), (-0.4, -0.4), (0.4, -0.4), (-0.4, 0.4)]:
        X2, Y2 = TO_MERC.transform(cx + dx, cy + dy)
        r2, c2 = pixel_of(X2, Y2, z, tx, ty)
        if 0 <= r2 < 256 and 0 <= c2 < 256:
            assert values[r2, c2] == truth[row, col]
    X3, Y3 = TO_MERC.transform(cx + 0.6, cy)
    r3, c3 = pixel_of(X3, Y3, z, tx, ty)
    if 0 <= c3 < 256 and col + 1 < truth.shape[1]:
        want = truth[row, col + 1]
        assert (np.isnan(values[r3, c3]) and np.isnan(want)) or values[r3, c3] == want


def test_zoomed_out_tiles_read_a_coarser_level(src):
    lon, lat = TO_LL.transform(X0 + 75, Y0 + 50)
    seen = {}
    for z in range(13, 20):
        tx, ty, _, _ = slippy(lon, lat, z)
        values, level = T.sample_tile(src, "dtm", z, tx, ty)
        seen[z] = level
        mx, my = T.tile_coords(CRS, z, tx, ty)
        ps = T.local_pixel_size(mx, my)
        g = T.level_grid(src, "base", level)
        # the chosen level's cell is not coarser than a pixel, and the next level's would be (unless clipped)
        assert g.res <= ps or level == 0
        assert level == src.nlevels("base") - 1 or 2 * g.res > ps
        # every pixel shows the value of the level cell under its centre
        rr, cc = g.index(mx, my)
        inside = (rr >= 0) & (rr < g.ny) & (cc >= 0) & (cc < g.nx)
        win = T.read_window(src, "dtm", level, (0, g.ny), (0, g.nx))
        np.testing.assert_array_equal(values[inside], win[rr[inside], cc[inside]])
        assert np.isnan(values[~inside]).all()
    assert seen[19] == 0 and seen[13] == src.nlevels("base") - 1 > 0


@pytest.mark.parametrize("layer, reduce", [("dtm", np.nanmean), ("dsm", np.nanmax)])
def test_zoomed_out_pixels_are_the_overview_reduction_of_the_base_cells(src, mosaic, layer, reduce):
    """A pixel of a tile read from level L shows the documented reduction (DTM: mean, DSM: max, no data
    ignored) of the 2^L x 2^L base cells under its level cell: checked against the truth arrays."""
    truth = mosaic[1][layer].astype(np.float64)
    lon, lat = TO_LL.transform(X0 + 75, Y0 + 50)
    checked = 0
    for z in (13, 14, 15):
        tx, ty, _, _ = slippy(lon, lat, z)
        values, level = T.sample_tile(src, layer, z, tx, ty)
        assert level >= 1
        s = 2 ** level
        mx, my = T.tile_coords(CRS, z, tx, ty)
        rr, cc = T.level_grid(src, "base", level).index(mx, my)
        inside = (rr >= 0) & (cc >= 0) & (rr * s < truth.shape[0]) & (cc * s < truth.shape[1])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks: NaN, as wanted
            want = np.array([reduce(truth[r * s:(r + 1) * s, c * s:(c + 1) * s])
                             for r, c in zip(rr[inside], cc[inside])])
        np.testing.assert_allclose(values[inside], want, rtol=1e-6, equal_nan=True)
        assert np.isnan(values[~inside]).all()
        checked += inside.sum()
    assert checked > 1000


def test_morphology_cell_and_direction(src, mosaic):
    t = mosaic[1]
    row, col = 2, 4
    cx, cy = cell_centre(row, col, MCELL)
    lon, lat = TO_LL.transform(cx, cy)
    z = 18
    tx, ty, _, _ = slippy(lon, lat, z)
    X, Y = TO_MERC.transform(cx, cy)
    r, c = pixel_of(X, Y, z, tx, ty)
    v, _ = T.sample_tile(src, "lambda_p", z, tx, ty)
    assert v[r, c] == t["lambda_p"][row, col]
    for d in range(4):
        v, _ = T.sample_tile(src, "lambda_f", z, tx, ty, direction=d)
        assert v[r, c] == t["lambda_f"][d, row, col]
    assert src.direction_index(270.0) == 3
    with pytest.raises(T.OptionError, match="no wind direction 45"):
        src.direction_index(45.0)


# -- colours and transparency ---------------------------------------------------------------------------
def test_colours_are_matplotlibs_and_no_data_is_transparent(src, mosaic):
    import matplotlib
    from matplotlib.colors import Normalize

    truth = mosaic[1]["dtm"]
    z = 20
    cx, cy = X0 + NODATA_EAST, Y0 + 50  # the edge of the data
    lon, lat = TO_LL.transform(cx, cy)
    tx, ty, _, _ = slippy(lon, lat, z)
    style = T.Style("viridis", 100.0, 108.0)
    rgba = decode(T.render_tile(src, "dtm", z, tx, ty, style))
    values, _ = T.sample_tile(src, "dtm", z, tx, ty)
    finite = np.isfinite(values)
    assert 0.2 < finite.mean() < 0.8  # the tile straddles the edge
    assert (rgba[~finite, 3] == 0).all() and (rgba[finite, 3] == 255).all()
    want = matplotlib.colormaps["viridis"](Normalize(100.0, 108.0)(values[finite]), bytes=True)
    np.testing.assert_array_equal(rgba[finite], want)
    # east of the edge is transparent, west of it is coloured
    for dx, alpha in [(-0.5, 255), (0.5, 0)]:
        r, c = pixel_of(*TO_MERC.transform(cx + dx, cy), z, tx, ty)
        assert rgba[r, c, 3] == alpha
    assert np.isnan(truth[50, int(NODATA_EAST)]) and np.isfinite(truth[50, int(NODATA_EAST) - 1])


def test_tiles_away_from_the_mosaic_are_empty(src):
    lon, lat = TO_LL.transform(X0 - 5000, Y0 + 50)
    tx, ty, _, _ = slippy(lon, lat, 16)
    png = T.render_tile(src, "dtm", 16, tx, ty, T.Style("viridis", 0, 1))
    assert png == T.EMPTY_PNG and (decode(png)[..., 3] == 0).all()


def test_flags_use_their_class_colours(src, mosaic):
    lon, lat = TO_LL.transform(X0 + 100, Y0 + 50)  # dtm_filled: 0 west of u = 100, 1 east, 255 from u = 120
    tx, ty, _, _ = slippy(lon, lat, 18)
    rgba = decode(T.render_tile(src, "dtm_filled", 18, tx, ty, None))
    for dx, want in [(-3, T.FLAG_COLOURS["dtm_filled"][0]), (3, T.FLAG_COLOURS["dtm_filled"][1]), (25, (0, 0, 0, 0))]:
        r, c = pixel_of(*TO_MERC.transform(X0 + 100 + dx, Y0 + 50), 18, tx, ty)
        assert tuple(rgba[r, c]) == tuple(want)


def test_unknown_colour_map_names_the_field():
    with pytest.raises(T.OptionError) as e:
        T.colormap_lut("no_such_map")
    assert e.value.field == "cmap"


# -- hillshade -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fx, fy", [(0.3, -0.5), (-1.0, 0.2), (0.0, 0.0), (2.0, 2.0), (-0.7, -0.7)])
@pytest.mark.parametrize("azimuth, altitude", [(315.0, 45.0), (90.0, 30.0)])
def test_hillshade_is_the_cosine_to_the_sun(fx, fy, azimuth, altitude):
    """On a plane z = fx·east + fy·north the shade is n·s (surface normal · sun direction), clipped at 0."""
    u = np.arange(12) + 0.5
    v = 12 - (np.arange(12) + 0.5)  # row 0 is the north
    U, V = np.meshgrid(u, v)
    hs = T.hillshade(fx * U + fy * V, 1.0, azimuth=azimuth, altitude=altitude)
    a, h = math.radians(azimuth), math.radians(altitude)
    n = np.array([-fx, -fy, 1.0]) / math.sqrt(1 + fx * fx + fy * fy)
    s = np.array([math.sin(a) * math.cos(h), math.cos(a) * math.cos(h), math.sin(h)])
    np.testing.assert_allclose(hs[2:-2, 2:-2], max(0.0, float(n @ s)), atol=1e-12)


def test_hillshade_tile_is_grey_and_transparent_without_data(src):
    lon, lat = TO_LL.transform(X0 + NODATA_EAST, Y0 + 50)
    tx, ty, _, _ = slippy(lon, lat, 20)
    rgba = decode(T.render_tile(src, "dtm_hillshade", 20, tx, ty, None))
    opaque = rgba[..., 3] == 255
    assert opaque.any() and (~opaque).any()
    assert (rgba[opaque, 0] == rgba[opaque, 1]).all() and (rgba[opaque, 1] == rgba[opaque, 2]).all()
    # the DTM is a plane: one shade everywhere inside (its value from the definition)
    fx, fy = 0.05, 0.02
    n = np.array([-fx, -fy, 1.0]) / math.sqrt(1 + fx * fx + fy * fy)
    a, h = math.radians(315), math.radians(45)
    s = np.array([math.sin(a) * math.cos(h), math.cos(a) * math.cos(h), math.sin(h)])
    assert np.unique(rgba[opaque, 0]).tolist() == [int(float(n @ s) * 255)]
    with pytest.raises(T.TileError, match="hillshade"):
        T.render_tile(src, "lambda_p_hillshade", 20, tx, ty, None)


# -- point query ------------------------------------------------------------------------------------------------
def test_point_values(src, mosaic):
    t = mosaic[1]
    x, y = X0 + 30.2, Y0 + H - 29.7  # base cell (29, 30); morphology cell (1, 1)
    pv = T.point_values(src, x, y)
    v = pv["values"]
    assert pv["cells"] == {"base": {"row": 29, "col": 30}, "morphology": {"row": 1, "col": 1}}
    assert v["dtm"] == float(t["dtm"][29, 30]) and v["dsm"] == float(t["dsm"][29, 30])
    assert v["chm"] == pytest.approx(12.0)  # inside the block
    assert v["lambda_p"] == float(t["lambda_p"][1, 1])
    assert v["lambda_f"] == {f"{d:g}": float(t["lambda_f"][i, 1, 1]) for i, d in enumerate(t["directions"])}
    assert v["dtm_filled"] == 0.0
    east = T.point_values(src, X0 + 130.0, Y0 + 50.0)["values"]
    assert east["dtm"] is None and east["dtm_filled"] is None and east["lambda_p"] is not None
    assert T.point_values(src, X0 - 10, Y0)["cells"] == {}


def test_default_ranges(src, mosaic):
    lo, hi = T.layer_range(src, "dtm")
    d = mosaic[1]["dtm"]
    assert np.nanmin(d) <= lo < hi <= np.nanmax(d)
    assert T.layer_range(src, "lambda_p") == (0.0, 1.0)
    assert T.layer_range(src, "chm")[0] == 0.0


# -- cache -------------------------------------------------------------------------------------------------------
def test_cache_is_an_lru_bounded_in_bytes_and_drops_old_versions():
    c = T.TileCache(max_bytes=30)
    c.set_version("m", "v1")
    for i in range(3):
        c.put(("m", "v1", i), b"x" * 10)
    assert c.get(("m", "v1", 0)) == b"x" * 10  # 0 is now the most recent
    c.put(("m", "v1", 3), b"y" * 10)           # evicts 1, the least recently used
    assert c.get(("m", "v1", 1)) is None and c.get(("m", "v1", 0)) is not None and c.nbytes == 30
    c.put(("other", "a", 0), b"z" * 5)
    c.set_version("m", "v2")                   # a new version of m drops every m tile of v1
    assert [k for k in c._d] == [("other", "a", 0)] and c.nbytes == 5
    assert c.hits == 2 and c.misses == 1


def test_source_reopens_when_the_mosaic_is_rewritten(tmp_path):
    p = str(tmp_path / "m.zarr")
    t0 = make_mosaic(p)["dtm"][0, 0]
    cache = T.SourceCache()
    a = cache.get(p)
    assert cache.get(p) is a
    make_mosaic(p, dtm_offset=5.0)
    touch_metadata(p)
    b = cache.get(p)
    assert b is not a and b.stamp > a.stamp
    assert T.read_window(b, "dtm", 0, (0, 1), (0, 1))[0, 0] == np.float32(t0 + np.float32(5.0))
