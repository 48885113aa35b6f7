"""Building detection without vendor classes (``use_classes = false``) against every vendor-classified file.

    python bench/bench_buildings.py [--data DIR] [--cv] [--json out.json] [--cache DIR]

Every file of ../shared/data with buildings (ASPRS class 6) and a usable CRS, grouped by
site (contiguous tiles are processed together, as one chunk). Each file is read, scaled
to metres (feet files), stripped of its classes (everything becomes class 1: a raw
cloud), and run through the pipeline's noise and ground stages (SMRF, ``urban`` preset)
and DTM; then the geometric classifier (workers.buildings.classify_objects) gives the
points their classes, and object_rasters the building mask. The reference is the same
mask made from the vendor's classes with the same heights above ground. Per file: IoU,
precision, recall of the building cells, and the median |Δλp| over the 25 m cells the
data covers that hold buildings. Two protocols:

- ``v1``: the base cell (0.5 m, or 1 m below 4 pts/m²), every cell with data.
- ``v2``: a cell of at least the mean point spacing (0.5, 1, 2.5 or 5 m), and cells whose
  reference point the vendor left undecided count in neither (:func:`vendor_undecided`:
  IGN's lidar-prod "unsure", and class 1 points its own model calls building).

``--cv`` cross-validates the classifier's ``feature_radius_max`` (FEATURE_RADII_MAX) and
thresholds (workers.buildings.CANDIDATES) by site: for each site, the choice with the best
mean IoU over the *other* sites (and the synthetic towns of SYNTHETIC, always in
training) is scored on the held-out one. ``--cache`` keeps the loaded sites (the noise
and ground stages take minutes).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

US_FT = 1200.0 / 3937.0
FT = 0.3048

# site: [(file, unit in metres)]; comments: location, CRS, what the file is
SITES = {
    "IGN urban tiles": [(f"ign/test_data_{t}_LA93_IGN69.laz", 1.0) for t in
                        ("77050_627755", "77050_627760", "77055_627755", "77055_627760", "77060_627755",
                         "77060_627760")],  # EPSG:2154, six contiguous 50 m tiles, ~30 pts/m²
    "IGN 870000_6618000": [("ign/870000_6618000.subset.postValidation.laz", 1.0)],  # EPSG:2154, 11 pts/m²
    "IGN semis 2023": [("ign/test_semis_2023_0299_6802_LA93_IGN69.laz", 1.0),
                       ("ign/test_semis_2023_0300_6802_LA93_IGN69.laz", 1.0)],  # EPSG:2154, decimated, 1 pt/m²
    "PDAL extra bytes": [("pdal/las_with_several_extra_byte_bloc.laz", 1.0)],  # EPSG:2154, 8 pts/m²
    "Autzen (Oregon)": [("misc/autzen_test.copc.laz", FT)],  # EPSG:2992+6360 (ft), thinned, 1 pt/m²
    "laspy EPSG:6880": [("laspy/file_with_both_wkt_and_geotiff_vlrs.las", US_FT)],  # ftUS, 100 pts/m², single returns
    "PDAL sample_c": [("pdal/sample_c.las", 1.0)],  # no CRS (coordinates taken as metres), 5 pts/m²
    "St Barthélemy": [("ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz", 1.0)],  # no CRS, UTM 20N by name
}
LP_CELL = 25.0
FEATURE_RADII_MAX = (2.5, 4.0)  # the cross-validation's choices of MorphologyParams.feature_radius_max
# synthetic towns (seed, pts/m²) in every training set of the cross-validation, never held out
# nor reported in the medians: with one of the two real sparse sites held out, they are the
# rest of the evidence on the thresholds that only act in sparse surveys
SYNTHETIC = ((1, 0.3), (2, 0.3), (3, 1.0))


def data_dir(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    env = os.environ.get("POINTMILL_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


@dataclass
class Site:
    name: str
    files: list[str]
    chunk: object  # PointChunk after the pipeline's noise and ground stages (classes: 1, 2, 7)
    hag: np.ndarray
    vendor: np.ndarray  # vendor classes
    file_id: np.ndarray
    cell: float
    win: object
    undecided: np.ndarray | None = None  # points whose vendor class is no decision (see vendor_undecided)
    spacing: float = 0.0  # m, mean point spacing over the surveyed area (5 m cells holding points)


def load_site(name: str, files, data: Path, own_dtm: bool = False) -> Site:
    """Read a site's files as one raw cloud (in metres) and run the noise and ground stages.

    Heights above ground come from a TIN of the vendor's ground points (so that the
    classifier is judged on its own), or with ``own_dtm`` from the pipeline's DTM."""
    import laspy

    from pointmill.catalog.grid import MosaicLayout, TileGrid
    from pointmill.workers import raster
    from pointmill.workers.chunk import PointChunk
    from pointmill.workers.pipeline import JobContext, process_points

    cols = {k: [] for k in ("x", "y", "z", "c", "rn", "nr", "f", "u")}
    for k, (f, unit) in enumerate(files):
        las = laspy.read(str(data / f))
        keep = ~np.asarray(las.withheld, bool) if "withheld" in las.point_format.dimension_names else None
        for key, v in (("x", las.x * unit), ("y", las.y * unit), ("z", las.z * unit), ("c", las.classification),
                       ("rn", las.return_number), ("nr", las.number_of_returns), ("u", vendor_undecided(las))):
            v = np.asarray(v)
            cols[key].append(v if keep is None else v[keep])
        cols["f"].append(np.full(len(cols["x"][-1]), k, np.int16))
    x, y, z, c, rn, nr, fid, undecided = (np.concatenate(cols[k]) for k in ("x", "y", "z", "c", "rn", "nr", "f", "u"))
    keep = ~np.isin(c, (7, 18))  # the reader drops the vendor's noise
    x, y, z, c, rn, nr, fid = (a[keep] for a in (x, y, z, c, rn, nr, fid))
    rn = np.maximum(rn, 1).astype(np.uint8)
    nr = np.maximum(nr, rn).astype(np.uint8)
    dens = len(x) / max(1.0, _occupied_area(x, y))
    cell = 0.5 if dens >= 4.0 else 1.0
    spacing = 1.0 / math.sqrt(len(x) / max(1.0, _occupied_area(x, y, 5.0)))
    ox, oy = math.floor(x.min() / LP_CELL) * LP_CELL, math.floor(y.min() / LP_CELL) * LP_CELL
    tile = max(math.ceil((x.max() - ox) / LP_CELL), math.ceil((y.max() - oy) / LP_CELL)) * LP_CELL
    buffer = 30.0
    chunk = PointChunk(x - ox, y - oy, z.astype(np.float64), np.ones(len(x), np.uint8), rn, nr, (ox, oy),
                       (ox - buffer, oy - buffer, ox + tile + buffer, oy + tile + buffer),
                       (ox, oy, ox + tile, oy + tile))
    from pointmill.service.spec import JobSpec

    # the default stages with smrf 'urban' (the city recommendation), as a job file would give them
    stages = JobSpec.parse({"catalog": "-", "output": "-", "crs": "EPSG:2154", "tile": float(tile), "cell": cell,
                            "buffer": buffer, "allow_seams": True, "products": ["dsm", "dtm", "chm"],
                            "ground": {"method": "smrf", "preset": "urban"}}).stages
    ctx = JobContext(output="", layout=MosaicLayout(TileGrid(tile, cell), 0, 0, 0, 0), crs_wkt="",
                     stages=tuple(stages), products=("dsm", "dtm", "chm"), buffer=buffer)
    prod = process_points(chunk, ctx)
    win = ctx.window
    out = prod.chunk
    if own_dtm:
        grid = prod.layers["dtm"]
    else:  # the vendor's ground, in the classes too (our noise flags stay); the TIN spans every
        # gap (the pipeline's DTM leaves holes wider than max_gap NaN: sample_c is nearly all roof)
        g = c == 2
        grid = raster.dtm(win, chunk.x[g], chunk.y[g], chunk.z[g], margin=buffer, max_gap=1e4, max_fill=1e4).z
        out.classification = np.where(out.classification == 7, 7, np.where(g, 2, 1)).astype(np.uint8)
    hag = out.z - raster.sample_bilinear(win, grid, out.x, out.y)
    return Site(name, [f for f, _ in files], out, hag, c.astype(np.uint8), fid, cell, win, undecided[keep], spacing)


