"""Peak memory and time of a COG export of a 10,000 × 10,000-cell layer (the target: under 1 GB).

Builds a synthetic mosaic (10 × 10 tiles of 1,000 cells: a smooth DTM with filled patches, a
sparse 6 %-valid DSM; overviews included) unless ``--mosaic`` names one, then runs each export
in a fresh process that reports its own peak RSS (``VmHWM`` of /proc/self/status: a fresh
address space, unlike ``ru_maxrss``, which a forked child inherits from its parent).

    python bench/bench_export.py [--cells 10000] [--tile 1000] [--keep DIR] [--repeat 1]
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def build(path: Path, cells: int, tile: int) -> None:
    from pointmill.catalog.grid import MosaicLayout, TileGrid
    from pointmill.workers.overviews import update_overviews
    from pointmill.workers.writer import MosaicWriter, create_mosaic, mosaic_arrays

    nt = cells // tile
    layout = MosaicLayout(TileGrid(float(tile), 1.0), 500, 5000, 500 + nt - 1, 5000 + nt - 1)
    mid = create_mosaic(path, layout, "EPSG:25832", mosaic_arrays(layout, ["dsm", "dtm", "chm"]), overwrite=True)
    w = MosaicWriter(path, layout, mid)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:tile, 0:tile].astype(np.float32)
    for ti, tj in layout.tiles():
        dtm = (100 + 0.01 * (xx + ti * tile) + 5 * np.sin((yy + tj * tile) / 300)).astype(np.float32)
        filled = (rng.random((tile, tile)) < 0.05).astype(np.uint8)
        dsm = dtm + rng.gamma(2.0, 3.0, (tile, tile)).astype(np.float32)
        dsm[rng.random((tile, tile)) > 0.06] = np.nan
        w.write_tile(ti, tj, {"dtm": dtm, "dtm_filled": filled, "dsm": dsm, "chm": np.maximum(dsm - dtm, 0)})
    update_overviews(path)


_HWM = ("\nimport re; print(int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1)))")


def _child(code: str) -> tuple[float, float]:
    """(peak RSS MiB, seconds) of ``code`` run in a fresh interpreter."""
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code + _HWM], check=True, capture_output=True, text=True).stdout
    return int(out.split()[-1]) / 1024.0, time.perf_counter() - t0


def run_export(mosaic: Path, out: Path, layer: str) -> tuple[float, float]:
    return _child("from pointmill.service.export import export\n"
                  f"export({str(mosaic)!r}, 'cog', {str(out)!r}, layer={layer!r}, stac=False)")


def baseline_rss() -> float:
    return _child("import pointmill.service.export, pointmill.service.cog, pointmill.workers.mosaic, rasterio, zarr")[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", type=int, default=10000)
    ap.add_argument("--tile", type=int, default=1000)
    ap.add_argument("--mosaic", help="an existing mosaic (default: a synthetic one)")
    ap.add_argument("--keep", help="keep the synthetic mosaic and the COGs in this folder")
    ap.add_argument("--layers", default="dtm,dsm")
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args(argv)
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="bench_export_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        mosaic = Path(a.mosaic) if a.mosaic else work / "bench.zarr"
        if not a.mosaic:
            t = time.perf_counter()
            build(mosaic, a.cells, a.tile)
            print(f"synthetic mosaic {a.cells} x {a.cells} cells ({a.tile}-cell tiles) in {time.perf_counter() - t:.1f} s")
        print(f"baseline (python + imports): {baseline_rss():.0f} MiB")
        for layer in a.layers.split(","):
            rss, secs = [], []
            for _ in range(a.repeat):
                out = work / f"{layer}.tif"
                r, s = run_export(mosaic, out, layer)
                rss.append(r)
                secs.append(s)
            size = out.stat().st_size / 2**20
            print(f"cog {layer}: peak RSS {max(rss):.0f} MiB (median {np.median(rss):.0f}), "
                  f"{np.median(secs):.1f} s, {size:.0f} MiB file")
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
