"""Numba kernels compiled once, in one process, before any worker needs them.

:func:`warm` runs tiny jobs through every stage and option with kernels of its own and writes
a stamp; :func:`cache_is_warm` checks it against numba's index, compiling nothing. DESIGN.md.
"""
from __future__ import annotations

import importlib
import json
import logging
import pkgutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

KERNEL_PACKAGES = ("pointmill.workers", "pointmill.testing")
#: modules without kernels of their own whose import costs: the forkserver's preload loads every cached
#: kernel (1.5 s), which the driver of a job on worker processes never calls
NO_KERNELS = ("pointmill.workers.preload",)
STAMP = "pointmill-warm.json"
_AREA = (500000.0, 5700000.0, 500080.0, 5700080.0)  # one 80 m tile


@dataclass
class WarmupReport:
    kernels: int  # numba kernels in pointmill
    compiled: int  # compiled now (0 when every one came from the cache)
    seconds: float
    cache_dir: str
    jobs: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def kernels() -> list[tuple[str, str, object]]:
    """(module, name, dispatcher) of every module-level numba kernel of pointmill."""
    from numba.core.registry import CPUDispatcher

    out = []
    for pkg in KERNEL_PACKAGES:
        mod = importlib.import_module(pkg)
        for info in pkgutil.walk_packages(mod.__path__, pkg + "."):
            if info.name in NO_KERNELS:
                continue
            m = importlib.import_module(info.name)
            for name, obj in vars(m).items():
                if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == m.__name__:
                    out.append((m.__name__, name, obj))
    return out


def coverage(ks=None) -> tuple[list[str], list[str]]:
    """(kernels compiled in this process, kernels not reached) after a :func:`warm` on a cold cache.

    A kernel that other kernels call is compiled into them, so it counts as reached when one of
    its callers in the same module was compiled (or when numba inlines it).
    """
    ks = kernels() if ks is None else ks
    compiled = {f"{m}.{n}" for m, n, d in ks if d.signatures}
    missing = []
    for m, n, d in ks:
        key = f"{m}.{n}"
        if key in compiled or d.targetoptions.get("inline") == "always":
            continue
        callers = [f"{m2}.{n2}" for m2, n2, d2 in ks
                   if m2 == m and d2 is not d and n in d2.py_func.__code__.co_names]
        if not any(c in compiled for c in callers):
            missing.append(key)
    return sorted(compiled), missing


def _magic():
    from numba.core.registry import cpu_target

    return cpu_target.target_context.codegen().magic_tuple()


def _cached(dispatcher, magic) -> bool:
    """Whether numba's index for ``dispatcher`` holds a fresh entry for this CPU (no compiling)."""
    try:
        index = dispatcher._cache._cache_file._load_index()  # {} when missing or stale
    except Exception:  # noqa: BLE001 - numba internals moved, or no cache: call it cold
        return False
    return any(isinstance(k, tuple) and len(k) > 1 and k[1] == magic for k in index)


def _stamp_path(ks) -> Path | None:
    for _, _, d in ks:
        path = getattr(getattr(d, "_cache", None), "_cache_path", None)
        if path:
            return Path(path) / STAMP
    return None


def cache_dir() -> str:
    """Where numba caches pointmill's kernels (the first kernel package's folder)."""
    p = _stamp_path(kernels())
    return str(p.parent) if p else "?"


def cache_where() -> str:
    """Where numba keeps the cached kernels, in words."""
    import os

    d = os.environ.get("NUMBA_CACHE_DIR")
    return d if d else "the __pycache__ folders beside pointmill's modules"


def cache_is_warm() -> bool:
    """True when a warm-up ran for this code, numba and CPU, and every kernel it cached is still cached.

    Kernels that only other kernels call are compiled into their callers and have no cache
    entry of their own; the stamp written by :func:`warm` lists those that do.
    """
    ks = kernels()
    path = _stamp_path(ks)
    try:
        stamp = json.loads(path.read_text()) if path else None
    except (OSError, ValueError):
        return False
    if not stamp or not stamp.get("cached"):
        return False
    by_name = {f"{m}.{n}": d for m, n, d in ks}
    magic = _magic()
    return all(name in by_name and _cached(by_name[name], magic) for name in stamp["cached"])


