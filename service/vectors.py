"""Vector exports: building footprints and the morphology grid as GeoPackage, FlatGeobuf or GeoParquet.

The format follows the file suffix (``.gpkg``, ``.fgb``, ``.parquet``). GeoPackage and
FlatGeobuf are written with pyogrio (GDAL), so GDAL ≥ 3.1 and QGIS read them; GeoParquet 1.0
with pyarrow (:func:`workers.footprints.write_geoparquet`), for GDAL ≥ 3.8, DuckDB, GeoPandas.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely

from pointmill.catalog.errors import OptionError, PointmillError

__all__ = ["write_vectors", "cell_polygons", "export_footprints", "export_morphology_grid", "VECTOR_FORMATS",
           "qgis_grid_ids"]

VECTOR_FORMATS = {".gpkg": ("GPKG", "application/geopackage+sqlite3"),
                  ".fgb": ("FlatGeobuf", "application/vnd.flatgeobuf"),
                  ".parquet": ("Parquet", "application/vnd.apache.parquet")}


def _format(path: Path) -> tuple[str, str]:
    try:
        return VECTOR_FORMATS[path.suffix.lower()]
    except KeyError:
        raise OptionError("out", f"{path.name}: choose a .gpkg, .fgb or .parquet file") from None


def _crs_arg(crs_wkt: str) -> str:
    from pyproj import CRS

    crs = CRS.from_user_input(crs_wkt)
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg is not None else crs.to_wkt("WKT2_2019")


def write_vectors(path, geoms, columns: dict[str, np.ndarray], crs_wkt: str, *, layer: str | None = None) -> Path:
    """Write polygons ``geoms`` with attribute ``columns`` (name -> 1-D array) in the format of ``path``'s suffix."""
    import pyarrow as pa

    from pointmill.workers.footprints import write_geoparquet

    path = Path(path)
    driver, _ = _format(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    geoms = np.asarray(geoms, dtype=object)
    if path.exists():
        path.unlink()
    if driver == "Parquet":
        arrays = [pa.array(np.asarray(v)) for v in columns.values()]
        wkb = shapely.to_wkb(geoms) if len(geoms) else np.zeros(0, dtype=object)
        table = pa.table(arrays + [pa.array(list(wkb), type=pa.binary())], names=list(columns) + ["geometry"])
        return write_geoparquet(table, path, crs=crs_wkt)
    from pyogrio.raw import write

    types = {g.geom_type for g in geoms}
    gtype = "MultiPolygon" if "MultiPolygon" in types else "Polygon"
    # GeoPackage 1.2: pyogrio's GDAL would write 1.4, which GDAL 3.6 (QGIS 3.22) reads only "partially"
    options = {"VERSION": "1.2"} if driver == "GPKG" else None
    write(str(path), geometry=shapely.to_wkb(geoms) if len(geoms) else np.zeros(0, dtype=object),
          field_data=[np.asarray(v) for v in columns.values()], fields=list(columns), layer=layer or path.stem,
          driver=driver, geometry_type=gtype, crs=_crs_arg(crs_wkt), promote_to_multi=gtype == "MultiPolygon",
          dataset_options=options)
    return path


def cell_polygons(transform, rows: np.ndarray, cols: np.ndarray):
    """Square polygons of cells (rows, cols) of a north-up grid with affine ``transform``."""
    a, _, c, _, e, f = transform
    x0 = c + a * cols
    y1 = f + e * rows
    return shapely.box(x0, y1 + e, x0 + a, y1)


def qgis_grid_ids(n_rows: int, n_cols: int) -> np.ndarray:
    """Cell ids as QGIS' *Create grid* (rectangle) numbers them: from 1, column by column from the
    north-west, down each column (``id = col * rows + row + 1``)."""
    r, c = np.mgrid[0:n_rows, 0:n_cols]
    return (c * n_rows + r + 1).astype(np.int64)


def _item(m, path, *, crs, bounds, count, what, item_id):
    from .stac_products import vector_item, write_item

    _, media = _format(path)
    return write_item(vector_item(path, mosaic_attrs=m.attrs, crs_wkt=crs, bounds=bounds, count=count,
                                  media_type=media, what=what, item_id=item_id), path.with_suffix(".json"))


def export_footprints(m, out, *, stac: bool = True, item_id: str | None = None, min_area: float = 4.0,
                      simplify: float | None = None) -> list[Path]:
    """Building footprints (:func:`workers.footprints.footprints`) of the mosaic's ``building_height``."""
    from pointmill.workers.footprints import footprints

    out = Path(out)
    _format(out)
    if "building_height" not in m.layers:
        raise PointmillError(f"{m.store} has no building_height layer: run the job with 'morphology' in products")
    lv = m.levels("building_height")[0]
    bh = m.read("building_height").data.astype(np.float64)
    a, _, c, _, _, f = lv.transform
    table = footprints(bh, a, c, f, min_area=min_area, simplify=simplify)
    geoms = shapely.from_wkb(np.asarray(table.column("geometry").to_pylist(), dtype=object)) \
        if table.num_rows else np.zeros(0, dtype=object)
    cols = {n: table.column(n).to_numpy(zero_copy_only=False) for n in table.column_names if n != "geometry"}
    path = write_vectors(out, geoms, cols, m.crs_wkt, layer="footprints")
    paths = [path]
    if stac:
        paths.append(_item(m, path, crs=m.crs_wkt, bounds=lv.bounds, count=table.num_rows,
                           what="building footprints", item_id=item_id))
    return paths


def morphology_table(m, level: int = 0):
    """(polygons, columns) of the morphology grid at ``level``: one row per cell with data, every
    layer as a column, per-direction layers as one column per direction (``lambda_f_045`` ...)."""
    if "morphology" not in m.grids:
        raise PointmillError(f"{m.store} has no morphology grid: run the job with 'morphology' in products")
    layers = sorted(n for n, i in m.layers.items() if i.grid == "morphology")
    lv = m.grids["morphology"][level]
    data = {n: m.read(n, level).data for n in layers}
    has = np.zeros(lv.shape, bool)
    for n, a in data.items():
        has |= np.isfinite(a).any(axis=0) if a.ndim == 3 else np.isfinite(a)
    rows, cols = np.nonzero(has)
    ids = qgis_grid_ids(*lv.shape)
    columns = {"id": ids[rows, cols], "row": rows.astype(np.int64), "col": cols.astype(np.int64)}
    dirs = m.directions
    for n in layers:
        a = data[n]
        if a.ndim == 3:
            for k, deg in enumerate(dirs):
                columns[f"{n}_{_deg(deg)}"] = a[k, rows, cols].astype(np.float64)
        else:
            columns[n] = a[rows, cols].astype(np.float64)
    return cell_polygons(lv.transform, rows, cols), columns, lv


def _deg(deg: float) -> str:
    return f"{int(round(deg)):03d}" if abs(deg - round(deg)) < 1e-9 else f"{deg:05.1f}".replace(".", "_")


def export_morphology_grid(m, out, *, level: int = 0, stac: bool = True, item_id: str | None = None) -> list[Path]:
    """The morphology grid as polygons (:func:`morphology_table`)."""
    out = Path(out)
    _format(out)
    if "morphology" in m.grids and not 0 <= level < len(m.grids["morphology"]):
        raise OptionError("level", f"the morphology grid has levels 0..{len(m.grids['morphology']) - 1}")
    geoms, columns, lv = morphology_table(m, level)
    path = write_vectors(out, geoms, columns, m.crs_wkt, layer="morphology")
    paths = [path]
    if stac:
        paths.append(_item(m, path, crs=m.crs_wkt, bounds=lv.bounds, count=len(geoms),
                           what=f"morphology grid ({lv.cell:g} m cells)", item_id=item_id))
    return paths
