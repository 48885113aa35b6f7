"""The check in tests/conftest.py: costly things need their marker (cluster, realdata)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from .conftest import SHARED_DATA


def test_unmarked_test_cannot_start_a_dask_cluster(request, cost_guard):
    from distributed import LocalCluster

    with pytest.raises(RuntimeError, match="starts a Dask cluster .* not marked @pytest.mark.cluster"):
        LocalCluster(n_workers=1, processes=False, dashboard_address=None)
    cost_guard.clear(request.node.nodeid)


def test_unmarked_test_cannot_start_a_subprocess(request, cost_guard):
    with pytest.raises(RuntimeError, match="starts a process .* not marked @pytest.mark.cluster"):
        subprocess.run([sys.executable, "-c", "pass"])
    assert len(cost_guard.recorded(request.node.nodeid)) == 1
    cost_guard.clear(request.node.nodeid)


def test_unmarked_test_cannot_read_shared_data(request, cost_guard):
    with pytest.raises(RuntimeError, match="shared/data.* not marked @pytest.mark.realdata"):
        open(SHARED_DATA / "README.md", "rb")
    cost_guard.clear(request.node.nodeid)


@pytest.mark.cluster
def test_marked_tests_may_and_a_swallowed_violation_still_fails(tmp_path):
    """In a pytest run of its own: the marked tests pass; the unmarked one that catches the error fails."""
    root = tmp_path / "suite"
    (root / "tests").mkdir(parents=True)
    (root / "shared" / "data").mkdir(parents=True)
    (root / "shared" / "data" / "a.txt").write_text("x")
    shutil.copy(Path(__file__).with_name("conftest.py"), root / "tests" / "conftest.py")
    (root / "tests" / "__init__.py").write_text("")
    (root / "pyproject.toml").write_text('[tool.pytest.ini_options]\nmarkers = ["cluster", "realdata", "slow"]\n')
    (root / "tests" / "test_x.py").write_text(textwrap.dedent('''
        import subprocess, sys
        import pytest
        from .conftest import SHARED_DATA

        @pytest.mark.cluster
        def test_marked_process():
            subprocess.run([sys.executable, "-c", "pass"], check=True)

        @pytest.mark.realdata
        def test_marked_read():
            assert open(SHARED_DATA / "a.txt").read() == "x"

        def test_swallowed():
            try:
                open(SHARED_DATA / "a.txt").read()
            except Exception:
                pass
    '''))
    env = {k: v for k, v in os.environ.items() if k != "POINTMILL_SHARED_DATA"}  # its own ../shared/data
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(root / "tests")],
                       capture_output=True, text=True, cwd=root, timeout=120, env=env)
    out = r.stdout + r.stderr
    assert "2 passed, 1 error" in out, out
    assert "test_swallowed opens" in out and "not marked @pytest.mark.realdata" in out