def _jobs():
    """The job options that, together, reach every kernel."""
    morph = {"cell": 40.0}
    return [
        ("smrf, noise with the isolated test, morphology from geometry",
         {"ground": {"method": "smrf"}, "noise": {"isolated": True},
          "products": ["dsm", "dtm", "chm", "morphology"], "morphology": {**morph, "use_classes": False}}),
        ("pmf, noise with more than 8 neighbours", {"ground": {"method": "pmf"}, "noise": {"sor_k": 12}}),
        ("csf, tiles in sub-windows (a chunk's files binned once)", {"ground": {"method": "csf"}, "chunk_points": 10_000}),
        ("ptin", {"ground": {"method": "ptin"}}),
        ("existing classes, morphology from classes, DTM from every ground point",
         {"ground": {"method": "existing"}, "dtm": {"thin": 0.0}, "classes": "truth",
          "products": ["dsm", "dtm", "chm", "morphology"], "morphology": {**morph, "use_classes": True}}),
    ]


def warm(*, announce=None) -> WarmupReport:
    """Compile (or load from the cache) every kernel, in this process, by running tiny jobs.

    ``announce(text)`` is called once, when the first kernel actually starts compiling.
    Returns what happened; writes the stamp :func:`cache_is_warm` reads.
    """
    from numba.core import event

    from pointmill.catalog.db import Catalog
    from pointmill.catalog.scan import scan
    from pointmill.testing.synthetic import make_scene, sample_points, write_tiles

    from .job import run_serial
    from .spec import JobSpec

    ks = kernels()
    ours = {id(d) for _, _, d in ks}
    compiled = set()

    class Listener(event.Listener):
        def on_start(self, ev):
            d = (ev.data or {}).get("dispatcher")
            if d is not None and id(d) in ours and id(d) not in compiled:
                if not compiled and announce is not None:
                    announce("compiling kernels (first run only)")
                compiled.add(id(d))

        def on_end(self, ev):
            pass

    t0 = time.perf_counter()
    listener = Listener()
    event.register("numba:compile", listener)
    done = []
    try:
        with tempfile.TemporaryDirectory(prefix="pointmill-warmup-") as tmp:
            root = Path(tmp)
            scene = make_scene(seed=1, bounds=_AREA, kind="urban")
            pts = sample_points(scene, density=6.0, seed=1)
            for classes in ("none", "truth"):
                write_tiles(scene, pts, root / classes, tile=80.0, classes=classes)
                with Catalog(root / f"{classes}.sqlite") as cat:
                    scan(cat, [root / classes])
            for i, (what, options) in enumerate(_jobs()):
                options = dict(options)
                classes = options.pop("classes", "none")
                spec = JobSpec.parse({"catalog": str(root / f"{classes}.sqlite"), "output": str(root / f"w{i}.zarr"),
                                      "crs": "EPSG:25832", "area": list(_AREA), "tile": 80.0, "cell": 1.0,
                                      **options}, source="warm-up")
                run_serial(spec)
                done.append(what)
    finally:
        event.unregister("numba:compile", listener)
    magic = _magic()
    cached = sorted(f"{m}.{n}" for m, n, d in ks if _cached(d, magic))
    path = _stamp_path(ks)
    report = WarmupReport(kernels=len(ks), compiled=len(compiled), seconds=time.perf_counter() - t0,
                          cache_dir=str(path.parent) if path else "?", jobs=done)
    if path is not None:
        try:
            import numba

            from pointmill import __version__

            path.write_text(json.dumps({"pointmill": __version__, "numba": numba.__version__, "cached": cached,
                                        "compiled": report.compiled}, indent=1))
        except OSError as exc:  # a read-only cache: workers will compile on their own
            log.warning("cannot write %s: %s", path, exc)
    return report
