"""Map products from a mosaic: one entry point, :func:`export`, for the CLI, the API and Python.

>>> export("city.zarr", "cog", "dtm.tif", layer="dtm")               # [dtm.tif, dtm.json]
>>> export("city.zarr", "cog", "lp.tif", layer="lambda_p", level=1)
>>> export("city.zarr", "footprints", "buildings.gpkg")             # or .fgb, .parquet
>>> export("city.zarr", "morphology", "grid.fgb")                    # one polygon per morphology cell
>>> export("city.zarr", "umep", "umep/", method="kanda")             # tables + the grid layer they join to
>>> export("city.zarr", "quicklook", "city.png")
>>> export("city.zarr", "stac", "stac/", exports=["dtm.json"])        # collection: mosaic + exports

Writers live in their own modules (:mod:`service.cog`, :mod:`service.vectors`,
:mod:`service.umep`, :mod:`service.quicklook`, :mod:`service.stac_products`).
"""
from __future__ import annotations

from pathlib import Path

from pointmill.catalog.errors import OptionError, PointmillError

__all__ = ["export", "EXPORT_KINDS", "quicklook"]

EXPORT_KINDS = {
    "cog": {"suffixes": [".tif", ".tiff"], "options": {
        "layer": "any layer of the mosaic: dsm, dtm, chm, dtm_filled, building_height, lambda_p, lambda_f, z0_kanda ...",
        "level": "overview level (0: full resolution)",
        "bbox": "[xmin, ymin, xmax, ymax] in the mosaic CRS (default: the whole layer)",
        "direction": "index of one wind direction for per-direction layers (default: one band per direction)",
        "filled": "DTM cells filled without ground nearby: 'mask' (a mask band), 'nodata' or 'keep'",
        "stac": "write a STAC item beside the file (default true)",
        "blocksize": "internal tile size (default 512)"}},
    "footprints": {"suffixes": [".gpkg", ".fgb", ".parquet"], "options": {
        "min_area": "drop buildings smaller than this (m², default 4)",
        "simplify": "simplify outlines by this tolerance (m; default: exact pixel edges)",
        "stac": "write a STAC item beside the file (default true)"}},
    "morphology": {"suffixes": [".gpkg", ".fgb", ".parquet"], "options": {
        "level": "overview level of the morphology grid (0: its own cells)",
        "stac": "write a STAC item beside the file (default true)"}},
    "umep": {"suffixes": [""], "options": {
        "method": "roughness method: 'kanda' (default) or 'macdonald'",
        "grid": "the grid polygon layer's format: 'gpkg' (default), 'fgb' or 'parquet'"}},
    "quicklook": {"suffixes": [".png"], "options": {
        "max_size": "longest side in pixels (default 1600)", "title": "title (default: the area and the date)"}},
    "stac": {"suffixes": [""], "options": {
        "exports": "STAC item files of exports to add to the collection",
        "catalog_stac": "the catalogue's collection.json (pointmill catalog stac), linked as derived_from"}},
}


def _check(kind: str, options: dict) -> None:
    if kind not in EXPORT_KINDS:
        raise OptionError("kind", f"unknown export {kind!r}; choose one of {', '.join(EXPORT_KINDS)}")
    unknown = sorted(set(options) - set(EXPORT_KINDS[kind]["options"]))
    if unknown:
        raise OptionError(unknown[0], f"not an option of the {kind} export; options: "
                                      f"{', '.join(EXPORT_KINDS[kind]['options'])}")


def export(mosaic, kind: str, out, **options) -> list[Path]:
    """Write the ``kind`` product of ``mosaic`` to ``out``; returns the paths written, the main one first.

    Options per kind: :data:`EXPORT_KINDS`. Bad options raise :class:`OptionError` naming the
    option, a missing layer :class:`PointmillError`.
    """
    from pointmill.workers.mosaic import Mosaic

    _check(kind, options)
    m = mosaic if isinstance(mosaic, Mosaic) else Mosaic.open(mosaic)
    out = Path(out)
    name = Path(str(m.store)).name.removesuffix(".zarr")
    stac = bool(options.pop("stac", True))
    if kind == "cog":
        from .cog import write_cog
        from .stac_products import raster_item, write_item

        if "layer" not in options:
            raise OptionError("layer", "the cog export needs a layer")
        layer = options.pop("layer")
        bbox = options.pop("bbox", None)
        path = write_cog(m, layer, out, bbox=tuple(bbox) if bbox is not None else None, **options)
        paths = [path]
        if stac:
            extra = {"pointmill:level": int(options.get("level", 0))}
            if options.get("direction") is not None and m.directions is not None:
                extra["pointmill:direction_deg"] = float(m.directions[int(options["direction"])])
            if layer == "dtm":
                extra["pointmill:filled"] = options.get("filled", "mask")
            paths.append(write_item(raster_item(path, mosaic_attrs=m.attrs, layer=layer, item_id=f"{name}-{path.stem}",
                                                extra=extra), path.with_suffix(".json")))
        return paths
    if kind in ("footprints", "morphology"):
        from . import vectors

        fn = vectors.export_footprints if kind == "footprints" else vectors.export_morphology_grid
        return fn(m, out, stac=stac, item_id=f"{name}-{out.stem}", **options)
    if kind == "umep":
        from .umep import export_umep

        return export_umep(m, out, **options)
    if kind == "quicklook":
        from .quicklook import quicklook as _ql

        return [_ql(m, out, **options)]
    if kind == "stac":
        from .stac_products import products_collection

        coll = products_collection(m, out, exports=options.get("exports", ()), catalog_stac=options.get("catalog_stac"))
        return [Path(coll.get_self_href())] + [Path(i.get_self_href()) for i in coll.get_items()]
    raise PointmillError(f"export {kind} is not implemented")  # pragma: no cover - EXPORT_KINDS is the list


def quicklook(mosaic, out_png, **kw) -> Path:
    """The quicklook PNG (see :func:`service.quicklook.quicklook`)."""
    from .quicklook import quicklook as _ql

    return _ql(mosaic, out_png, **kw)
