"""Quicklook PNGs of a mosaic: DSM and DTM hillshades, the CHM, each with a colour bar, a scale bar,
and a title naming the area and the acquisition date.

Panels are read from the finest overview level with at most ``max_size`` cells on the
longest side (so a national mosaic renders from its overviews, not its full resolution), and
shaded with matplotlib's :class:`~matplotlib.colors.LightSource` (sun from the north-west,
45° high), whose ``dx``/``dy`` make the slopes true to the cell size.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["quicklook", "quicklook_figure", "scale_bar_length"]

PANELS = ("dsm", "dtm", "chm")


def scale_bar_length(width_m: float) -> float:
    """A round length (1, 2 or 5 × 10^k m) about a fifth of ``width_m``."""
    target = width_m / 5.0
    k = 10 ** math.floor(math.log10(target))
    return max(m * k for m in (1, 2, 5) if m * k <= target)


def _label(length: float) -> str:
    return f"{length / 1000:g} km" if length >= 1000 else f"{length:g} m"


def _read(m, layer: str, max_size: int):
    """The layer at the finest level with at most ``max_size`` cells on its longest side (an overview,
    whose reduction keeps sparse data visible), else the coarsest level, decimated."""
    levels = m.levels(layer)
    fits = [lv.level for lv in levels if max(lv.shape) <= max_size]
    k = fits[0] if fits else levels[-1].level
    r = m.read(layer, k)
    step = max(1, int(math.ceil(max(r.data.shape) / max_size)))
    return r.data[::step, ::step].astype(np.float64), levels[k].cell * step


def _date_text(attrs: dict) -> str:
    acq = attrs.get("pointmill:acquisition")
    if acq:
        s, e = acq["start"][:10], acq["end"][:10]
        return f"acquired {s}" if s == e else f"acquired {s} to {e}"
    made = attrs.get("pointmill:created")
    return f"made {made[:10]} (no acquisition date in the files)" if made else "date unknown"


def _area_text(m) -> str:
    xmin, ymin, xmax, ymax = m.grids["base"][0].bounds
    crs = f"EPSG:{m.epsg}" if m.epsg else "mosaic CRS"
    return (f"{(xmax - xmin) / 1000:.3g} × {(ymax - ymin) / 1000:.3g} km, x {xmin:.0f}–{xmax:.0f}, "
            f"y {ymin:.0f}–{ymax:.0f} ({crs})")


def quicklook_figure(mosaic, *, max_size: int = 1600, title: str | None = None):
    """The quicklook as a matplotlib figure (see the module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm
    from matplotlib.colors import LightSource, Normalize
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    from pointmill.workers.mosaic import Mosaic

    m = mosaic if isinstance(mosaic, Mosaic) else Mosaic.open(mosaic)
    panels = [p for p in PANELS if p in m.layers]
    if not panels:
        from pointmill.catalog.errors import PointmillError

        raise PointmillError(f"{m.store} has none of the layers {', '.join(PANELS)}")
    xmin, ymin, xmax, ymax = m.grids["base"][0].bounds
    extent = (xmin, xmax, ymin, ymax)
    ls = LightSource(azdeg=315, altdeg=45)
    fig, axes = plt.subplots(1, len(panels), figsize=(5.4 * len(panels), 5.6), squeeze=False)
    bar = scale_bar_length(xmax - xmin)
    for ax, name in zip(axes[0], panels):
        z, cell = _read(m, name, max_size)
        valid = np.isfinite(z)
        lo, hi = (np.nanpercentile(z, 0.5), np.nanpercentile(z, 99.5)) if valid.any() else (0.0, 1.0)
        if name == "chm":
            lo, hi = 0.0, max(hi, 1.0)
            cmap, label = matplotlib.colormaps["viridis"], "height above ground (m)"
        else:
            cmap, label = matplotlib.colormaps["terrain"], "elevation (m)"
        norm = Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1.0)
        filled = np.where(valid, z, np.nanmean(z) if valid.any() else 0.0)
        if name == "chm":
            rgb = cmap(norm(filled))
        else:
            rgb = ls.shade(filled, cmap=cmap, norm=norm, blend_mode="soft", vert_exag=1.0, dx=cell, dy=cell)
        rgb[~valid] = (1.0, 1.0, 1.0, 0.0)  # no data stays blank
        ax.imshow(rgb, extent=extent, interpolation="nearest")
        fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.72, label=label)
        ax.add_artist(AnchoredSizeBar(ax.transData, bar, _label(bar), "lower left", pad=0.4, borderpad=0.6,
                                      sep=4, frameon=True, size_vertical=(ymax - ymin) / 150))
        ax.set_title(f"{name.upper()} ({cell:g} m cells)" if cell != m.grids["base"][0].cell else name.upper())
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.tick_params(labelsize=7)
    name = title or (m.attrs.get("pointmill:spec") or {}).get("name") or Path(str(m.store)).name.removesuffix(".zarr")
    fig.suptitle(f"{name}\n{_area_text(m)}, {_date_text(m.attrs)}", fontsize=11)
    fig.tight_layout()
    return fig


def quicklook(mosaic, out_png, *, max_size: int = 1600, title: str | None = None) -> Path:
    """Write the quicklook PNG of ``mosaic`` to ``out_png``."""
    import matplotlib.pyplot as plt

    fig = quicklook_figure(mosaic, max_size=max_size, title=title)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