def synthetic_site(seed: int, density: float, size: float = 200.0) -> Site:
    """A seeded synthetic town (flat and gabled roofs, trees with multiple returns;
    pointmill.testing.synthetic) surveyed at ``density`` pts/m², with its true classes and
    ground: a training site of the cross-validation that is never held out, the only
    evidence on sparse surveys besides the two real ones."""
    from pointmill.testing.synthetic import make_scene, sample_points
    from pointmill.workers.chunk import PointChunk
    from pointmill.workers.grids import RasterWindow

    ox, oy = 500000.0, 5700000.0
    scene = make_scene(seed=seed, bounds=(ox, oy, ox + size, oy + size), kind="urban")
    pts = sample_points(scene, density=density, seed=seed)
    truth = pts["classification"].astype(np.uint8)
    ok = truth != 7
    x, y, z, truth = pts["x"][ok], pts["y"][ok], pts["z"][ok], truth[ok]
    rn, nr = pts["return_number"][ok].astype(np.uint8), pts["number_of_returns"][ok].astype(np.uint8)
    hag = z - scene.terrain(x, y)
    cls = np.where(truth == 2, 2, 1).astype(np.uint8)
    chunk = PointChunk(x - ox, y - oy, z.astype(np.float64), cls, rn, nr, (ox, oy), (ox, oy, ox + size, oy + size),
                       (ox, oy, ox + size, oy + size))
    spacing = 1.0 / math.sqrt(len(x) / max(1.0, _occupied_area(x, y, 5.0)))
    cell = 0.5 if density >= 4.0 else 1.0
    win = RasterWindow(tile=size, cell=cell, buffer=0.0, origin=(ox, oy))
    return Site(f"synthetic {density:g} pts/m² seed {seed}", [f"synthetic town, {density:g} pts/m², seed {seed}"],
                chunk, hag, truth, np.zeros(len(x), np.int16), cell, win, np.zeros(len(x), bool), spacing)


