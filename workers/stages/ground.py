"""The ground stage: one of the ground filters (its method table: :mod:`workers.ground.registry`)."""
from __future__ import annotations

from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
from pydantic import Field, SerializeAsAny, ValidationError, model_serializer, model_validator
from pydantic_core import PydanticCustomError

from .base import Stage
from .registry import register


def _error(loc: str, kind: str, message: str, value) -> ValidationError:
    return ValidationError.from_exception_data("ground", [
        {"type": PydanticCustomError(kind, message), "loc": (loc,), "input": value}])


@register
class GroundStage(Stage):
    """Classify ground (class 2) with ``method``, its parameters from its defaults, then
    ``preset``, then the options given inline (``slope = 0.2`` beside ``method``)."""

    type: ClassVar[str] = "ground"
    description: ClassVar[str] = ("ground classification: smrf (the default), pmf, csf, ptin, auto (smrf following the "
                                  "terrain) or the files' own class 2 (existing), each with validated parameters and presets")
    reads: ClassVar[tuple[str, ...]] = ("noise",)
    split_mode: ClassVar[str] = "points"

    method: str = Field("smrf", description="the ground filter: smrf | pmf | csf | ptin | auto | existing")
    preset: str | None = Field(None, description="parameters for a landscape: urban | rural | forest | steep")
    params: SerializeAsAny[Any] = Field(None, description="the method's parameters (given inline)")

    @model_validator(mode="before")
    @classmethod
    def _resolve(cls, data):
        from pointmill.workers.ground.registry import METHODS, GroundParams, _load_builtin

        if not isinstance(data, dict):
            return data
        data = dict(data)
        method = data.pop("method", "smrf")
        preset = data.pop("preset", None)
        params = data.pop("params", None)
        if isinstance(params, GroundParams) and not data:
            return {"method": method, "preset": preset, "params": params}
        if isinstance(params, GroundParams):
            params = params.model_dump()
        if params is not None:  # parameters given as a table, beside any given inline
            if not isinstance(params, dict):
                raise _error("params", "params", "the method's parameters are options beside 'method'", params)
            data = {**params, **data}
        _load_builtin()
        if not isinstance(method, str) or method not in METHODS:
            raise _error("method", "unknown_method",
                         f"unknown ground method {method!r}; choose one of {sorted(METHODS)}", method)
        m = METHODS[method]
        values: dict[str, Any] = {}
        if preset is not None:
            if not isinstance(preset, str) or preset not in m.presets:
                raise _error("preset", "unknown_preset",
                             f"method {method!r} has no preset {preset!r}; choose one of {sorted(m.presets)}", preset)
            values.update(m.presets[preset])
        values.update(data)
        return {"method": method, "preset": preset, "params": m.params.model_validate(values)}

    @model_serializer(mode="wrap")
    def _with_type(self, handler):
        d = handler(self)
        params = d.pop("params", None) or {}
        return {"type": self.type, **d, **params}

    def neighbourhood(self, cell: float | None = None) -> float:
        return self.params.neighbourhood()

    def binning_cells(self) -> tuple[float, ...]:
        """The method's working cells (``cell``, ``cloth_resolution``, ``seed_cell``: those it has)."""
        out = []
        for name in ("cell", "cloth_resolution", "seed_cell"):
            v = getattr(self.params, name, None)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
                out.append(float(v))
        return tuple(out)

    def canonical(self) -> dict[str, Any]:
        d = self.model_dump(mode="json")
        d.pop("preset", None)  # a preset is a spelling of its parameters
        return d

    @classmethod
    def extra_options(cls) -> list[dict]:
        """Every method's parameters, for :func:`workers.stages.registry.describe`."""
        from pointmill.workers.ground.registry import METHODS, _load_builtin

        _load_builtin()
        out = []
        for name, m in METHODS.items():
            for key, f in m.params.model_fields.items():
                out.append({"name": key, "type": getattr(f.annotation, "__name__", str(f.annotation)),
                            "default": f.get_default(call_default_factory=True), "description": f.description or "",
                            "method": name})
        return out

    def __call__(self, chunk, layers, window):
        """Ground-classify the points within ``window.final`` of the tile (further out the noise
        verdicts are not final); a file's class 2 the filter rejected becomes 1."""
        from pointmill.workers.chunk import CLASS_GROUND, CLASS_NOISE
        from pointmill.workers.ground import classify_ground

        cls = chunk.classification.copy()
        valid = cls != CLASS_NOISE
        ground = np.zeros(len(chunk), bool)
        reach = window.buffer if window.final is None else window.final
        usable = valid & _near_tile(chunk, reach) if reach > 0 else valid
        if usable.any():  # a rule on the chunk's point count would not be local
            g = classify_ground(chunk.x[usable], chunk.y[usable], chunk.z[usable], self.method, self.params,
                                classification=chunk.classification[usable],
                                return_number=chunk.return_number[usable],
                                number_of_returns=chunk.number_of_returns[usable], origin=chunk.origin)
            ground[np.nonzero(usable)[0][g]] = True
        cls[ground] = CLASS_GROUND
        cls[valid & ~ground & (cls == CLASS_GROUND)] = 1  # a file's ground the filter rejected
        return replace(chunk, classification=cls), layers


def _near_tile(chunk, reach: float) -> np.ndarray:
    """Mask of the points within ``reach`` m of the tile (in x and in y)."""
    x0, y0, x1, y1 = chunk.local_tile_bounds
    return (chunk.x >= x0 - reach) & (chunk.x <= x1 + reach) & (chunk.y >= y0 - reach) & (chunk.y <= y1 + reach)
