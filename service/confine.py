"""Path confinement: the service reads only under its input roots and writes only under its
output roots.

A path is checked after it is resolved (``os.path.realpath``: every symlink of its existing
part followed), so a symlink that points out of a root is caught like an absolute path
outside it. ``..`` components are refused outright, before anything touches the file
system. A refusal is a :class:`~service.spec.SpecError` naming the field (HTTP 422) and
says the same whether the path exists or not. Object-store URLs (``s3://bucket/...``) are
allowed only under a root spelled as a URL prefix.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Iterable, Sequence

from .spec import JobSpec, SpecError


def _is_url(p: str) -> bool:
    return "://" in p


def _norm_root(root: str) -> str:
    if _is_url(root):
        return root.rstrip("/") + "/"
    return os.path.realpath(os.path.expanduser(root))


@dataclass(frozen=True)
class Roots:
    """Where the service may read (``inputs``) and write (``outputs``)."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    @classmethod
    def of(cls, inputs: Iterable[str], outputs: Iterable[str]) -> "Roots":
        return cls(tuple(_norm_root(r) for r in inputs), tuple(_norm_root(r) for r in outputs))

    def check(self, path: str, field: str, *, write: bool = False) -> str:
        """The resolved, absolute ``path`` if it lies under a root, else SpecError naming ``field``.

        A relative path is taken relative to the first root of its kind.
        """
        roots = self.outputs if write else self.inputs
        kind = "output" if write else "input"
        if not isinstance(path, str) or not path or "\x00" in path:
            raise SpecError([(field, "not a usable path")])
        if ".." in PurePosixPath(path.split("://", 1)[-1]).parts:
            raise SpecError([(field, f"'..' is not allowed in paths given to the service ({path!r})")])
        if not roots:
            raise SpecError([(field, f"the service has no {kind} roots configured; it {'writes' if write else 'reads'} "
                                     f"nothing")])
        if _is_url(path):
            url = path.rstrip("/") + "/"
            if any(r.endswith("/") and _is_url(r) and url.startswith(r) for r in roots):
                return path.rstrip("/")
            raise SpecError([(field, self._outside(path, roots, kind))])
        base = next((r for r in roots if not _is_url(r)), None)
        if base is None:
            raise SpecError([(field, self._outside(path, roots, kind))])
        p = path if os.path.isabs(os.path.expanduser(path)) else os.path.join(base, path)
        real = os.path.realpath(os.path.expanduser(p))
        for r in roots:
            if not _is_url(r) and (real == r or real.startswith(r.rstrip(os.sep) + os.sep)):
                return real
        raise SpecError([(field, self._outside(path, roots, kind))])

    @staticmethod
    def _outside(path: str, roots: Sequence[str], kind: str) -> str:
        return (f"{path!r} is not under the service's {kind} roots ({', '.join(roots)}); symlinks are followed "
                f"before the check")

    def inside_inputs(self, path: str) -> bool:
        try:
            self.check(path, "-")
        except SpecError:
            return False
        return True

    # -- a whole job spec -----------------------------------------------------------------
    def confine_spec(self, spec: JobSpec) -> JobSpec:
        """``spec`` with ``catalog``, ``grid_dir`` (inputs) and ``output`` resolved and checked.

        Every refusal is collected, so one 422 names every bad field.
        """
        errors: list[tuple[str, str]] = []
        update = {}
        for field, write in (("catalog", False), ("output", True), ("grid_dir", False)):
            value = getattr(spec, field)
            if value is None:
                continue
            try:
                update[field] = self.check(value, field, write=write)
            except SpecError as exc:
                errors.extend(exc.errors)
        if errors:
            raise SpecError(errors)
        return spec.model_copy(update=update)

    def check_files(self, paths: Iterable[str], field: str = "catalog", show: int = 5) -> None:
        """Refuse (SpecError naming ``field``) a catalogue that lists files outside the input roots."""
        bad = [p for p in paths if not self.inside_inputs(p)]
        if bad:
            more = f" and {len(bad) - show} more" if len(bad) > show else ""
            raise SpecError([(field, f"{len(bad)} file(s) of the catalogue lie outside the service's input roots "
                                     f"({', '.join(self.inputs)}): {', '.join(bad[:show])}{more}")])


def default_root() -> str:
    """The folder ``pointmill serve`` was started in: a laptop's project folder."""
    return str(Path.cwd())