def _occupied_area(x, y, g: float = 1.0) -> float:
    cx = np.floor((x - x.min()) / g).astype(np.int64)
    cy = np.floor((y - y.min()) / g).astype(np.int64)
    return float(len(np.unique(cx * (int(cy.max()) + 1) + cy))) * g * g


def vendor_undecided(las) -> np.ndarray:
    """Points to which the vendor gave no decision on "building or not".

    IGN's building validation (lidar-prod) writes 214 for "unsure", and only ever
    confirms or refutes the candidates of its rule-based step: a point it never saw stays
    1 (unclassified) even where the vendor's own model, in its ``PredictedClassification``
    dimension, says building (6). Those points are no reference either way."""
    c = np.asarray(las.classification)
    out = c == 214
    if "PredictedClassification" in las.point_format.dimension_names:
        out |= (c == 1) & (np.asarray(las["PredictedClassification"]) == 6)
    return out


def eval_window(site: Site, protocol: str):
    """The raster window the masks are compared on: the site's base cell (protocol v1), or
    (v2) a cell of at least the survey's mean point spacing (0.5, 1, 2.5 or 5 m)."""
    from dataclasses import replace

    if protocol == "v1":
        return site.win
    cell = next((c for c in (0.5, 1.0, 2.5, 5.0) if c >= site.spacing), 5.0)
    return replace(site.win, cell=max(cell, site.win.cell))


def vendor_mask(site: Site, params, protocol: str = "v1"):
    """The vendor's building mask, and (v2) the cells whose point is undecided (else None)."""
    from pointmill.workers.buildings import object_rasters

    ch = site.chunk
    win = eval_window(site, protocol)
    vendor_cls = np.where(ch.classification == 2, 2, site.vendor).astype(np.uint8)
    ref = object_rasters(win, ch.x, ch.y, site.hag, vendor_cls, params, ch.return_number)[0]
    if protocol == "v1" or site.undecided is None or not site.undecided.any():
        return ref, None
    both = np.where(site.undecided & (ch.classification != 2), 6, vendor_cls).astype(np.uint8)
    alt = object_rasters(win, ch.x, ch.y, site.hag, both, params, ch.return_number)[0]
    return ref, (alt > 0) & ~(ref > 0)


