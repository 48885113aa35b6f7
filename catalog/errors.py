"""The catalogue's errors; they live in :mod:`pointmill.errors` (one root for all of pointmill)."""
from pointmill.errors import (CatalogError, CRSError, GridError, OptionError, PointmillError,
                              UnreadableFileError)

__all__ = ["CatalogError", "CRSError", "GridError", "OptionError", "PointmillError", "UnreadableFileError"]
