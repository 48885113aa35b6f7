"""``pointmill evaluate ground`` and ``pointmill classify``: ground filters on whole files.

Both read each file whole, make its coordinates local to a floor-aligned origin (and
metric, when the CRS is in feet), run the noise stage and the chosen ground filter, and
either score the result against the file's class 2 or write the file again with the new
classes. The logic lives in :mod:`workers.lasfile` and :mod:`workers.ground.evaluate`; this module only parses.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def _method_args(p):
    p.add_argument("--method", default="smrf", help="ground filter: smrf (default), pmf, csf, ptin, auto, existing")
    p.add_argument("--preset", default=None, help="landscape preset of the method: urban, rural, forest, steep")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                   help="override one parameter of the method (repeatable), e.g. --set slope=0.2")
    p.add_argument("--no-noise", action="store_true", help="skip the noise stage")


def register(sub):
    ev = sub.add_parser("evaluate", help="score processing stages against reference data")
    esub = ev.add_subparsers(dest="evaluate_command", metavar="SUBCOMMAND")
    esub.required = True
    g = esub.add_parser("ground", help="Type I/II/total error and Cohen's kappa of a ground filter against class 2")
    g.add_argument("files", nargs="+", metavar="FILE", help="LAS/LAZ files with a reference ground class (2)")
    _method_args(g)
    g.add_argument("--json", action="store_true", help="print the results as one JSON object")
    g.set_defaults(func=cmd_evaluate_ground)

    c = sub.add_parser("classify", help="write LAS/LAZ files again with ground (2) and noise (7) classes")
    c.add_argument("inputs", nargs="+", metavar="IN", help="LAS/LAZ/COPC files")
    c.add_argument("--out", required=True, metavar="DIR", help="output folder (created; same file names)")
    _method_args(c)
    c.add_argument("--keep-classes", action="store_true",
                   help="keep the existing class of points that are neither ground nor noise (default: set them to 1)")
    c.set_defaults(func=cmd_classify)


def _parse_overrides(items: list[str]) -> dict:
    from pointmill.catalog.errors import OptionError

    out = {}
    for item in items:
        if "=" not in item:
            raise OptionError("--set", f"expected NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def _check_files(paths) -> None:
    """Refuse, before any work, names that are not files (one line naming them all)."""
    from pointmill.errors import UnreadableFileError

    bad = [p for p in paths if not Path(p).is_file()]
    if bad:
        raise UnreadableFileError(", ".join(map(str, bad[:5])) + (" ..." if len(bad) > 5 else ""),
                                  "no such file" + ("s" if len(bad) > 1 else "") + " (give LAS/LAZ/COPC files)")


def _resolve(args):
    from pointmill.workers.ground import resolve
    from pointmill.workers.noise import NoiseParams

    params = resolve(args.method, args.preset, _parse_overrides(args.overrides))
    return params, (None if args.no_noise else NoiseParams())


def cmd_evaluate_ground(args) -> int:
    from pointmill.workers.ground.evaluate import mean_row
    from pointmill.workers.lasfile import evaluate_file

    _check_files(args.files)
    params, noise = _resolve(args)
    rows = [evaluate_file(f, args.method, params, noise_params=noise) for f in args.files]
    mean = mean_row(rows)
    if args.json:
        print(json.dumps({"method": args.method, "preset": args.preset, "units": "percent",
                          "results": rows, "mean": mean}, indent=2))
        return 0
    name_w = max(12, *(len(Path(r["file"]).name) for r in rows))
    head = f"{'file':<{name_w}}  {'type1 %':>8} {'type2 %':>8} {'total %':>8} {'kappa':>7} {'points':>9} {'seconds':>8}"
    print(f"ground method {args.method}" + (f", preset {args.preset}" if args.preset else ""))
    print(head)
    print("-" * len(head))
    for r in rows + [mean]:
        name = Path(r["file"]).name
        print(f"{name:<{name_w}}  {r['type1']:8.2f} {r['type2']:8.2f} {r['total']:8.2f} {r['kappa']:7.4f} "
              f"{r['points']:9d} {r['seconds']:8.2f}")
    return 0


def cmd_classify(args) -> int:
    from pointmill.workers.lasfile import classify_file

    _check_files(args.inputs)
    params, noise = _resolve(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for f in args.inputs:
        src = Path(f)
        dst = out / src.name
        if dst.resolve() == src.resolve():
            from pointmill.catalog.errors import OptionError

            raise OptionError("--out", f"{dst} would overwrite its input")
        info = classify_file(src, dst, args.method, params, noise_params=noise, keep_classes=args.keep_classes)
        print(f"{dst}: {info['points']} points, {info['ground']} ground, {info['noise']} noise "
              f"({info['seconds']:.2f} s)", file=sys.stdout)
    return 0
