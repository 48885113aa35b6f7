"""The ``pointmill`` command line. Each command group lives in its own module that
exposes ``register(subparsers)``; this file only wires them together, and turns errors
into one line on stderr (the traceback only with ``-v``)."""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import traceback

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

VERBOSE_HELP = "more log output, and the traceback of an error (-vv: debug)"


def version() -> str:
    try:
        from importlib.metadata import version as dist_version

        return dist_version("pointmill")
    except Exception:  # noqa: BLE001 - not installed: the package's own
        from pointmill import __version__

        return __version__


def leaf_parsers(parser: argparse.ArgumentParser):
    """Every parser below ``parser`` that runs a command (no sub-commands of its own)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield parser
        return
    seen = set()
    for action in subs:
        for p in action.choices.values():
            if id(p) not in seen:
                seen.add(id(p))
                yield from leaf_parsers(p)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pointmill",
        description="Seam-free DSM, DTM, CHM and urban morphology mosaics from airborne LiDAR, on Dask.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help=VERBOSE_HELP)
    parser.add_argument("--version", action="version", version=f"pointmill {version()}",
                        help="print pointmill's version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for leaf in leaf_parsers(parser):  # -v after the sub-command too: pointmill run job.toml -v
        if leaf is not parser:
            leaf.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS, help=VERBOSE_HELP)
    return parser


def _quiet_stdout() -> None:
    """After a BrokenPipeError: point stdout at /dev/null so that Python's exit flush is silent."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # pytest's capture has no file descriptor
        pass


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    verbose = int(getattr(args, "verbose", 0) or 0)
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for handler in logging.getLogger().handlers:
        handler.setLevel(level)  # dask's loggers run at INFO on their own; show them only with -v
    if verbose == 0:
        for name in ("distributed", "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.WARNING)
    try:
        rc = args.func(args)
    except BrokenPipeError:  # pointmill jobs | head: the reader has what it wanted
        _quiet_stdout()
        return 0
    except KeyboardInterrupt:
        print("pointmill: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - every error becomes one line; the traceback with -v
        if verbose:
            traceback.print_exc()
        print(f"pointmill: error: {describe(exc)}", file=sys.stderr)
        if not isinstance(exc, (PointmillError, OSError)) and not verbose:
            print("pointmill: this looks like a bug in pointmill; run the command again with -v for the "
                  "traceback and report it", file=sys.stderr)
        return 2 if isinstance(exc, (PointmillError, OSError)) else 1
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_stdout()
    return int(rc or 0)


def describe(exc: BaseException) -> str:
    """One line (or, for a job spec, one line per bad field) saying what is wrong."""
    errors = getattr(exc, "errors", None)
    if isinstance(exc, PointmillError) and isinstance(errors, list) and errors:  # a SpecError: every field
        source = getattr(exc, "source", None)
        where = f"{source}: " if source and source != "command line" else ""
        hint = getattr(exc, "hint", None)
        hint = f"\n  {hint}" if hint else ""
        if len(errors) == 1:
            f, m = errors[0]
            return f"{where}{f}: {m}{hint}"
        lines = "\n".join(f"  {f}: {m}" for f, m in errors)
        return f"{where}{len(errors)} problems, all found before any work started:\n{lines}{hint}"
    if isinstance(exc, PointmillError):
        return str(exc)
    if isinstance(exc, FileNotFoundError):
        return f"no such file or folder: {exc.filename}" if exc.filename else str(exc)
    if isinstance(exc, IsADirectoryError):
        return f"{exc.filename} is a folder; a file is needed here" if exc.filename else str(exc)
    if isinstance(exc, NotADirectoryError):
        return f"{exc.filename}: a part of this path is a file, not a folder" if exc.filename else str(exc)
    if isinstance(exc, PermissionError):
        return f"permission denied: {exc.filename}" if exc.filename else str(exc)
    if isinstance(exc, OSError):
        return f"{exc.strerror or exc}: {exc.filename}" if exc.filename else str(exc)
    return f"{type(exc).__name__}: {exc}"


def entry() -> None:
    """The ``pointmill`` program: :func:`main`, then a fast exit. Once every exit handler has run
    and the output is flushed, the interpreter's own teardown (about 1.7 s after a job, freeing
    numba's, LLVM's and Dask's objects one by one) does nothing a user needs, so it is skipped."""
    import atexit
    import os

    rc = main()
    try:
        atexit._run_exitfuncs()  # logging's flush, Dask's and multiprocessing's cleanups
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:
        _quiet_stdout()
    except BaseException:  # noqa: BLE001 - anything odd: let the interpreter exit the slow way
        sys.exit(rc)
    os._exit(rc)


if __name__ == "__main__":
    entry()
