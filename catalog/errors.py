"""The catalogue's errors; they live in :mod:`pointmill.errors` (one root for all of pointmill)."""
from pointmill.errors import (CatalogError, CRSError, GridError, OptionError, PointmillError,  # noqa: F401
                              UnreadableFileError)
