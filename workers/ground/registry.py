"""Registry of ground filters: name → parameter model, presets, function.

Each filter module registers itself with :func:`register`. A filter is a pure function
``func(x, y, z, params, *, return_number=None, number_of_returns=None, origin=(0, 0)) ->
bool mask`` over float64 local coordinates; ``origin`` is the absolute position of local
(0, 0), and every cell a filter bins points into is ``floor((x + origin) / cell)``, an
integer of the global grid that no chunk sees differently. Parameters are pydantic models that forbid
unknown keys, so a job naming a bad option fails at submission with the option named.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from pointmill.catalog.errors import OptionError


class GroundParams(BaseModel):
    """Base of every ground filter's parameters."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    def neighbourhood(self) -> float:
        """Distance in metres (in x and in y) beyond which a point cannot influence another's class.

        The chunk buffer covers this (after the noise stage's reach, before the DTM's), which
        is what keeps a run in many chunks identical to a run in one.
        """
        raise NotImplementedError


@dataclass(frozen=True)
class GroundMethod:
    name: str
    params: type[GroundParams]
    func: Callable[..., np.ndarray]
    description: str
    reference: str
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)


METHODS: dict[str, GroundMethod] = {}


def register(name: str, params: type[GroundParams], *, description: str, reference: str,
             presets: dict[str, dict[str, Any]] | None = None):
    """Decorator registering a ground filter function under ``name`` (refuses duplicates)."""

    def deco(func):
        if name in METHODS:
            raise ValueError(f"ground method {name!r} is registered twice")
        METHODS[name] = GroundMethod(name, params, func, description, reference, dict(presets or {}))
        return func

    return deco


def resolve(method: str, preset: str | None = None, overrides: dict[str, Any] | None = None,
            *, field_prefix: str = "ground") -> GroundParams:
    """Validated parameters for ``method``: its defaults, then ``preset``, then ``overrides``.

    Raises :class:`OptionError` naming the bad field (e.g. ``ground.slope``).
    """
    _load_builtin()
    if method not in METHODS:
        raise OptionError(f"{field_prefix}.method",
                          f"unknown ground method {method!r}; choose one of {sorted(METHODS)}")
    m = METHODS[method]
    values: dict[str, Any] = {}
    if preset is not None:
        if preset not in m.presets:
            raise OptionError(f"{field_prefix}.preset",
                              f"method {method!r} has no preset {preset!r}; choose one of {sorted(m.presets)}")
        values.update(m.presets[preset])
    values.update(overrides or {})
    try:
        return m.params(**values)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise OptionError(f"{field_prefix}.{loc}", err["msg"]) from None


def classify_ground(x: np.ndarray, y: np.ndarray, z: np.ndarray, method: str, params: GroundParams,
                    **kwargs) -> np.ndarray:
    """Run the registered filter and return a boolean ground mask, one value per point."""
    _load_builtin()
    mask = METHODS[method].func(x, y, z, params, **kwargs)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != x.shape:
        raise RuntimeError(f"ground method {method!r} returned {mask.shape} values for {x.shape} points")
    return mask


_loaded = False


def _load_builtin():
    global _loaded
    if _loaded:
        return
    _loaded = True
    import importlib

    for mod in ("smrf", "pmf", "csf", "ptin", "existing", "auto"):
        importlib.import_module(f"pointmill.workers.ground.{mod}")
