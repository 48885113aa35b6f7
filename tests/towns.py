"""Synthetic catalogues several test files share."""
from __future__ import annotations

from pointmill.catalog.db import Catalog
from pointmill.catalog.scan import scan
from pointmill.testing.synthetic import make_scene, sample_points, write_tiles


def reprojected_town(root, bounds, **sample):
    """An urban scene over ``bounds`` (seed 11, 3 points/m², ``sample`` for more options) in
    files of 150 m, each feeding several 100 m chunks, the east half in EPSG:25833 (reprojected
    into EPSG:25832); scanned into ``root/catalog.sqlite``. (root, catalogue path)."""
    scene = make_scene(seed=11, bounds=bounds, kind="urban")
    pts = sample_points(scene, density=3.0, seed=11, **sample)
    write_tiles(scene, pts, root / "tiles", tile=150.0,
                crs_of=lambda ti, tj: "EPSG:25833" if ti * 150.0 >= 499950.0 else None)
    db = root / "catalog.sqlite"
    with Catalog(db) as cat:
        scan(cat, [root / "tiles"])
    return root, db
