"""Quicklooks: hillshaded DSM/DTM and the CHM, each with a colour bar and a scale bar, titled with the area and date."""
from __future__ import annotations

import numpy as np
import pytest

from pointmill.catalog.grid import MosaicLayout, TileGrid
from pointmill.service.quicklook import quicklook, quicklook_figure, scale_bar_length
from pointmill.workers.mosaic import Mosaic
from pointmill.workers.overviews import update_overviews
from pointmill.workers.writer import MosaicWriter, create_mosaic, mosaic_arrays, open_mosaic_group


@pytest.fixture()
def mosaic(tmp_path):
    layout = MosaicLayout(TileGrid(200.0, 1.0), 2500, 28500, 2503, 28500)  # 4 tiles of 200 cells, in a row
    path = tmp_path / "town.zarr"
    mid = create_mosaic(path, layout, "EPSG:25832", mosaic_arrays(layout, ["dsm", "dtm", "chm"]))
    w = MosaicWriter(path, layout, mid)
    yy, xx = np.mgrid[0:200, 0:200]
    for ti in range(2500, 2504):
        dtm = (100 + 0.05 * xx + 3 * np.sin(yy / 20)).astype(np.float32)
        chm = np.where((xx // 20 + yy // 20) % 3 == 0, 12.0, 0.0).astype(np.float32)
        w.write_tile(ti, 28500, {"dtm": dtm, "dtm_filled": np.zeros((200, 200), np.uint8), "dsm": dtm + chm,
                                 "chm": chm})
    update_overviews(path)
    g = open_mosaic_group(path, "r+")
    g.attrs["pointmill:acquisition"] = {"start": "2022-04-01T00:00:00+00:00", "end": "2022-04-07T23:59:59+00:00",
                                        "source": "LAS header creation date", "files": 4, "files_dated": 4}
    return Mosaic.open(path)


def test_scale_bar_lengths_are_round():
    assert [scale_bar_length(w) for w in (800.0, 5000.0, 12000.0, 33.0)] == [100.0, 1000.0, 2000.0, 5.0]


def test_quicklook_has_colour_bars_scale_bars_and_a_dated_title(mosaic, tmp_path):
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    fig = quicklook_figure(mosaic, max_size=400)
    title = fig._suptitle.get_text()
    assert title.startswith("town\n") and "0.8 × 0.2 km" in title and "EPSG:25832" in title
    assert "acquired 2022-04-01 to 2022-04-07" in title
    maps = [ax for ax in fig.axes if ax.get_images()]
    bars = [ax for ax in fig.axes if not ax.get_images() and ax.get_ylabel()]  # the colour bars
    assert [ax.get_title() for ax in maps] == ["DSM (2 m cells)", "DTM (2 m cells)", "CHM (2 m cells)"]  # overview 1
    assert sorted(ax.get_ylabel() for ax in bars) == ["elevation (m)", "elevation (m)", "height above ground (m)"]
    for ax in maps:
        (sb,) = [a for a in ax.artists if isinstance(a, AnchoredSizeBar)]
        assert sb.txt_label.get_text() == "100 m"
    png = quicklook(mosaic, tmp_path / "q.png", max_size=400)
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[1] > 1000 and img[..., :3].std() > 0.05


def test_hillshade_is_matplotlib_lightsource(mosaic):
    """The DTM panel is LightSource.shade of the overview level, with the true cell size."""
    from matplotlib import colormaps
    from matplotlib.colors import LightSource, Normalize

    fig = quicklook_figure(mosaic, max_size=400)
    shown = [ax for ax in fig.axes if ax.get_images()][1].get_images()[0].get_array()
    z = mosaic.read("dtm", 1).data.astype(np.float64)
    norm = Normalize(vmin=np.nanpercentile(z, 0.5), vmax=np.nanpercentile(z, 99.5))
    want = LightSource(azdeg=315, altdeg=45).shade(z, cmap=colormaps["terrain"], norm=norm, blend_mode="soft",
                                                   vert_exag=1.0, dx=2.0, dy=2.0)
    np.testing.assert_allclose(np.asarray(shown), want, atol=1e-6)
