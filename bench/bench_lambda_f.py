"""λp, λf(θ) and the wall area index of analytic cube arrays, from point clouds, against closed form.

    python bench/bench_lambda_f.py [--density 4.94 11] [--offsets 0 2.5 5 7.3] [--rotations 0 5 10 22.5 30 45]
                                   [--seed 0] [--markdown]

Cube arrays (b = w = h = 10 m, spacing 20 m, λp = 0.25; :mod:`pointmill.testing.arrays`)
shifted by each offset and rotated by each angle, surveyed at each density (4.94 pts/m²:
a jittered 0.45 m grid that does not line up with the 0.5 m cells), written as LAZ with
their classes and run through the whole pipeline (0.5 m cells, 100 m morphology cells,
16 winds). Prints, per array and wind, the bias of the mean over the four cells and the
worst cell (relative errors, %), and the worst λp and wall area index errors.
tests/test_morphology_sweep.py asserts the same figures (every cell within 2 %).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pointmill.testing.arrays import cube_array, exact_morphology, run_array  # noqa: E402

WINDS = np.arange(16) * 22.5


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--density", type=float, nargs="+", default=[1 / 0.45 ** 2, 11.0])
    ap.add_argument("--offsets", type=float, nargs="+", default=[0.0, 2.5, 5.0, 7.3])
    ap.add_argument("--rotations", type=float, nargs="+", default=[0.0, 5.0, 10.0, 22.5, 30.0, 45.0])
    ap.add_argument("--seed", type=int, default=0, help="survey seed")
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    args = ap.parse_args(argv)
    worst = {"lambda_p": 0.0, "lambda_f": 0.0, "wall_area_index": 0.0}
    sep = " | " if args.markdown else "  "
    head = ["density", "offset", "rot"] + [f"{w:g}°" for w in WINDS] + ["λp worst", "wall worst"]
    print(("| " if args.markdown else "") + sep.join(head) + (" |" if args.markdown else ""))
    if args.markdown:
        print("|" + "---|" * len(head))
    t0 = time.perf_counter()
    for dens in args.density:
        for off in args.offsets:
            for rot in args.rotations:
                scene, polys = cube_array(off, rot)
                lp, lf, wai = exact_morphology(polys, 10.0, WINDS)
                with tempfile.TemporaryDirectory() as d:
                    got = run_array(scene, d, dens, WINDS, seed=args.seed)
                e_lf = got["lambda_f"] / lf - 1.0
                bias = got["lambda_f"].mean(axis=(1, 2)) / lf.mean(axis=(1, 2)) - 1.0
                e_lp = np.abs(got["lambda_p"] / lp - 1.0).max()
                e_w = np.abs(got["wall_area_index"] / wai - 1.0).max()
                worst["lambda_p"] = max(worst["lambda_p"], e_lp)
                worst["lambda_f"] = max(worst["lambda_f"], np.abs(e_lf).max())
                worst["wall_area_index"] = max(worst["wall_area_index"], e_w)
                cells = [f"{100 * b:+.1f} ({100 * np.abs(e_lf[k]).max():.1f})" for k, b in enumerate(bias)]
                row = [f"{dens:.2f}", f"{off:g}", f"{rot:g}"] + cells + [f"{100 * e_lp:.2f}", f"{100 * e_w:.2f}"]
                print(("| " if args.markdown else "") + sep.join(row) + (" |" if args.markdown else ""), flush=True)
    print(f"worst cell: λp {100 * worst['lambda_p']:.2f} %, λf {100 * worst['lambda_f']:.2f} %, "
          f"wall area index {100 * worst['wall_area_index']:.2f} %  ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
