"""The ``pointmill`` command line. Each command group lives in its own module that
exposes ``register(subparsers)``; this file only wires them together."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from pointmill.errors import PointmillError

# Modules that add sub-commands; each defines register(subparsers).
COMMAND_MODULES = [
    "pointmill.service.cmd_catalog",
    "pointmill.service.cmd_run",
    "pointmill.service.cmd_ground",
    "pointmill.service.cmd_service",
    "pointmill.service.cmd_export",
    "pointmill.service.cmd_warmup",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pointmill",
        description="Seam-free DSM, DTM, CHM and urban morphology mosaics from airborne LiDAR, on Dask.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for handler in logging.getLogger().handlers:
        handler.setLevel(level)  # dask's loggers run at INFO on their own; show them only with -v
    if args.verbose == 0:
        for name in ("distributed", "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.WARNING)
    try:
        rc = args.func(args)
    except PointmillError as exc:
        print(f"pointmill: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pointmill: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
