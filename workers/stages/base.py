"""The Stage base: validated options, a neighbourhood in metres, declared layers, a call on a chunk.

A stage is a frozen pydantic model (its fields are its options) whose instances are called
``stage(chunk, layers, window) -> (chunk, layers)`` by the pipeline, in the job's order.
Stages are pure: arrays in, arrays out, no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, model_serializer


@dataclass(frozen=True)
class Layer:
    """One array a stage writes into the mosaic, as the writer, the crop and the overviews read it.

    ``chunk_per_tile`` is the array's shape over one tile (one Zarr chunk): (n, n) on the base
    grid, with any leading dimensions first (``dims``); ``fill`` is its nodata, and what a tile
    without data holds; ``reduction`` is its overview reduction (:mod:`workers.overviews`).
    A base-grid layer is returned by its stage over the whole buffered window and cropped to
    the tile; a layer on another ``grid`` is returned as the tile's cells.
    """

    name: str
    dims: tuple[str, ...]
    dtype: str
    fill: float | int
    chunk_per_tile: tuple[int, ...]
    attrs: dict = field(default_factory=dict)
    grid: str = "base"
    reduction: str = "mean"


@dataclass(frozen=True)
class Grid:
    """A grid of the mosaic other than the base grid: its cell and the coordinates of extra dims."""

    name: str
    cell: float
    chunk: int  # cells per chunk side (one tile)
    extra_coords: dict = field(default_factory=dict)  # dim -> (values, attrs)
    attrs: dict = field(default_factory=dict)


class Stage(BaseModel):
    """Base of every stage. Subclasses set the class variables and override what they need.

    ``type`` names the stage in a job (``[[stages]] type = "..."``) and in the registry;
    ``reads`` names the earlier stages whose results it uses when they run before it (their
    reach chains into the buffer: :mod:`workers.stages.plan`), ``requires`` those of them
    that must.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    type: ClassVar[str] = ""
    description: ClassVar[str] = ""
    reads: ClassVar[tuple[str, ...]] = ()
    requires: ClassVar[tuple[str, ...]] = ()
    #: how a chunk over ``chunk_points`` runs the stage in sub-windows (:func:`workers.pipeline._split_layers`):
    #: "points", on each sub-window's points (it only classifies them, within its neighbourhood);
    #: "rasters", once on the tile, from the sub-windows' highest non-noise returns per cell and their
    #: ground points; "never", it needs the chunk's points at once (a job holding it never splits a chunk)
    split_mode: ClassVar[str] = "never"

    def neighbourhood(self, cell: float) -> float:
        """How far (m, in x and in y) a result of this stage depends on its input, for base cells of ``cell`` m."""
        return 0.0

    def min_buffer(self, cell: float) -> float:
        """The smallest buffer (m) this stage can run with at all, even when a job accepts seams
        (``allow_seams``): 0 unless its kernels need a margin around the tile."""
        return 0.0

    def binning_cells(self) -> tuple[float, ...]:
        """Cells (m) other than the base cell on which the stage bins points (globally aligned): a
        sub-window's side must be a whole multiple of each (:func:`workers.stages.split_quantum`)."""
        return ()

    def outputs(self, layout) -> tuple[Layer, ...]:
        """The layers this stage writes into a mosaic of ``layout`` (a :class:`catalog.grid.MosaicLayout`)."""
        return ()

    @classmethod
    def stores_layers(cls) -> bool:
        """Whether the stage declares layers (can be one of a job's ``products``)."""
        return cls.outputs is not Stage.outputs

    def grids(self, layout) -> tuple[Grid, ...]:
        """Mosaic grids (other than the base grid) that its layers live on."""
        return ()

    def mosaic_attrs(self, layout) -> dict[str, Any]:
        """Attributes this stage adds to the mosaic's root group."""
        return {}

    def check_grid(self, tile: float, cell: float) -> None:
        """Raise :class:`pointmill.errors.OptionError` when the job's grid does not suit the stage."""

    def canonical(self) -> dict[str, Any]:
        """The options that decide what the stage computes (JSON): what makes two jobs the same job."""
        return self.model_dump(mode="json")

    def __call__(self, chunk, layers: dict, window) -> tuple[Any, dict]:
        """Run on ``chunk`` (a :class:`workers.chunk.PointChunk`) and the ``layers`` of the stages before.

        ``window`` is the chunk's :class:`workers.grids.RasterWindow` (origin set), with
        ``final`` (how far beyond the tile this stage's inputs are final) and ``margin`` (how
        far beyond it later stages need its results). Returns the chunk (a new one when
        classes change; never modified in place) and ``layers``, updated in place.
        """
        raise NotImplementedError

    @model_serializer(mode="wrap")
    def _with_type(self, handler):
        return {"type": self.type, **handler(self)}
