"""The distribution installs one top-level package, ``pointmill``, and nothing else."""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.cluster
def test_wheel_installs_only_the_pointmill_namespace(tmp_path):
    # from a clean copy: an in-tree build reuses build/lib, which may hold packages pyproject no longer lists
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(src)],
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0 and ("Could not find a version" in r.stderr or "No matching distribution" in r.stderr):
        pytest.skip(f"cannot fetch the build backend: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("pointmill-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert tops == {"pointmill"}, tops
    # every package of the source tree is in the wheel (pyproject lists them one by one)
    inits = {f"pointmill/{i.relative_to(ROOT / 'pointmill').as_posix()}" for i in (ROOT / "pointmill").rglob("__init__.py")}
    for top in ("catalog", "workers", "service"):
        inits |= {f"pointmill/{i.relative_to(ROOT).as_posix()}" for i in (ROOT / top).rglob("__init__.py")}
    assert {"pointmill/workers/stages/__init__.py", "pointmill/workers/noise/__init__.py"} <= inits
    assert inits <= set(names), sorted(inits - set(names))
    # the map viewer's page and the vendored JavaScript, with its licences, are package data
    from pointmill.service.viewer import vendored_files

    static = {n.removeprefix("pointmill/service/static/") for n in names if n.startswith("pointmill/service/static/")}
    assert {"viewer/index.html", "viewer/viewer.js", "viewer/viewer.css"} <= static
    assert set(vendored_files()) <= static, set(vendored_files()) - static
    assert {"vendor/maplibre-gl-6.22.0/LICENSE.txt", "vendor/swagger-ui-dist-5.36.0/LICENSE"} <= static
    entry = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "pointmill = pointmill.service.cli:entry" in entry


def test_public_face():
    import pointmill

    assert {"Client", "JobSpec", "run", "open_mosaic"} <= set(pointmill.__all__)
    from pointmill import Client, JobSpec, open_mosaic, run  # noqa: F401

    assert JobSpec.__module__ == "pointmill.service.spec"
    with pytest.raises(AttributeError):
        pointmill.no_such_name  # noqa: B018


def test_no_top_level_modules_leak():
    """Nothing imports the mandated folders as top-level packages."""
    import pointmill.service.cli  # noqa: F401  (imports most of the product)

    leaked = {m for m in sys.modules if m.split(".")[0] in {"catalog", "workers", "service"}}
    assert not leaked, leaked
