"""The output lock file: created O_EXCL | O_NOFOLLOW, a planted symlink or foreign file refused
with its target untouched, a dead process's lock taken over, the file removed on release."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pointmill.service.errors import OutputBusyError
from pointmill.service.lock import LockFileError, lock_path, output_lock


def test_lock_is_created_held_and_removed(tmp_path):
    out = tmp_path / "m.zarr"
    with output_lock(out) as p:
        assert p == tmp_path / ".m.zarr.lock" and p.read_text() == str(os.getpid())
        assert oct(p.stat().st_mode & 0o777) == "0o600"
        with pytest.raises(OutputBusyError, match=f"process {os.getpid()}"):
            with output_lock(out):
                pass
    assert not lock_path(out).exists()


@pytest.mark.parametrize("dangling", [False, True])
def test_a_planted_symlink_is_refused_and_its_target_untouched(tmp_path, dangling):
    victim = tmp_path / "victim.txt"
    if not dangling:
        victim.write_text("precious\n")
        before = victim.stat()
    lock_path(tmp_path / "m.zarr").symlink_to(victim)
    with pytest.raises(LockFileError, match="is a symlink"):
        with output_lock(tmp_path / "m.zarr"):
            pass
    if dangling:
        assert not victim.exists()  # O_CREAT would have created it
    else:
        assert victim.read_text() == "precious\n" and victim.stat().st_mtime_ns == before.st_mtime_ns
    assert lock_path(tmp_path / "m.zarr").is_symlink()  # left for the operator to look at


def test_a_hard_link_to_another_file_is_refused(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    os.link(victim, lock_path(tmp_path / "m.zarr"))
    with pytest.raises(LockFileError, match="hard link"):
        with output_lock(tmp_path / "m.zarr"):
            pass
    assert victim.read_text() == "precious\n"


def test_a_folder_at_the_lock_path_is_refused(tmp_path):
    lock_path(tmp_path / "m.zarr").mkdir()
    with pytest.raises((LockFileError, IsADirectoryError)):
        with output_lock(tmp_path / "m.zarr"):
            pass


@pytest.mark.cluster  # starts a process
def test_the_lock_file_of_a_dead_process_is_taken_over(tmp_path):
    """SIGKILL leaves the file behind (no unlink) but the kernel dropped its flock."""
    code = (f"import os, signal\nfrom pointmill.service.lock import output_lock\n"
            f"with output_lock({str(tmp_path / 'm.zarr')!r}):\n    os.kill(os.getpid(), signal.SIGKILL)\n")
    p = subprocess.Popen([sys.executable, "-c", code])
    assert p.wait(60) == -9
    stale = lock_path(tmp_path / "m.zarr")
    assert stale.read_text() == str(p.pid)  # the dead holder's file is still there
    with output_lock(tmp_path / "m.zarr") as held:
        assert held.read_text() == str(os.getpid())
    assert not stale.exists()


def test_a_job_with_a_planted_lock_symlink_does_not_run(tmp_path):
    """Through the library's job path: refused before a chunk is submitted."""
    from pointmill.service.jobs import run

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    lock_path(tmp_path / "m.zarr").symlink_to(victim)

    class Prepared:
        total = 0
        report_extras: dict = {}
        record = None

        def tasks(self):
            return iter(())

    from pointmill.service.spec import JobSpec

    spec = JobSpec.parse({"catalog": str(tmp_path / "c.sqlite"), "output": str(tmp_path / "m.zarr"),
                          "crs": "EPSG:25832"})
    with pytest.raises(LockFileError):
        run(spec, prepared=Prepared(), client=object())
    assert victim.read_text() == "precious\n"
