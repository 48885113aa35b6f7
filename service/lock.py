"""An exclusive, process-level lock on an output mosaic.

The service's store refuses two active jobs on one output; this lock extends that to any
two processes (``pointmill run`` next to the service, two shells, two hosts sharing a POSIX
file system that honours ``flock``). It is an ``flock`` on a hidden file beside the mosaic
(``.NAME.zarr.lock``; inside the Zarr folder it would trouble Zarr's listings), holding the
holder's process id. The kernel drops the lock when the process dies, even by SIGKILL, so
a crash never leaves a stale lock behind: the file it leaves is taken over by the next run.

The lock file is created with ``O_CREAT | O_EXCL | O_NOFOLLOW`` and an existing one opened
with ``O_NOFOLLOW``: a symlink planted at its path is refused and its target never opened,
nor is a file that is not a regular file of our own with a single link (a hard link to
another file). A holder removes the file when it is done.
"""
from __future__ import annotations

import errno
import fcntl
import os
import stat
from contextlib import contextmanager
from pathlib import Path

from pointmill.catalog.errors import PointmillError

from .errors import OutputBusyError

_FLAGS = os.O_RDWR | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


class LockFileError(PointmillError, OSError):
    """The lock file's path holds something a lock file must not be (a symlink, another's file)."""


def lock_path(output: str | os.PathLike) -> Path:
    p = Path(output).resolve()
    return p.parent / f".{p.name}.lock"


def _open(path: Path) -> int:
    """A descriptor of the lock file at ``path``: created, or an existing safe one."""
    for _ in range(100):
        try:
            return os.open(path, _FLAGS | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            pass
        try:
            fd = os.open(path, _FLAGS)
        except FileNotFoundError:  # removed between the two opens: try again
            continue
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise LockFileError(f"{path} is a symlink; a lock file never is (remove it): refusing to follow it"
                                    ) from None
            raise
        st = os.fstat(fd)
        what = ("not a regular file" if not stat.S_ISREG(st.st_mode) else
                "a hard link to another file" if st.st_nlink != 1 else
                "another user's file" if st.st_uid != os.geteuid() else None)
        if what:
            os.close(fd)
            raise LockFileError(f"{path} is {what}, not a lock file; refusing to write it (remove it)")
        return fd
    raise LockFileError(f"cannot create {path}: it keeps appearing and vanishing")


@contextmanager
def output_lock(output: str | os.PathLike | None):
    """Hold the lock of ``output`` for the duration; :class:`OutputBusyError` if another process has it,
    :class:`LockFileError` if its path holds a symlink or a foreign file.

    Outputs that are not local paths (object stores), or whose folder does not exist, are not
    locked here: the service's store still guards them.
    """
    if output is None or "://" in str(output) or not lock_path(output).parent.is_dir():
        yield None
        return
    path = lock_path(output)
    while True:
        fd = _open(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            except OSError:
                holder = "?"
            os.close(fd)
            raise OutputBusyError(str(output), f"process {holder}") from None
        # the file we locked must still be the one at the path (its last holder may have removed it)
        try:
            same = os.stat(path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield path
    finally:
        try:
            os.unlink(path)  # while still holding the lock, so no one takes a file about to vanish
        except FileNotFoundError:
            pass
        os.close(fd)  # releases the flock
