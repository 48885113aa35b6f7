"""UMEP morphometric tables of the morphology grid, in the layout current UMEP writes and reads.

UMEP's *Morphometric Calculator (Grid)* (UMEP-processing, ``preprocessor/imagemorphparms_algorithm.py``)
writes, and TARGET / UWG / SUEWS prepare read:

- ``{prefix}_IMPGrid_isotropic.txt``: ``id pai fai zH zHmax zHstd zd z0 wai``, one row per grid
  cell (``wai``, the wall area index, since 2021);
- ``{prefix}_IMPGrid_anisotropic_{id}.txt``: ``Wd pai fai zH zHmax zHstd zd z0 noOfPixels``, one
  row per wind direction (``noOfPixels`` since 2023).

The ids are those of the grid polygon layer written beside the tables (``{prefix}_grid.gpkg``:
fields ``id left top right bottom``), numbered as QGIS' *Create grid* does (column by column
from the north-west, from 1), so the tables join to it, and to a grid made in QGIS over the same
extent and spacing. As UMEP does, the isotropic λf of a cell with buildings is at least 0.001.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pointmill.catalog.errors import OptionError, PointmillError

__all__ = ["umep_tables", "export_umep", "ANISO_HEADER", "ISO_HEADER"]

ANISO_HEADER = " Wd pai   fai   zH  zHmax   zHstd zd z0  noOfPixels"
ANISO_FMT = "%4.3f %4.3f %5.3f %5.3f %5.3f %5.3f %5.3f %5.0f"  # after Wd (%3d)
ISO_HEADER = " id  pai   fai   zH  zHmax   zHstd  zd  z0  wai"
ISO_FMT = "%3d %4.3f %4.3f %5.3f %5.3f %5.3f %5.3f %5.3f %5.3f"
_KEYS = {"kanda": ("zd_kanda", "z0_kanda", "z0_kanda_dir"),
         "macdonald": ("zd_macdonald", "z0_macdonald", "z0_macdonald_dir")}


def umep_tables(result: dict[str, np.ndarray], theta, cells, ids, *, pixels: np.ndarray, method: str = "kanda",
                prefix: str = "pointmill") -> dict[str, str]:
    """The UMEP files (``{name: text}``) for ``cells`` ((row, col) pairs of ``result``'s grid) with grid ``ids``.

    ``result``: morphology layers (2-D, and (direction, row, col) for λf and z0 per direction);
    ``theta``: the directions (degrees); ``pixels``: base cells with data per morphology cell.
    """
    if method not in _KEYS:
        raise OptionError("method", f"unknown roughness method {method!r}; choose 'kanda' or 'macdonald'")
    theta = np.asarray(theta, np.float64)
    if len(theta) != result["lambda_f"].shape[0]:
        raise ValueError(f"{len(theta)} directions for a λf of {result['lambda_f'].shape[0]}")
    if len(ids) != len(cells):
        raise ValueError(f"{len(ids)} ids for {len(cells)} cells")
    whole = bool(np.all(theta == np.round(theta)))
    zd_k, z0_k, z0d_k = _KEYS[method]
    files: dict[str, str] = {}
    iso = []
    for (i, j), gid in zip(cells, ids):
        lp, zh, zmax, zsd = (float(result[k][i, j]) for k in ("lambda_p", "zh_mean", "zh_max", "zh_std"))
        zd = float(result[zd_k][i, j])
        lines = [ANISO_HEADER]
        for d, th in enumerate(theta):
            wd = "%3d" % int(round(th)) if whole else "%5.1f" % th
            lines.append(wd + " " + ANISO_FMT % (lp, result["lambda_f"][d, i, j], zh, zmax, zsd, zd,
                                                 result[z0d_k][d, i, j], pixels[i, j]))
        files[f"{prefix}_IMPGrid_anisotropic_{int(gid)}.txt"] = "\n".join(lines) + "\n"
        fai = float(result["lambda_f_mean"][i, j])
        if lp > 0 and fai == 0:  # UMEP: a cell with buildings has some frontal area (UMEP issue 164)
            fai = 0.001
        iso.append(ISO_FMT % (int(gid), lp, fai, zh, zmax, zsd, zd, result[z0_k][i, j],
                              result["wall_area_index"][i, j]))
    files[f"{prefix}_IMPGrid_isotropic.txt"] = "\n".join([ISO_HEADER] + iso) + "\n"
    return files


def export_umep(m, out, *, method: str = "kanda", grid: str = "gpkg", prefix: str = "pointmill") -> list[Path]:
    """Write the UMEP tables of the mosaic's morphology grid and the grid layer they join to, into folder ``out``."""
    from .vectors import cell_polygons, qgis_grid_ids, write_vectors

    if "morphology" not in m.grids:
        raise PointmillError(f"{m.store} has no morphology layers: run the job with 'morphology' in products")
    if grid not in ("gpkg", "fgb", "parquet"):
        raise OptionError("grid", f"{grid!r}: choose gpkg, fgb or parquet")
    names = ("lambda_p", "lambda_f", "lambda_f_mean", "zh_mean", "zh_max", "zh_std", "wall_area_index",
             "nodata_fraction") + _KEYS.get(method, ())
    if method not in _KEYS:
        raise OptionError("method", f"unknown roughness method {method!r}; choose 'kanda' or 'macdonald'")
    result = {n: m.read(n).data.astype(np.float64) for n in names}
    lv = m.grids["morphology"][0]
    base_cell = m.grids["base"][0].cell
    pixels = np.rint((1.0 - result["nodata_fraction"]) * (lv.cell / base_cell) ** 2)
    ids = qgis_grid_ids(*lv.shape)
    rows, cols = np.nonzero(np.isfinite(result["lambda_p"]))
    order = np.argsort(ids[rows, cols], kind="stable")  # rows in id order, as UMEP walks a QGIS grid
    rows, cols = rows[order], cols[order]
    files = umep_tables(result, m.directions, list(zip(rows.tolist(), cols.tolist())), ids[rows, cols].tolist(),
                        pixels=pixels, method=method, prefix=prefix)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    iso = f"{prefix}_IMPGrid_isotropic.txt"
    paths = [out / iso]
    (out / iso).write_text(files.pop(iso))
    for name, text in files.items():
        (out / name).write_text(text)
        paths.append(out / name)
    # the grid they join to: every cell of the morphology grid, QGIS 'Create grid' fields
    r, c = np.mgrid[0:lv.shape[0], 0:lv.shape[1]]
    r, c = r.ravel(), c.ravel()
    polys = cell_polygons(lv.transform, r, c)
    a, _, x0, _, e, y1 = lv.transform
    columns = {"id": ids[r, c], "left": x0 + a * c, "top": y1 + e * r, "right": x0 + a * (c + 1),
               "bottom": y1 + e * (r + 1)}
    order = np.argsort(columns["id"])
    polys = np.asarray(polys)[order]
    columns = {k: np.asarray(v)[order] for k, v in columns.items()}
    paths.insert(1, write_vectors(out / f"{prefix}_grid.{grid}", polys, columns, m.crs_wkt, layer="grid"))
    return paths
