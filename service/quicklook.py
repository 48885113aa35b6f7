"""Quicklook PNGs of a mosaic."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _read_decimated(path: str, name: str, max_size: int) -> tuple[np.ndarray, int]:
    import zarr

    arr = zarr.open_group(str(path), mode="r")[name]
    step = max(1, int(np.ceil(max(arr.shape[-2:]) / max_size)))
    return np.asarray(arr[..., ::step, ::step], dtype=np.float64), step


def hillshade(z: np.ndarray, cell: float, azimuth: float = 315.0, altitude: float = 45.0) -> np.ndarray:
    """Lambertian hillshade in [0, 1] (NaN stays NaN)."""
    gy, gx = np.gradient(z, cell)
    slope = np.arctan(np.hypot(gx, gy))
    aspect = np.arctan2(-gx, gy)
    az = np.radians(360.0 - azimuth + 90.0)
    alt = np.radians(altitude)
    return np.clip(np.sin(alt) * np.cos(slope) + np.cos(alt) * np.sin(slope) * np.cos(az - aspect), 0, 1)


def quicklook(mosaic, out_png: str | Path, *, max_size: int = 1600, title: str | None = None) -> Path:
    """A three-panel PNG (DSM hillshade, DTM hillshade, CHM) of a mosaic, decimated to ``max_size`` pixels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import zarr

    mosaic = str(getattr(mosaic, "store", mosaic))
    g = zarr.open_group(str(mosaic), mode="r")
    cell = float(g.attrs["pointmill:layout"]["cell"])
    panels = [n for n in ("dsm", "dtm", "chm") if n in g]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 5.4), squeeze=False)
    xmin, ymin, xmax, ymax = g.attrs["spatial:bbox"]
    for ax, name in zip(axes[0], panels):
        z, step = _read_decimated(mosaic, name, max_size)
        extent = (xmin, xmax, ymin, ymax)
        if name == "chm":
            im = ax.imshow(np.where(np.isnan(z), np.nan, z), cmap="viridis", extent=extent,
                           vmin=0, vmax=np.nanpercentile(z, 99.5) if np.isfinite(z).any() else 1)
            fig.colorbar(im, ax=ax, shrink=0.7, label="height above ground (m)")
        else:
            hs = hillshade(np.where(np.isnan(z), np.nanmean(z) if np.isfinite(z).any() else 0, z), cell * step)
            ax.imshow(hs, cmap="gray", extent=extent, vmin=0, vmax=1)
            im = ax.imshow(z, cmap="terrain", alpha=0.45, extent=extent)
            fig.colorbar(im, ax=ax, shrink=0.7, label="elevation (m)")
        ax.set_title(name.upper())
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
