"""Benchmark of the ground filters: accuracy and speed on the shared sample data.

Runs every method, with its defaults and with each preset, over every file of
``../shared/data/isprs`` (hand-labelled: class 2 ground, 0 object) and over the
vendor-classified tiles (IGN urban tiles, lasR/lidR forest tiles), with the noise stage
first as in the pipeline. Prints, per method and parameter set, Type I / Type II / total
error and Cohen's kappa per file and their means, and the filter's points/s (excluding
I/O and the noise stage; one core).

On forest tiles the vendor's class 2 is a subset of the true ground, so kappa means
little there; the DTM is scored instead: a linear TIN DTM (0.5 m cells) of our ground
points, interpolated at the vendor's ground points: median and 95th percentile of
|z − DTM| (targets ≤ 0.15 m and ≤ 0.5 m).

    python bench/bench_ground.py                      # everything
    python bench/bench_ground.py --methods smrf csf --sets default urban
    python bench/bench_ground.py --groups isprs --json results.json
    python bench/bench_ground.py --speed-only          # 1 M synthetic points per filter
    python bench/bench_ground.py --loo                 # leave-one-out choice among methods/presets
    python bench/bench_ground.py --ablate isprs/samp52-utm.laz   # smrf urban, one preset value at a time
    python bench/bench_ground.py --auto --cache /tmp/auto   # leave-one-out fit of method "auto"

``--loo``: every vendor-classified file with class 2 (LOO_FILES: the ISPRS samples, IGN
LiDAR HD, lasR/lidR/pyfor forests, PDAL/laspy samples; 30 files) is filtered, after the
noise stage, with every method's defaults and presets; for each file left out, the set
with the least mean relative total error (error / the best set's error on that file)
over the other files is chosen and scored on it. Prints that table, with smrf's
defaults and ``urban`` preset on each file for comparison.

``--auto``: the same files, each filtered (after the noise stage) with 34 smrf parameter
sets (the defaults, the presets, slope × window × threshold × scalar); a rule of method
``auto`` is a flat set, a steep set, a terrain slope and a radius (or one set alone). For
each file left out, the rule with the least mean relative total error over the other files
is scored on it. The per-file passes are cached (``--cache``); then method ``auto`` with its
shipped defaults (the rule fitted with every file) is run on each file as a check.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, also for the CSF reference package (OpenMP)

DATA = Path(os.environ.get("POINTMILL_SHARED_DATA") or Path(__file__).resolve().parents[1].parent / "shared" / "data")
GROUPS = {
    "isprs": ["isprs/samp12-utm.laz", "isprs/samp31-utm.laz", "isprs/samp52-utm.laz"],
    "ign": [f"ign/test_data_{a}_{b}_LA93_IGN69.laz" for a in (77050, 77055, 77060) for b in (627755, 627760)],
    "forest": ["lasr/bcts_1.laz", "lasr/bcts_2.laz", "lasr/bcts_3.laz", "lasr/bcts_4.laz", "lidr/Topography.laz"],
}
FOREST = {"forest"}
DEFAULT_SETS = ["default", "urban", "rural", "forest", "steep"]
LOO_FILES = GROUPS["isprs"] + GROUPS["ign"] + [
    "ign/870000_6618000.subset.postValidation.laz", "ign/test_semis_2023_0299_6802_LA93_IGN69.laz",
    "ign/test_semis_2023_0300_6802_LA93_IGN69.laz", "ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz",
    "ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz", "laspy/append-bug.laz",
    "pdal/las_with_several_extra_byte_bloc.laz", "lasr/bcts_1.laz", "lasr/bcts_2.laz", "lasr/bcts_3.laz",
    "lasr/bcts_4.laz", "lidr/Megaplot.laz", "lidr/MixedConifer.laz", "lidr/Topography.laz", "misc/pyfor_test.laz",
    "misc/autzen_test.copc.laz", "pdal/autzen_trim.laz", "pdal/4_6_crop.las", "pdal/hexbin-crop.las",
    "laspy/file_with_both_wkt_and_geotiff_vlrs.las", "pdal/sample_c.las"]
PUBLISHED = {"samp12": (2.97, 3.15), "samp31": (1.61, 3.39), "samp52": (3.93, 4.45)}  # CSF paper, PDAL smrf


def _load(path):
    import laspy

    from pointmill.workers.lasfile import read_metric, withheld

    las = laspy.read(str(path))
    x, y, z, _ = read_metric(las)
    cls = np.asarray(las.classification)
    keep = ~(np.isin(cls, (7, 18)) | withheld(las))
    return dict(x=x[keep], y=y[keep], z=z[keep], cls=cls[keep], rn=np.asarray(las.return_number)[keep],
                nr=np.asarray(las.number_of_returns)[keep])


def _dtm_scores(d, ground):
    """median and p95 of |z − DTM| at the vendor's ground points (DTM from ``ground``)."""
    from pointmill.workers import raster

    x, y, z = d["x"], d["y"], d["z"]
    x0, y0 = np.floor(x.min()), np.floor(y.min())
    size = float(np.ceil(max(x.max() - x0, y.max() - y0) + 1))
    win = raster.RasterWindow(tile=size, cell=0.5, buffer=0.0)
    lx, ly = x - x0, y - y0
    dtm = raster.dtm(win, lx[ground], ly[ground], z[ground]).z
    ref = d["cls"] == 2
    err = np.abs(z[ref] - raster.sample_bilinear(win, dtm, lx[ref], ly[ref]))
    err = err[np.isfinite(err)]
    return float(np.median(err)), float(np.percentile(err, 95))


