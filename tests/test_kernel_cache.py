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


@pytest.mark.cluster
@pytest.mark.slow
def test_warmup_compiles_every_kernel_once_then_the_cache_is_warm(tmp_path):
    """A fresh cache: cold, then one warm-up compiles every kernel; a second process finds it warm
    and compiles nothing."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    code = ("import json; from pointmill.service.warmup import cache_is_warm, coverage, warm\n"
            "said = []; cold = cache_is_warm(); r = warm(announce=said.append); compiled, missing = coverage()\n"
            "print(json.dumps({'cold_check': cold, 'kernels': r.kernels, 'compiled': r.compiled, 'said': said,"
            " 'in_process': len(compiled), 'missing': missing, 'warm_after': cache_is_warm()}))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    first = json.loads(out.stdout.strip().splitlines()[-1])
    assert first["cold_check"] is False and first["warm_after"] is True
    assert first["missing"] == [] and first["kernels"] >= 50 and first["compiled"] == first["in_process"]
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
