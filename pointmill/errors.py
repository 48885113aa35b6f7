"""Every error pointmill raises on purpose: one root, and each class also inherits the matching
built-in type, so callers can catch either (``except CRSError`` or ``except ValueError``).

Messages name what to fix: the file (``path``), the option (``field``), the job or the output.
The HTTP status of each is decided in one table, ``pointmill.service.api.ERROR_STATUS``.
``SpecError`` (an invalid job spec, every bad field named) lives with the spec model in
``pointmill.service.spec``; the HTTP client's errors in ``pointmill.service.client``.
"""
from __future__ import annotations

__all__ = ["PointmillError", "CatalogError", "UnreadableFileError", "CRSError", "GridError", "OptionError",
           "ServiceError", "JobNotFoundError", "OutputBusyError", "JobStateError", "AuthError", "ScopeError",
           "PayloadTooLargeError", "ScheduleError", "ClusterError"]


class PointmillError(Exception):
    """Root of every error pointmill raises on purpose."""


# -- data: the catalogue, files, CRSs, grids, options --------------------------------------

class CatalogError(PointmillError, ValueError):
    """A problem with the catalogue database or its contents (the message names the catalogue)."""


class UnreadableFileError(PointmillError, OSError):
    """A LiDAR file whose header or points cannot be read; ``path`` names it."""

    def __init__(self, path, reason):
        self.path = str(path)
        self.reason = str(reason)
        super().__init__(f"{self.path}: {self.reason}")

    def __reduce__(self):  # survives pickling back from a Dask worker
        return type(self), (self.path, self.reason)


class CRSError(PointmillError, ValueError):
    """A CRS that is missing, unknown, contradicts the coordinates or cannot be transformed."""


class GridError(PointmillError, ValueError):
    """A grid definition that is not consistent (tile not a multiple of cell...)."""


class OptionError(PointmillError, ValueError):
    """A stage or job option that is invalid. ``field`` names it (dotted path)."""

    def __init__(self, field, message):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")

    def __reduce__(self):
        return type(self), (self.field, self.message)


# -- the service ------------------------------------------------------------------------

class ServiceError(PointmillError):
    """Root of the service's own errors."""


class JobNotFoundError(ServiceError, LookupError):
    def __init__(self, job_id: str):
        self.job_id = job_id
        super().__init__(f"no job {job_id!r}")

    def __reduce__(self):
        return type(self), (self.job_id,)


class OutputBusyError(ServiceError, RuntimeError):
    """Another job that is queued or running writes the same output."""

    def __init__(self, output: str, other: str):
        self.output = output
        self.other = other
        super().__init__(f"output {output} is already being written by job {other}")

    def __reduce__(self):
        return type(self), (self.output, self.other)


class JobStateError(ServiceError, RuntimeError):
    """An operation that the job's state does not allow (cancel a finished job...)."""


class AuthError(ServiceError, PermissionError):
    """Missing or wrong credentials (HTTP 401)."""


class ScopeError(ServiceError, PermissionError):
    """Valid credentials without the scope the operation needs (HTTP 403)."""


class PayloadTooLargeError(ServiceError, ValueError):
    """A request body larger than the service accepts (HTTP 413)."""


class ScheduleError(ServiceError, ValueError):
    """A schedule in the service config that is invalid (bad cron expression, bad job)."""


class ClusterError(ServiceError, RuntimeError):
    """The Dask cluster cannot be reached or was lost."""
