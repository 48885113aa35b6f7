"""The service's errors; they live in :mod:`pointmill.errors` (one root for all of pointmill)."""
from pointmill.errors import (AuthError, ClusterError, JobNotFoundError, JobStateError, OutputBusyError,  # noqa: F401
                              PayloadTooLargeError, PointmillError, ScheduleError, ScopeError, ServiceError)
