"""The service's errors; they live in :mod:`pointmill.errors` (one root for all of pointmill)."""
from pointmill.errors import (AuthError, ClusterError, JobNotFoundError, JobStateError, OutputBusyError,
                              PayloadTooLargeError, PointmillError, ScheduleError, ScopeError, ServiceError)

__all__ = ["AuthError", "ClusterError", "JobNotFoundError", "JobStateError", "OutputBusyError", "PayloadTooLargeError", "PointmillError", "ScheduleError", "ScopeError", "ServiceError"]