def our_masks(site: Site, params, thresholds=None, protocols=("v1",)):
    """Our building mask(s) (float rasters: >0 building, 0 not, NaN no data), one per
    protocol; a list of those when ``thresholds`` is a list (one classification per
    candidate, from the same features)."""
    from pointmill.workers.buildings import classify_objects, object_rasters

    ch = site.chunk
    ours = classify_objects(ch, site.hag, params, thresholds)
    one = not isinstance(ours, list)
    out = [{pr: object_rasters(eval_window(site, pr), ch.x, ch.y, site.hag, c, params, ch.return_number)[0]
            for pr in protocols} for c in ([ours] if one else ours)]
    return out[0] if one else out


def scores(site: Site, mine, vend, protocol: str = "v1") -> list[dict]:
    """Per file: IoU, precision, recall, median |Δλp| over its 25 m cells (``vend``: from
    :func:`vendor_mask`; its undecided cells count in neither)."""
    vend, skip = vend
    win = eval_window(site, protocol)
    xs, ys = win.centres()
    X, Y = np.meshgrid(xs, ys)
    ch = site.chunk
    out = []
    for k, f in enumerate(site.files):
        sel = site.file_id == k
        fx, fy = ch.x[sel], ch.y[sel]
        inside = (X >= fx.min()) & (X < fx.max()) & (Y >= fy.min()) & (Y < fy.max())
        ok = inside & np.isfinite(mine) & np.isfinite(vend)
        if skip is not None:
            ok &= ~skip
        bm, bv = (mine > 0) & ok, (vend > 0) & ok
        tp, fp, fn = (bm & bv).sum(), (bm & ~bv).sum(), (~bm & bv).sum()
        # λp over the 25 m cells mostly covered by data
        ci = np.floor(X / LP_CELL).astype(np.int64)
        cj = np.floor(Y / LP_CELL).astype(np.int64)
        key = (ci - ci.min()) * (cj.max() - cj.min() + 1) + (cj - cj.min())
        n_all = np.bincount(key[inside].ravel(), minlength=key.max() + 1)
        n_ok = np.bincount(key[ok].ravel(), minlength=key.max() + 1)
        n_m = np.bincount(key[bm].ravel(), minlength=key.max() + 1)
        n_v = np.bincount(key[bv].ravel(), minlength=key.max() + 1)
        full = (n_ok >= 0.9 * (LP_CELL / win.cell) ** 2) & ((n_m > 0) | (n_v > 0))  # covered, with buildings
        dlp = np.abs(n_m[full] - n_v[full]) / n_ok[full]
        out.append({"file": f, "cell": win.cell, "building_cells": int(bv.sum()), "protocol": protocol,
                    "skipped_cells": int((inside & skip).sum()) if skip is not None else 0,
                    "iou": float(tp / max(1, tp + fp + fn)), "precision": float(tp / max(1, tp + fp)),
                    "recall": float(tp / max(1, tp + fn)), "lp_cells": int(full.sum()),
                    "lp_vendor": float(np.mean(n_v[full] / n_ok[full])) if full.any() else float("nan"),
                    "lp_abs_median": float(np.median(dlp)) if full.any() else float("nan"),
                    "tp": int(tp), "fp": int(fp), "fn": int(fn)})
    return out


def site_iou(rows) -> float:
    tp = sum(r["tp"] for r in rows)
    fp = sum(r["fp"] for r in rows)
    fn = sum(r["fn"] for r in rows)
    return tp / max(1, tp + fp + fn)


def print_rows(rows, title):
    print(f"\n{title}")
    print(f"{'file':<52s} {'cell':>4s} {'bld cells':>9s} {'IoU':>6s} {'prec':>6s} {'recall':>6s} "
          f"{'λp':>6s} {'|Δλp|':>6s} {'cells':>5s}")
    for r in rows:
        print(f"{r['file']:<52s} {r['cell']:4.1f} {r['building_cells']:9d} {r['iou']:6.3f} {r['precision']:6.3f} "
              f"{r['recall']:6.3f} {r['lp_vendor']:6.3f} {r['lp_abs_median']:6.3f} {r['lp_cells']:5d}")


