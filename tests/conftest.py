"""Shared fixtures (where the real sample data is) and the check that keeps tests sorted by cost.

Markers (pyproject.toml): ``cluster`` starts a Dask cluster, a Dask client or a process;
``realdata`` reads ../shared/data; ``slow`` takes over ~5 s for another reason. The fast lane
is ``python -m pytest -m "not cluster and not realdata and not slow"``.

The check: while a test (its fixtures included) runs, starting a LocalCluster, a
``distributed.Client``, a subprocess or a multiprocessing process without the ``cluster``
marker, or opening a file under ../shared/data without ``realdata``, raises
:class:`CostMarkerError` on the spot and fails the test at teardown (even if the code under
test swallowed the error). Unmarked tests slower than ~5 s are listed at the end of the run.
"""
from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

import pytest

# ../shared/data beside the checkout; POINTMILL_SHARED_DATA points elsewhere (a git worktree)
SHARED_DATA = Path(os.environ.get("POINTMILL_SHARED_DATA")
                   or Path(__file__).resolve().parents[1].parent / "shared" / "data")
SLOW_S = 5.0

_ROOTS = tuple({str(SHARED_DATA), os.path.realpath(SHARED_DATA)})
_state = {"item": None, "thread": None}
_violations: dict[str, list[str]] = {}
_durations: dict[str, list] = {}  # nodeid -> [seconds, has a cost marker]


