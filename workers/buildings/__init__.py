"""Buildings and vegetation: per-point classes (:mod:`.classify`, on the covariance
features of :mod:`.features`), then building and vegetation rasters (:mod:`.rasters`)."""
from .classify import (
    CANDIDATES,
    OBJECT_CLASSES,
    THRESHOLDS,
    VEG_CLASSES,
    _box_sum,  # noqa: F401 (tests)
    _opening_zone,  # noqa: F401 (tests)
    classify_objects,
    veg_class,
    with_object_classes,
)
from .features import point_features
from .rasters import object_rasters

__all__ = ["classify_objects", "with_object_classes", "point_features", "object_rasters", "veg_class",
           "OBJECT_CLASSES", "VEG_CLASSES", "THRESHOLDS", "CANDIDATES"]