def run(methods, sets, groups, noise_on=True, out=sys.stdout):
    from pointmill.workers.ground import METHODS, classify_ground, resolve
    from pointmill.workers.ground.evaluate import score
    from pointmill.workers.noise import NoiseParams, classify_noise

    resolve("smrf")
    files = [(g, DATA / f) for g in groups for f in GROUPS[g] if (DATA / f).exists()]
    if not files:
        print(f"no sample data under {DATA}", file=out)
        return []
    loaded = {}
    for g, f in files:
        d = _load(f)
        if noise_on:
            t = time.perf_counter()
            d["noise"] = classify_noise(d["x"], d["y"], d["z"], NoiseParams())
            d["noise_s"] = time.perf_counter() - t
        else:
            d["noise"] = np.zeros(len(d["x"]), bool)
            d["noise_s"] = 0.0
        loaded[f] = d
    results = []
    for m in methods:
        for s in sets:
            if s != "default" and s not in METHODS[m].presets:
                continue
            params = resolve(m, None if s == "default" else s)
            rows = []
            pts = secs = 0.0
            for g, f in files:
                d = loaded[f]
                k = ~d["noise"]
                t = time.perf_counter()
                gm = np.zeros(len(d["x"]), bool)
                gm[k] = classify_ground(d["x"][k], d["y"][k], d["z"][k], m, params, classification=d["cls"][k],
                                        return_number=d["rn"][k], number_of_returns=d["nr"][k])
                dt = time.perf_counter() - t
                pts += k.sum()
                secs += dt
                sc = score(gm, d["cls"] == 2)
                row = dict(method=m, set=s, group=g, file=f.name, type1=100 * sc.type1, type2=100 * sc.type2,
                           total=100 * sc.total, kappa=sc.kappa, points=int(len(gm)), seconds=dt)
                if g in FOREST:
                    row["dtm_median"], row["dtm_p95"] = _dtm_scores(d, gm)
                rows.append(row)
            rate = pts / secs if secs else float("nan")
            _print_block(m, s, rows, rate, out)
            results.extend(rows)
    return results


def _print_block(m, s, rows, rate, out):
    print(f"\n== {m} [{s}]   {rate / 1e6:.2f} M points/s (filter only)", file=out)
    print(f"  {'file':36s} {'T1 %':>6} {'T2 %':>6} {'tot %':>6} {'kappa':>6}  {'dtm med':>7} {'dtm p95':>7}", file=out)
    for r in rows:
        extra = f"  {r['dtm_median']:7.3f} {r['dtm_p95']:7.3f}" if "dtm_median" in r else ""
        ref = PUBLISHED.get(r["file"].split("-")[0])
        note = f"   (CSF paper {ref[0]:.2f}, PDAL smrf {ref[1]:.2f})" if ref else ""
        print(f"  {r['file']:36s} {r['type1']:6.2f} {r['type2']:6.2f} {r['total']:6.2f} {r['kappa']:6.3f}{extra}{note}",
              file=out)
    for g in sorted({r["group"] for r in rows}):
        rr = [r for r in rows if r["group"] == g]
        line = (f"  {'mean ' + g:36s} {np.mean([r['type1'] for r in rr]):6.2f} {np.mean([r['type2'] for r in rr]):6.2f} "
                f"{np.mean([r['total'] for r in rr]):6.2f} {np.mean([r['kappa'] for r in rr]):6.3f}")
        if g in FOREST:
            line += f"  {np.mean([r['dtm_median'] for r in rr]):7.3f} {np.mean([r['dtm_p95'] for r in rr]):7.3f}"
        print(line, file=out)