def shared(*parts) -> Path:
    """A file of ../shared/data, or skip the test when it is absent (a user's fresh clone)."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real sample data not available: {p}")
    return p


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"real sample data not available: {SHARED_DATA}")
    return SHARED_DATA


class CostMarkerError(RuntimeError):
    """A test did something costly that its markers do not declare."""


def _violation(marker: str, what: str) -> None:
    item = _state["item"]
    if item is None or item.get_closest_marker(marker) is not None:
        return
    if marker == "cluster" and threading.get_ident() != _state["thread"]:
        return  # a thread of a cluster that a marked test left behind, not this test
    msg = f"{item.nodeid} {what} but is not marked @pytest.mark.{marker}"
    _violations.setdefault(item.nodeid, []).append(msg)
    raise CostMarkerError(msg)


def _is_shared(path) -> bool:
    try:
        p = os.fsdecode(os.fspath(path))
    except TypeError:  # a file descriptor
        return False
    if "shared" not in p:
        return False
    p = os.path.abspath(p)
    return any(p == r or p.startswith(r + os.sep) for r in _ROOTS) or \
        os.path.realpath(p).startswith(tuple(r + os.sep for r in _ROOTS))


def _audit(event: str, args) -> None:
    if _state["item"] is None:
        return
    if event == "open":
        if args and _is_shared(args[0]):
            _violation("realdata", f"opens {os.fsdecode(os.fspath(args[0]))} (../shared/data)")
    elif event in ("subprocess.Popen", "os.system", "os.posix_spawn", "os.fork", "os.exec"):
        _violation("cluster", f"starts a process ({event}: {str(args[:2])[:120]})")


def _guard(cls, name: str, what: str) -> None:
    original = getattr(cls, name)
    if getattr(original, "_cost_guarded", False):
        return

    def guarded(*args, **kwargs):
        _violation("cluster", what)
        return original(*args, **kwargs)

    guarded._cost_guarded = True
    guarded.__wrapped__ = original
    setattr(cls, name, guarded)


def pytest_configure(config):
    import multiprocessing.process

    sys.addaudithook(_audit)
    config.pluginmanager.register(_FixtureTeardowns(), "pointmill-fixture-teardowns")
    _guard(multiprocessing.process.BaseProcess, "start", "starts a multiprocessing process")
    try:
        import distributed.client
        import distributed.deploy.spec
    except ImportError:  # pragma: no cover - distributed is a dependency
        return
    _guard(distributed.deploy.spec.SpecCluster, "__init__", "starts a Dask cluster (LocalCluster)")
    _guard(distributed.client.Client, "__init__", "starts a Dask client")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _state["item"], _state["thread"] = item, threading.get_ident()
    try:
        yield
    finally:
        _state["item"] = None


class _FixtureTeardowns:
    """A module or session fixture's teardown (a server stopped) runs inside whichever test happens
    to be the last to use it (under pytest-xdist, whichever ends a process's session): it is the
    fixture's cost, not that test's, so the check pauses for it. A plugin, not a conftest hook:
    pytest asks only root-level plugins about session fixtures."""

    @pytest.hookimpl(hookwrapper=True)
    def pytest_fixture_setup(self, fixturedef, request):
        yield
        if fixturedef.scope != "function":
            def pause():
                _state["item"] = None

            fixturedef.addfinalizer(pause)  # finalizers run last-in first-out: this one just before its teardown


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    if call.when == "teardown":
        problems = _violations.pop(item.nodeid, None)
        rep = outcome.get_result()
        if problems and rep.passed:
            rep.outcome = "failed"
            rep.longrepr = "cost markers:\n  " + "\n  ".join(dict.fromkeys(problems))


@pytest.fixture
def cost_guard():
    """For tests of the check itself: the violations recorded for the running test, clearable."""

    class Guard:
        @staticmethod
        def recorded(request_nodeid: str) -> list[str]:
            return list(_violations.get(request_nodeid, []))

        @staticmethod
        def clear(request_nodeid: str) -> None:
            _violations.pop(request_nodeid, None)

    return Guard()


# The longest files first (sums of their tests' durations in a whole run on the 2-core machine,
# longest first; the rest keep their order): with ``--dist loadfile`` (and
# ``--no-loadscope-reorder``, pyproject.toml) each process takes the next file as it nears the
# end of its last, so the long files start at once, in both processes, and the short ones fill
# the ends (longest processing time first). xdist's own order (files by number of tests) left a
# long file starting last in one process while the other had finished.
LONGEST_FIRST = (
    "tests/test_morphology_sweep.py",
    "tests/test_real_cluster.py",
    "tests/test_newcomer_cli.py",
    "tests/test_schemathesis.py",
    "tests/test_object_store.py",
    "tests/test_broken_inputs.py",
    "tests/test_ground.py",
    "tests/test_kernel_cache.py",
    "tests/test_service_e2e.py",
    "tests/test_noise_prepass.py",
    "tests/test_scratch.py",
    "tests/test_pipeline.py",
    "tests/test_morphology_pipeline.py",
    "tests/test_viewer_browser.py",
    "tests/test_fuzz.py",
    "tests/test_viewer.py",
    "tests/test_unreadable.py",
    "tests/test_modes.py",
    "tests/test_overviews.py",
    "tests/test_mosaic_format.py",
    "tests/test_seams_realdata.py",
    "tests/test_packaging.py",
    "tests/test_buildings.py",
    "tests/test_ground_realdata.py",
    "tests/test_dense_chunk.py",
    "tests/test_realdata_ign.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {f: i for i, f in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable: a file's order kept


def pytest_runtest_logreport(report):
    """Each phase's duration, with the test's cost markers: in the process that reports (the
    controller under pytest-xdist, where the workers' reports arrive, or the only process)."""
    d = _durations.setdefault(report.nodeid, [0.0, False])
    d[0] += report.duration
    d[1] = d[1] or any(m in report.keywords for m in ("slow", "cluster", "realdata"))


def pytest_terminal_summary(terminalreporter):
    slow = [(d, n) for n, (d, marked) in _durations.items() if d > SLOW_S and not marked]
    if slow:
        terminalreporter.write_sep("-", f"unmarked tests over {SLOW_S:g} s (mark them @pytest.mark.slow)")
        for d, n in sorted(slow, reverse=True):
            terminalreporter.write_line(f"{d:6.1f} s  {n}")
