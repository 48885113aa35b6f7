"""Urban morphology on a coarse grid: options (:mod:`.params`), the per-tile layers
(:mod:`.tile`: λp, λf(θ), heights, walls, vegetation) and roughness (:mod:`.roughness`)."""
from .params import (
    LAYERS_2D,
    LAYERS_DIR,
    WIND_CONVENTION,
    MorphologyParams,
    attributes,
    buffer_cells_needed,
    directions,
    fit_cells,
    wind_vectors,
)
from .roughness import kanda, macdonald
from .tile import tile_morphology

__all__ = ["MorphologyParams", "WIND_CONVENTION", "directions", "buffer_cells_needed", "fit_cells", "wind_vectors",
           "tile_morphology", "macdonald", "kanda", "attributes", "LAYERS_2D", "LAYERS_DIR"]