def speed(methods, n_target=1_000_000, density=10.0, out=sys.stdout, sets=None):
    """points/s of each filter (defaults, or each of ``sets``) on a synthetic urban scene of ~n_target points,
    one core, plus the CSF reference package for comparison."""
    from pointmill.workers.ground import METHODS, classify_ground, resolve
    from pointmill.testing.synthetic import make_scene, sample_points

    side = float(np.ceil(np.sqrt(n_target / density)))
    b = (500000.0, 5700000.0, 500000.0 + side, 5700000.0 + side)
    pts = sample_points(make_scene(0, b, kind="urban"), density=density)
    x, y, z = pts["x"] - b[0], pts["y"] - b[1], pts["z"]
    kw = dict(return_number=pts["return_number"], number_of_returns=pts["number_of_returns"])
    print(f"\n== speed: synthetic urban scene, {len(x)} points, {density} pts/m², one core", file=out)
    resolve("smrf")  # loads the built-in methods
    runs = [(m if s == "default" else f"{m} [{s}]", resolve(m, None if s == "default" else s))
            for m in methods for s in (sets or ["default"])
            if s == "default" or s in METHODS[m].presets]
    if "csf" in methods:
        runs.append(("csf (reference C++ package)", resolve("csf", None, {"engine": "reference"})))
    for name, params in runs:
        m = name.split()[0]
        classify_ground(x[:20000], y[:20000], z[:20000], m, params)  # JIT warm-up
        t = time.perf_counter()
        classify_ground(x, y, z, m, params, **kw)
        dt = time.perf_counter() - t
        print(f"  {name:30s} {dt:7.2f} s   {len(x) / dt / 1e6:6.2f} M points/s", file=out)


