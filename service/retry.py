"""Which failures are worth another attempt. How often and when: ``machine.RetryPolicy``."""
from __future__ import annotations

from pointmill.errors import PointmillError

# deterministic failures: a corrupt file, a bad option, a bug; retrying gives the same answer
NON_RETRYABLE = (PointmillError, ValueError, TypeError, KeyError, IndexError, AttributeError,
                 ZeroDivisionError, NotImplementedError, AssertionError)


def is_retryable(exc: BaseException) -> bool:
    """Transient failures (I/O, memory, lost workers, timeouts) are retried; deterministic
    ones (a corrupt file, a bad option, a bug) are not. An exception may decide for itself
    with a ``retryable`` attribute."""
    flag = getattr(exc, "retryable", None)
    if isinstance(flag, bool):
        return flag
    return not isinstance(exc, NON_RETRYABLE)
