"""One error root: every pointmill error also inherits a built-in type, pickles back from a
worker intact, and maps to an HTTP status in the one table (service.api.ERROR_STATUS)."""
from __future__ import annotations

import importlib
import pickle
import pkgutil

import pytest

import pointmill
import pointmill.errors as E

ROOTS = {"PointmillError", "ServiceError", "APIError"}  # abstract roots; everything under them is concrete
SAMPLES = {
    E.CatalogError: ("catalogue c.sqlite holds no usable file",),
    E.UnreadableFileError: ("/data/a.laz", "corrupt LAZ: chunk table offset -3 outside the file"),
    E.CRSError: ("not a CRS PROJ understands: 'EPSG:0'",),
    E.GridError: ("tile 500 is not a multiple of cell 0.3",),
    E.OptionError: ("ground.slope", "must be > 0"),
    E.JobNotFoundError: ("abc",),
    E.OutputBusyError: ("/out/city.zarr", "j42"),
    E.JobStateError: ("job j1 already succeeded",),
    E.AuthError: ("invalid token",),
    E.ScopeError: ("lacks the 'submit' scope",),
    E.PayloadTooLargeError: ("body of 20 MB",),
    E.ScheduleError: ("schedules.0.cron: bad cron expression",),
    E.ClusterError: ("cannot reach the Dask scheduler tcp://x:8786",),
}


def _all_error_classes():
    for pkg in ("pointmill.catalog", "pointmill.workers", "pointmill.service"):
        mod = importlib.import_module(pkg)
        for info in pkgutil.walk_packages(mod.__path__, pkg + "."):
            importlib.import_module(info.name)
    seen, todo = set(), [E.PointmillError]
    while todo:
        cls = todo.pop()
        for sub in cls.__subclasses__():
            if sub not in seen and sub.__module__.startswith("pointmill"):
                seen.add(sub)
                todo.append(sub)
    return seen


def test_every_error_also_inherits_a_builtin_type():
    classes = _all_error_classes()
    assert set(SAMPLES) <= classes and len(classes) >= len(SAMPLES) + 8  # + SpecError and the client's
    generic = {Exception, BaseException, object}
    for cls in classes:
        if cls.__name__ in ROOTS:
            continue
        builtins = [b for b in cls.__mro__ if b.__module__ == "builtins" and b not in generic]
        assert builtins, f"{cls.__module__}.{cls.__name__} inherits no built-in exception type"


def test_the_catalogue_and_service_paths_are_the_same_classes():
    from pointmill.catalog import errors as ce
    from pointmill.service import errors as se

    assert ce.CatalogError is E.CatalogError and ce.UnreadableFileError is E.UnreadableFileError
    assert se.ClusterError is E.ClusterError and se.PointmillError is E.PointmillError is pointmill.errors.PointmillError
    assert issubclass(E.CatalogError, ValueError) and issubclass(E.UnreadableFileError, OSError)


@pytest.mark.parametrize("cls", list(SAMPLES), ids=lambda c: c.__name__)
def test_errors_pickle_intact_and_map_to_a_status(cls):
    from pointmill.service.api import status_for

    exc = cls(*SAMPLES[cls])
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is cls and str(back) == str(exc) and vars(back) == vars(exc)
    assert 400 <= status_for(exc) < 600 and status_for(exc) != 500
    if cls is E.UnreadableFileError:
        assert back.path == "/data/a.laz" and str(back).startswith("/data/a.laz: ")
    if cls is E.OptionError:
        assert back.field == "ground.slope" and str(back) == "ground.slope: must be > 0"


def test_status_table_keeps_its_codes():
    from pointmill.service.api import status_for
    from pointmill.service.spec import SpecError

    expected = {SpecError([("cell", "bad")]): 422, E.OptionError("noise.k", "x"): 422, E.AuthError("x"): 401,
                E.ScopeError("x"): 403, E.JobNotFoundError("j"): 404, E.OutputBusyError("o", "j"): 409,
                E.JobStateError("x"): 409, E.PayloadTooLargeError("x"): 413, E.ClusterError("x"): 503,
                E.CatalogError("x"): 400, E.UnreadableFileError("f", "r"): 400, E.CRSError("x"): 400}
    assert {type(e).__name__: status_for(e) for e in expected} == {type(e).__name__: c for e, c in expected.items()}
