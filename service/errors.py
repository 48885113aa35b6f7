"""Errors of the pointmill service. Each also inherits the matching built-in type; the HTTP
status each maps to is decided in one table, :data:`service.api.ERROR_STATUS`."""
from __future__ import annotations

from pointmill.catalog.errors import PointmillError


class ServiceError(PointmillError):
    """Root of the service's own errors."""


class JobNotFoundError(ServiceError, LookupError):
    def __init__(self, job_id: str):
        self.job_id = job_id
        super().__init__(f"no job {job_id!r}")


class OutputBusyError(ServiceError, RuntimeError):
    """Another job that is queued or running writes the same output."""

    def __init__(self, output: str, other: str):
        self.output = output
        self.other = other
        super().__init__(f"output {output} is already being written by job {other}")


class JobStateError(ServiceError, RuntimeError):
    """An operation that the job's state does not allow (cancel a finished job...)."""


class AuthError(ServiceError, PermissionError):
    """Missing or wrong credentials (HTTP 401)."""


class ScopeError(ServiceError, PermissionError):
    """Valid credentials without the scope the operation needs (HTTP 403)."""


class PayloadTooLargeError(ServiceError, ValueError):
    pass


class ScheduleError(ServiceError, ValueError):
    """A schedule in the service config that is invalid (bad cron expression, bad job)."""


class ClusterError(ServiceError, RuntimeError):
    """The Dask cluster cannot be reached or was lost."""
