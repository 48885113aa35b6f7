"""The one registry of stage types: type name → Stage class, PDAL-style records, duplicates refused."""
from __future__ import annotations

import difflib
import importlib
from typing import Any

from pydantic import ValidationError
from pydantic_core import PydanticCustomError

from pointmill.errors import PointmillError

from .base import Stage

BUILTIN = ("noise", "ground", "dsm", "dtm", "chm", "morphology")  # modules of this package, in pipeline order


class StageRegistryError(PointmillError, ValueError):
    """A stage type registered twice, or a class that is not a Stage."""


_TYPES: dict[str, type[Stage]] = {}
_loaded = False


def register(cls: type[Stage]) -> type[Stage]:
    """Class decorator: add a Stage subclass under its ``type``. A type already registered is refused."""
    if not (isinstance(cls, type) and issubclass(cls, Stage)) or not cls.type:
        raise StageRegistryError(f"{cls!r} is not a Stage subclass with a type")
    old = _TYPES.get(cls.type)
    if old is not None:
        raise StageRegistryError(f"stage type {cls.type!r} is already registered ({old.__module__}.{old.__qualname__}); "
                                 f"{cls.__module__}.{cls.__qualname__} cannot take it")
    _TYPES[cls.type] = cls
    return cls


def unregister(name: str) -> None:
    """Remove a stage type (tests that register their own)."""
    _load_builtin()
    _TYPES.pop(name, None)


def _load_builtin() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        for mod in BUILTIN:
            importlib.import_module(f"pointmill.workers.stages.{mod}")


def stage_types() -> dict[str, type[Stage]]:
    """Every registered type, builtin first (pipeline order), then in registration order."""
    _load_builtin()
    rank = {n: i for i, n in enumerate(BUILTIN)}
    return dict(sorted(_TYPES.items(), key=lambda kv: rank.get(kv[0], len(rank))))


def product_types() -> list[str]:
    """The registered types that store layers (what a job's ``products`` may name)."""
    return [n for n, cls in stage_types().items() if cls.stores_layers()]


def stage_class(name: str) -> type[Stage]:
    types = stage_types()
    if name not in types:
        raise KeyError(name)
    return types[name]


def _error(loc: tuple, kind: str, message: str, value) -> ValidationError:
    return ValidationError.from_exception_data("stage", [
        {"type": PydanticCustomError(kind, message), "loc": loc, "input": value}])


def make_stage(data: Any) -> Stage:
    """A validated stage from ``{"type": ..., option: value, ...}`` (or a Stage, returned as is).

    Raises pydantic's ValidationError, located at the bad option (``("slope",)``), so that a
    job spec reports it as ``stages.1.slope`` or ``ground.slope``.
    """
    if isinstance(data, Stage):
        return data
    if not isinstance(data, dict):
        raise _error((), "stage", f"a stage is a table with a type and its options, not {type(data).__name__}", data)
    data = dict(data)
    name = data.pop("type", None)
    types = stage_types()
    if name is None:
        raise _error(("type",), "missing", f"every stage names its type: one of {list(types)}", data)
    if not isinstance(name, str) or name not in types:
        near = difflib.get_close_matches(str(name), list(types), n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise _error(("type",), "unknown_stage", f"unknown stage type {name!r}{hint} Known: {list(types)}", name)
    return types[name].model_validate(data)


def describe(name: str | None = None) -> dict | list[dict]:
    """PDAL-style records: ``{"name", "description", "reads", "requires", "options": [{"name", "type",
    "default", "description"}]}`` of one stage type, or of all of them."""
    if name is None:
        return [describe(n) for n in stage_types()]
    cls = stage_class(name)
    options = []
    for key, f in cls.model_fields.items():
        default = None if f.is_required() else f.get_default(call_default_factory=True)
        ann = getattr(f.annotation, "__name__", None) or str(f.annotation).replace("typing.", "")
        options.append({"name": key, "type": ann, "default": default, "description": f.description or ""})
    extra = getattr(cls, "extra_options", None)
    if extra is not None:
        options.extend(extra())
    return {"name": cls.type, "description": cls.description, "reads": list(cls.reads),
            "requires": list(cls.requires), "options": options}