def loo(out=sys.stdout, methods=("smrf", "pmf", "csf", "ptin"), sets=None):
    """Leave-one-out choice among the existing methods and presets over LOO_FILES (module docstring)."""
    from pointmill.workers.ground import METHODS, classify_ground, resolve
    from pointmill.workers.ground.evaluate import score
    from pointmill.workers.noise import NoiseParams, classify_noise

    resolve("smrf")
    files = [f for f in LOO_FILES if (DATA / f).exists()]
    if not files:
        print(f"no sample data under {DATA}", file=out)
        return []
    data = {}
    for f in files:
        d = _load(DATA / f)
        d["noise"] = classify_noise(d["x"], d["y"], d["z"], NoiseParams())
        data[f] = d
    cands = [(m, s) for m in methods for s in (sets or ["default", *sorted(METHODS[m].presets)])
             if s == "default" or s in METHODS[m].presets]
    err = np.zeros((len(cands), len(files), 4))
    for ci, (m, s) in enumerate(cands):
        params = resolve(m, None if s == "default" else s)
        pts = secs = 0.0
        for fi, f in enumerate(files):
            d = data[f]
            k = ~d["noise"]
            t = time.perf_counter()
            gm = np.zeros(len(d["x"]), bool)
            gm[k] = classify_ground(d["x"][k], d["y"][k], d["z"][k], m, params, classification=d["cls"][k],
                                    return_number=d["rn"][k], number_of_returns=d["nr"][k])
            secs += time.perf_counter() - t
            pts += k.sum()
            sc = score(gm, d["cls"] == 2)
            err[ci, fi] = (100 * sc.total, 100 * sc.type1, 100 * sc.type2, sc.kappa)
        print(f"  {m}[{s}]: {pts / secs / 1e6:.2f} M points/s (filter only), mean total error "
              f"{err[ci, :, 0].mean():.2f} %", file=out, flush=True)
    rel = err[:, :, 0] / np.maximum(err[:, :, 0].min(axis=0), 1e-9)
    names = [f"{m}[{s}]" for m, s in cands]
    ref = {n: names.index(n) for n in ("smrf[default]", "smrf[urban]") if n in names}
    print(f"\n== leave-one-out choice among {len(cands)} method/preset sets over {len(files)} files "
          f"(total error %, kappa)", file=out)
    head = f"  {'held-out file':52s} {'chosen':14s} {'T1 %':>6} {'T2 %':>6} {'tot %':>6} {'kappa':>6}"
    head += "".join(f" {n + ' tot/kappa':>24s}" for n in ref)
    print(head, file=out)
    rows = []
    for fi, f in enumerate(files):
        others = np.ones(len(files), bool)
        others[fi] = False
        ci = int(np.argmin(rel[:, others].mean(axis=1)))
        tot, t1, t2, ka = err[ci, fi]
        line = f"  {f:52s} {names[ci]:14s} {t1:6.2f} {t2:6.2f} {tot:6.2f} {ka:6.3f}"
        line += "".join(f" {err[j, fi, 0]:17.2f} {err[j, fi, 3]:6.3f}" for j in ref.values())
        pub = PUBLISHED.get(Path(f).name.split("-")[0])
        line += f"   (CSF paper {pub[0]:.2f})" if pub else ""
        print(line, file=out)
        rows.append(dict(file=f, chosen=names[ci], type1=t1, type2=t2, total=tot, kappa=ka,
                         **{n: dict(total=err[j, fi, 0], kappa=err[j, fi, 3]) for n, j in ref.items()}))
    for g, members in (("isprs", GROUPS["isprs"]), ("all", files)):
        idx = [files.index(f) for f in members if f in files]
        line = f"  {'mean ' + g:52s} {'':14s} {'':6s} {'':6s} {np.mean([rows[i]['total'] for i in idx]):6.2f} " \
               f"{np.mean([rows[i]['kappa'] for i in idx]):6.3f}"
        line += "".join(f" {err[j, idx, 0].mean():17.2f} {err[j, idx, 3].mean():6.3f}" for j in ref.values())
        print(line, file=out)
    ci = int(np.argmin(rel.mean(axis=1)))
    order = np.argsort(rel.mean(axis=1))
    print(f"  chosen with every file: {names[ci]}; mean relative error (1 = the best set on each file): "
          + ", ".join(f"{names[j]} {rel[j].mean():.2f}" for j in order), file=out)
    return rows


def _auto_pool():
    """The SMRF parameter sets the auto rule chooses among: smrf's defaults and presets, and a
    grid of slope × window × threshold × scalar (name -> values)."""
    from pointmill.workers.ground.smrf import PRESETS, SmrfParams

    d = SmrfParams()
    pool = {"default": dict(slope=d.slope, window=d.window, threshold=d.threshold, scalar=d.scalar)}
    pool.update({k: dict(v) for k, v in PRESETS.items()})
    for sl in (0.1, 0.15, 0.2, 0.3):
        for w in (18.0, 30.0):
            for th in (0.3, 0.5):
                for sc in (1.25, 2.0):
                    v = dict(slope=sl, window=w, threshold=th, scalar=sc)
                    if v not in pool.values():
                        pool[f"s{sl:g} w{w:g} t{th:g} k{sc:g}"] = v
    return pool


AUTO_SLOPES = [0.1, 0.15, 0.2, 0.25, 0.3]
AUTO_RADII = [10.0, 20.0, 30.0]


def _auto_file(f, pool, cache):
    """Per point of one file: the truth, the noise stage's keep mask, each pool set's ground
    verdict; per cell: each set's DEM validity and slope (what the auto rule reads); the
    points' cells. Cached as ``cache/<file>.npz`` (a dict of arrays, loaded lazily)."""
    from pointmill.workers.ground.auto import smrf_pass
    from pointmill.workers.ground.smrf import SmrfParams, candidates
    from pointmill.workers.noise import NoiseParams, classify_noise

    path = Path(cache) / (f.replace("/", "__") + ".npz") if cache else None
    if path is not None and path.exists():
        z = _Lazy(path)
        if all(f"mask_{j}" in z.files for j in range(len(pool))):
            return z
    d = _load(DATA / f)
    k = ~classify_noise(d["x"], d["y"], d["z"], NoiseParams())
    x, y, zz = d["x"][k], d["y"][k], d["z"][k]
    out = {"truth": d["cls"] == 2, "keep": k}
    cand = candidates(len(x), d["rn"][k], d["nr"][k])
    for j, v in enumerate(pool.values()):
        grid, mask, dem, slope = smrf_pass(x, y, zz, SmrfParams(**v), cand, (0.0, 0.0))
        out[f"mask_{j}"], out[f"valid_{j}"], out[f"slope_{j}"] = mask, np.isfinite(dem), slope
    out["row"], out["col"] = grid.row, grid.col
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **out)
    return out


