"""No cold-start surprise: kernels cached where numba can write, compiled once by ``pointmill warmup``."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from pointmill._numba import configure


def test_numba_s_own_choice_is_kept_when_it_can_cache():
    env = {}
    assert configure(env, probe=lambda f: True, kernel_folder=lambda: "/site/pointmill/workers/__pycache__",
                     user_folder=lambda: "/home/u/.cache/numba") is None and env == {}
    # a read-only install but a writable home: numba's user-wide folder, nothing to do
    seen = []
    assert configure(env, probe=lambda f: seen.append(f) or f.startswith("/home"),
                     kernel_folder=lambda: "/site/pointmill/workers/__pycache__",
                     user_folder=lambda: "/home/u/.cache/numba") is None and env == {}
    assert seen == ["/site/pointmill/workers/__pycache__", "/home/u/.cache/numba"]


def test_a_private_folder_only_when_numba_could_cache_nowhere():
    env = {}
    got = configure(env, probe=lambda f: False, kernel_folder=lambda: "/ro/workers/__pycache__",
                    user_folder=lambda: "/ro-home/.cache/numba")
    assert got is not None and env == {"NUMBA_CACHE_DIR": got} and "pointmill-numba-" in got
    mine = {"NUMBA_CACHE_DIR": "/data/cache"}
    assert configure(mine, probe=lambda f: False, kernel_folder=lambda: "/ro", user_folder=lambda: "/ro") is None
    assert mine == {"NUMBA_CACHE_DIR": "/data/cache"}


# Copies the cache entries of every kernel but the listed ones into the cache a child process uses
# (NUMBA_CACHE_DIR), then warms up there: what it compiles, what it reaches, what it says.
_PARTIAL_WARM = """
import json, shutil, sys
from pathlib import Path
from pointmill.service.warmup import cache_is_warm, coverage, kernels, warm
src, drop = json.loads(sys.argv[1]), set(json.loads(sys.argv[2]))
for m, n, d in kernels():
    if f"{m}.{n}" in drop or f"{m}.{n}" not in src:
        continue
    dst = Path(d._cache._cache_path)
    dst.mkdir(parents=True, exist_ok=True)
    prefix = d._cache._cache_file._index_name[:-len(".nbi")]
    for f in Path(src[f"{m}.{n}"]).glob(prefix + ".*"):
        shutil.copy2(f, dst / f.name)
said = []; cold = cache_is_warm(); r = warm(announce=said.append); compiled, missing = coverage()
# coverage() follows one call (it is meant for a cold cache, where callees compile with their
# callers); kernels loaded from the cache give their callees no signatures: follow calls to the end
ks = kernels(); reached = set(compiled)
while True:
    more = {f"{m}.{n}" for m, n, d in ks if f"{m}.{n}" not in reached and any(
        f"{m2}.{n2}" in reached and n in d2.py_func.__code__.co_names for m2, n2, d2 in ks if m2 == m and d2 is not d)}
    if not more:
        break
    reached |= more
print(json.dumps({'cold_check': cold, 'kernels': r.kernels, 'compiled': r.compiled, 'said': said,
                  'in_process': len(compiled), 'missing': [k for k in missing if k not in reached],
                  'warm_after': cache_is_warm()}))
"""


@pytest.mark.cluster
def test_warmup_compiles_what_the_cache_lacks_reaches_every_kernel_then_the_cache_is_warm(tmp_path):
    """A cache that lacks some kernels (a fresh clone lacks all of them): cold; one warm-up
    compiles exactly those, reaches every kernel and says so once; a second process finds the
    cache warm and compiles nothing. (Compiling all 65 from nothing costs a minute of CPU; the
    newcomer script, bench/newcomer.sh, times that case from a fresh clone.)"""
    from pointmill.service.warmup import _cached, _magic, kernels, warm

    warm()  # this process's cache holds every kernel (compiling only on a cold checkout)
    magic = _magic()
    ks = kernels()
    src = {f"{m}.{n}": d._cache._cache_path for m, n, d in ks if _cached(d, magic)}
    # three kernels, of three modules, that neither call nor are called by another kernel
    names = {n for _, n, _ in ks}
    called = {name for _, _, d in ks for name in d.py_func.__code__.co_names}
    drop = []
    for m, n, d in ks:
        if (f"{m}.{n}" in src and n not in called and not names & set(d.py_func.__code__.co_names)
                and all(not x.startswith(m + ".") for x in drop)):
            drop.append(f"{m}.{n}")
    drop = drop[:3]
    assert len(drop) == 3 and len(src) >= 50, (drop, len(src))
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    out = subprocess.run([sys.executable, "-c", _PARTIAL_WARM, json.dumps(src), json.dumps(drop)], env=env,
                         capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    first = json.loads(out.stdout.strip().splitlines()[-1])
    assert first["cold_check"] is False and first["warm_after"] is True
    assert first["kernels"] == len(ks) >= 50 and first["compiled"] == len(drop), (first, drop)
    assert first["missing"] == [], first  # every kernel reached (run, or compiled into a caller that ran)
    assert first["said"] == ["compiling kernels (first run only)"]  # what the demo and `pointmill run` print
    again = subprocess.run([sys.executable, "-m", "pointmill.service.cli", "warmup", "--json"], env=env,
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    second = json.loads(again.stdout.strip().splitlines()[-1])
    assert second["compiled"] == 0 and second["kernels"] == first["kernels"]
    check = subprocess.run([sys.executable, "-m", "pointmill.service.cli", "warmup", "--check"], env=env,
                           capture_output=True, text=True, timeout=600)
    assert check.returncode == 0 and "warm" in check.stdout


def test_pointmill_run_warms_a_cold_cache_before_starting_its_workers(monkeypatch, capsys):
    """`pointmill run` on a LocalCluster compiles the kernels once, saying so, before any worker
    starts (each would compile them all); it leaves a remote cluster's workers alone."""
    from pointmill.service import cmd_run, warmup
    from pointmill.service.warmup import WarmupReport

    calls = []

    def fake_warm(*, announce=None):
        calls.append("warm")
        announce("compiling kernels (first run only)")
        return WarmupReport(kernels=55, compiled=55, seconds=40.0, cache_dir="/cache")

    monkeypatch.setattr(warmup, "cache_is_warm", lambda: False)
    monkeypatch.setattr(warmup, "warm", fake_warm)
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/cache")
    cmd_run._warm_if_cold("tcp://elsewhere:8786")
    assert calls == [] and capsys.readouterr().err == ""
    cmd_run._warm_if_cold(None)
    err = capsys.readouterr().err.splitlines()
    assert calls == ["warm"] and err[0] == "compiling kernels (first run only)..."
    assert err[1].startswith("kernels compiled in ") and err[1].endswith(" s and cached in /cache")
    monkeypatch.setattr(warmup, "cache_is_warm", lambda: True)
    cmd_run._warm_if_cold(None)
    assert calls == ["warm"]