def summary(rows) -> str:
    ious = [r["iou"] for r in rows]
    lps = [r["lp_abs_median"] for r in rows if np.isfinite(r["lp_abs_median"])]
    return (f"median IoU over files {np.median(ious):.3f}, min {np.min(ious):.3f}; "
            f"median |Δλp| {np.median(lps):.3f} ({len(lps)} files with covered 25 m cells)")


def load_sites(data: Path, own_dtm: bool, cache: str | None) -> list[Site]:
    """Every site, loaded (or read back from ``cache``: the noise and ground stages take minutes)."""
    import pickle

    path = Path(cache) / f"sites{'_own_dtm' if own_dtm else ''}.pkl" if cache else None
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    sites = [load_site(name, files, data, own_dtm) for name, files in SITES.items()]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(sites))
    return sites


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="the shared sample data (default: $POINTMILL_SHARED_DATA or ../shared/data)")
    ap.add_argument("--cv", action="store_true", help="leave-one-site-out choice of the classifier's thresholds")
    ap.add_argument("--json", help="write the per-file figures here")
    ap.add_argument("--own-dtm", action="store_true", help="heights above the pipeline's DTM, not the vendor's ground")
    ap.add_argument("--cache", help="keep the loaded sites (after the noise and ground stages) in this folder")
    args = ap.parse_args(argv)
    from pointmill.workers.morphology import MorphologyParams

    data = data_dir(args.data)
    if not data.exists():
        print(f"no sample data at {data}")
        return 1
    t0 = time.perf_counter()
    sites = load_sites(data, args.own_dtm, args.cache)
    print(f"loaded {len(sites)} sites in {time.perf_counter() - t0:.0f} s")
    for s in sites:
        print(f"  {s.name:<22s} mean point spacing {s.spacing:4.2f} m, base cell {s.win.cell} m, "
              f"v2 cell {eval_window(s, 'v2').cell} m, undecided points {int(s.undecided.sum())}")
    p = MorphologyParams(use_classes=False)
    protocols = ("v1", "v2")
    vend = {(s.name, pr): vendor_mask(s, p, pr) for s in sites for pr in protocols}
    out = {}
    mine = {s.name: our_masks(s, p, protocols=protocols) for s in sites}
    for pr in protocols:
        rows = [r for s in sites for r in scores(s, mine[s.name][pr], vend[s.name, pr], pr)]
        print_rows(rows, f"defaults (use_classes = false), protocol {pr}")
        print(summary(rows))
        out[f"defaults_{pr}"] = rows
    if args.cv:
        from pointmill.workers.buildings import CANDIDATES

        cands = [(frm, ci) for frm in FEATURE_RADII_MAX for ci in range(len(CANDIDATES))]
        grid = {(c, pr): {} for c in cands for pr in protocols}
        synth = [synthetic_site(seed, dens) for seed, dens in SYNTHETIC]
        for s in synth:
            vend[s.name, "v1"], vend[s.name, "v2"] = vendor_mask(s, p, "v1"), vendor_mask(s, p, "v2")
        for frm in FEATURE_RADII_MAX:
            pf = MorphologyParams(use_classes=False, feature_radius_max=frm)
            for s in sites + synth:
                for ci, m in enumerate(our_masks(s, pf, list(CANDIDATES), protocols)):
                    for pr in protocols:
                        grid[(frm, ci), pr][s.name] = scores(s, m[pr], vend[s.name, pr], pr)
        for pr in protocols:
            cv_rows = []
            print(f"\nleave-one-site-out, protocol {pr}: the feature_radius_max and thresholds best on the other "
                  "sites (mean site IoU), scored on the held-out one")
            for s in sites:
                best = max(cands, key=lambda c: np.mean([site_iou(grid[c, pr][o.name]) for o in sites + synth
                                                         if o is not s]))
                r = grid[best, pr][s.name]
                cv_rows += r
                print(f"  {s.name:<22s} feature_radius_max {best[0]}, {CANDIDATES[best[1]]}  "
                      f"held-out IoU {site_iou(r):.3f}")
            for o in synth:
                print(f"  (training only) {o.name}: IoU {site_iou(grid[best, pr][o.name]):.3f} with the last choice")
            print_rows(cv_rows, f"held-out (cross-validated), protocol {pr}")
            print(summary(cv_rows))
            out[f"cv_{pr}"] = cv_rows
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