class _Lazy:
    """An npz file whose arrays are decompressed once, on first use (``forget()`` frees them)."""

    def __init__(self, path):
        self._z = np.load(path)
        self.files = self._z.files
        self._memo = {}

    def __getitem__(self, key):
        if key not in self._memo:
            self._memo[key] = self._z[key]
        return self._memo[key]

    def forget(self):
        self._memo.clear()


def _steep(c, b, t, r):
    from pointmill.workers.ground.auto import steep_cells

    valid = c[f"valid_{b}"]
    return steep_cells(np.where(valid, 0.0, np.nan), c[f"slope_{b}"], t, int(round(r)), c["row"], c["col"])


def _auto_counts(c, nset):
    """Errors of every rule on one file: (points, err[a, b, t, r]) where a rule takes set b's
    verdict in the cells steep by (b's DEM, AUTO_SLOPES[t], AUTO_RADII[r]) and set a's elsewhere
    (a == b: set a alone)."""
    truth, keep = c["truth"], c["keep"]
    tk = truth[keep].astype(np.float32)
    base = float(np.count_nonzero(truth & ~keep))  # ground the noise stage took: wrong for every set
    e = np.stack([np.abs(c[f"mask_{j}"].astype(np.float32) - tk) for j in range(nset)])  # (sets, points)
    tot = base + e.sum(axis=1)
    err = np.zeros((nset, nset, len(AUTO_SLOPES), len(AUTO_RADII)))
    for b in range(nset):
        for ti, t in enumerate(AUTO_SLOPES):
            for ri, r in enumerate(AUTO_RADII):
                dd = e @ _steep(c, b, t, r).astype(np.float32)  # errors of each set in the steep cells
                err[:, b, ti, ri] = tot - dd + dd[b]
    return len(truth), err


def _auto_score(c, a, b, ti, ri):
    from pointmill.workers.ground.evaluate import score

    g = c[f"mask_{a}"]
    if a != b:
        g = np.where(_steep(c, b, AUTO_SLOPES[ti], AUTO_RADII[ri]), c[f"mask_{b}"], g)
    gm = np.zeros(len(c["truth"]), bool)
    gm[c["keep"]] = g
    sc = score(gm, c["truth"])
    return 100 * sc.type1, 100 * sc.type2, 100 * sc.total, sc.kappa


