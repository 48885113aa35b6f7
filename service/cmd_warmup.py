"""``pointmill warmup``: compile every numba kernel once, in this process, into the kernel cache."""
from __future__ import annotations

import json
import sys


def register(sub):
    w = sub.add_parser("warmup", help="compile every numba kernel once into the kernel cache (first run only)",
                       description="Compile every numba kernel once, in one process, so that the workers of "
                                   "later jobs load them from the cache instead of compiling them in parallel.")
    w.add_argument("--check", action="store_true", help="only say whether the cache is warm (exit 0) or cold (1)")
    w.add_argument("--json", action="store_true", help="print the result as JSON")
    w.set_defaults(func=cmd_warmup)


def cmd_warmup(args) -> int:
    from .warmup import cache_dir, cache_is_warm, warm

    if args.check:
        ok = cache_is_warm()
        print(json.dumps({"warm": ok, "cache_dir": cache_dir()}) if args.json
              else f"kernel cache {'warm' if ok else 'cold'}: {cache_dir()}")
        return 0 if ok else 1
    rep = warm(announce=lambda text: print(f"{text}...", file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(rep.to_dict()))
    else:
        print(f"{rep.kernels} kernels ready in {rep.seconds:.1f} s ({rep.compiled} compiled now, the rest from "
              f"the cache) in {rep.cache_dir}")
    return 0