def auto_loo(cache=None, out=sys.stdout, check=True):
    """Leave-one-out fit of ``method = "auto"`` over LOO_FILES. A rule is a flat set, a steep set
    (both from :func:`_auto_pool`), a terrain slope and a radius, or one set alone. For each file
    left out, the rule with the least mean relative total error (error / the best pool set's
    error on that file) over the other files is scored on the file left out."""
    files = [f for f in LOO_FILES if (DATA / f).exists()]
    if not files:
        print(f"no sample data under {DATA}", file=out)
        return []
    pool = _auto_pool()
    names = list(pool)
    nset = len(names)
    rel, pct, cached = [], [], []
    for f in files:
        t = time.perf_counter()
        c = _auto_file(f, pool, cache)
        n, err = _auto_counts(c, nset)
        if isinstance(c, _Lazy):
            c.forget()
        best = max(min(err[j, j, 0, 0] for j in range(nset)), 1.0)
        rel.append(err / best)
        pct.append(100 * err / n)
        cached.append(c)
        print(f"  {f}: {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
    rel, pct = np.stack(rel), np.stack(pct)  # (files, a, b, t, r)

    def rule_name(ix):
        a, b, ti, ri = ix
        if a == b:
            return f"[{names[a]}]"
        return f"[{names[a]}] / [{names[b]}] where s>{AUTO_SLOPES[ti]:g} r{AUTO_RADII[ri]:g}"

    def fit(sel):
        m = rel[sel].mean(axis=0)
        return np.unravel_index(int(np.argmin(m)), m.shape)

    full = fit(np.ones(len(files), bool))
    urban, default = names.index("urban"), names.index("default")
    print(f"\n== leave-one-out fit of method 'auto' ({rel[0].size} rules over {nset} smrf parameter sets) over "
          f"{len(files)} files (total error %, kappa)", file=out)
    print(f"  {'held-out file':52s} {'T1 %':>6} {'T2 %':>6} {'tot %':>6} {'kappa':>6} {'auto*':>6} {'urban':>6} "
          f"{'dflt':>6} {'CSF':>5}  rule fitted without the file", file=out)
    rows = []
    for fi, f in enumerate(files):
        ix = fit(np.arange(len(files)) != fi)
        t1, t2, tot, ka = _auto_score(cached[fi], *ix)
        pub = PUBLISHED.get(Path(f).name.split("-")[0])
        rows.append(dict(file=f, rule=rule_name(ix), type1=t1, type2=t2, total=tot, kappa=ka,
                         auto_all=float(pct[fi][full]), urban=float(pct[fi, urban, urban, 0, 0]),
                         default=float(pct[fi, default, default, 0, 0]), csf_paper=pub[0] if pub else None))
        r = rows[-1]
        print(f"  {f:52s} {t1:6.2f} {t2:6.2f} {tot:6.2f} {ka:6.3f} {r['auto_all']:6.2f} {r['urban']:6.2f} "
              f"{r['default']:6.2f} {pub[0] if pub else float('nan'):5.2f}  {r['rule']}", file=out)
    for g, members in (("isprs", GROUPS["isprs"]), ("all", files)):
        rr = [r for r in rows if r["file"] in members]
        csf = [r["csf_paper"] for r in rr if r["csf_paper"] is not None]
        print(f"  {'mean ' + g:52s} {'':6s} {'':6s} {np.mean([r['total'] for r in rr]):6.2f} "
              f"{np.mean([r['kappa'] for r in rr]):6.3f} {np.mean([r['auto_all'] for r in rr]):6.2f} "
              f"{np.mean([r['urban'] for r in rr]):6.2f} {np.mean([r['default'] for r in rr]):6.2f} "
              f"{np.mean(csf) if len(csf) == len(rr) else float('nan'):5.2f}", file=out)
    m = rel.mean(axis=0).reshape(-1)
    order = np.argsort(m)[:6]
    print("  auto*: the rule fitted with every file (method 'auto''s defaults): "
          + "; ".join(f"{rule_name(np.unravel_index(int(j), rel[0].shape))} {m[j]:.3f}" for j in order), file=out)
    print("  sets: " + "; ".join(f"[{k}] = " + ", ".join(f"{a}={b:g}" for a, b in v.items())
                                 for k, v in pool.items() if k in {names[full[0]], names[full[1]]}), file=out)
    if check:
        _auto_check(files, rows, out)
    return rows


def _auto_check(files, rows, out):
    """``method = "auto"`` itself (classify_ground, its defaults) on every file: its total error
    must be the auto* column (the shipped defaults are the rule fitted with every file), and its
    speed (filter only, one core)."""
    from pointmill.workers.ground import classify_ground, resolve
    from pointmill.workers.ground.evaluate import score
    from pointmill.workers.noise import NoiseParams, classify_noise

    params = resolve("auto")
    print(f"\n== method 'auto' (defaults: {params}) run on each file", file=out)
    for f, r in zip(files, rows):
        d = _load(DATA / f)
        k = ~classify_noise(d["x"], d["y"], d["z"], NoiseParams())
        t = time.perf_counter()
        gm = np.zeros(len(k), bool)
        gm[k] = classify_ground(d["x"][k], d["y"][k], d["z"][k], "auto", params, return_number=d["rn"][k],
                                number_of_returns=d["nr"][k])
        dt = time.perf_counter() - t
        tot = 100 * score(gm, d["cls"] == 2).total
        same = "same as auto*" if abs(tot - r["auto_all"]) < 1e-9 else f"DIFFERS from auto* {r['auto_all']:.2f}"
        print(f"  {f:52s} total {tot:6.2f} %  ({same})  {k.sum() / dt / 1e6:6.2f} M points/s", file=out, flush=True)


def ablate(path, preset="urban", out=sys.stdout):
    """smrf with ``preset``, then with each of its values put back to PDAL's default, on one
    hand-labelled file: which of the preset's values makes its errors, and where its Type I
    errors (ground rejected) lie: the relief (max − min z) of the true ground within 3 m
    of each, against that of every true ground point."""
    from scipy.spatial import cKDTree

    from pointmill.workers.ground import classify_ground, resolve
    from pointmill.workers.ground.evaluate import score
    from pointmill.workers.noise import NoiseParams, classify_noise

    d = _load(DATA / path)
    k = ~classify_noise(d["x"], d["y"], d["z"], NoiseParams())
    truth = d["cls"] == 2
    base, default = resolve("smrf", preset), resolve("smrf")
    changed = [f for f in type(base).model_fields if getattr(base, f) != getattr(default, f)]
    tree = cKDTree(np.column_stack([d["x"][truth], d["y"][truth]]))
    gz = d["z"][truth]

    def relief(sel):
        idx = tree.query_ball_point(np.column_stack([d["x"][sel], d["y"][sel]]), 3.0)
        r = np.array([np.ptp(gz[i]) if len(i) > 1 else np.nan for i in idx])
        return np.nanmedian(r) if len(r) else float("nan")

    print(f"{path}: smrf '{preset}' ({', '.join(f'{f}={getattr(base, f)}' for f in changed)}), PDAL defaults "
          f"({', '.join(f'{f}={getattr(default, f)}' for f in changed)})", file=out)
    print(f"median relief of the true ground within 3 m: {relief(truth):.2f} m over all its points", file=out)
    trials = [(preset, {})] + [(f"{preset}, {f}={getattr(default, f)}", {f: getattr(default, f)}) for f in changed]
    trials.append(("PDAL defaults", {f: getattr(default, f) for f in changed}))
    from pointmill.workers.ground import METHODS

    trials += [(f"preset {name}", None) for name in METHODS["smrf"].presets if name != preset]
    for label, upd in trials:
        params = base.model_copy(update=upd) if upd is not None else resolve("smrf", label.split()[1])
        gm = np.zeros(len(truth), bool)
        gm[k] = classify_ground(d["x"][k], d["y"][k], d["z"][k], "smrf", params, classification=d["cls"][k],
                                return_number=d["rn"][k], number_of_returns=d["nr"][k])
        sc = score(gm, truth)
        t1 = truth & ~gm
        print(f"  {label:<28s} Type I {100 * sc.type1:5.2f} %  Type II {100 * sc.type2:5.2f} %  total "
              f"{100 * sc.total:5.2f} %  ({int(t1.sum())} ground points rejected, median relief around them "
              f"{relief(t1):.2f} m)", file=out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", nargs="+", default=["smrf", "pmf", "csf", "ptin"])
    ap.add_argument("--sets", nargs="+", default=DEFAULT_SETS)
    ap.add_argument("--groups", nargs="+", default=list(GROUPS), choices=list(GROUPS))
    ap.add_argument("--no-noise", action="store_true", help="skip the noise stage")
    ap.add_argument("--json", metavar="FILE", help="also write every row as JSON")
    ap.add_argument("--speed-only", action="store_true", help="only the 1 M point synthetic speed test")
    ap.add_argument("--loo", action="store_true", help="leave-one-out choice among the methods' defaults and presets")
    ap.add_argument("--auto", action="store_true", help="leave-one-out fit of method 'auto' (its terrain rule)")
    ap.add_argument("--cache", metavar="DIR", help="with --auto: per-file results cached here (npz)")
    ap.add_argument("--no-check", action="store_true", help="with --auto: skip running method 'auto' on each file")
    ap.add_argument("--ablate", metavar="FILE", help="smrf urban on one hand-labelled file (under the data folder), "
                                                     "each of the preset's values put back to the default in turn")
    a = ap.parse_args(argv)
    if a.ablate:
        ablate(a.ablate)
        return 0
    if a.auto:
        rows = auto_loo(a.cache, check=not a.no_check)
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
        return 0
    if a.loo:
        rows = loo(methods=a.methods, sets=None if a.sets == DEFAULT_SETS else a.sets)
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
        return 0
    if a.speed_only:
        speed(a.methods, sets=a.sets)
        return 0
    rows = run(a.methods, a.sets, a.groups, noise_on=not a.no_noise)
    speed(a.methods)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
