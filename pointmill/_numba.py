"""Where numba caches pointmill's kernels when it would have nowhere to cache them.

numba uses the package's ``__pycache__`` or its folder under the user's cache dir; only when
neither is writable (importing a ``cache=True`` kernel then fails) :func:`configure` sets
``NUMBA_CACHE_DIR`` to a private temp folder.
"""
from __future__ import annotations

import logging
import os
import sys
import tempfile

log = logging.getLogger("pointmill")


def writable(folder: str) -> bool:
    """What numba checks: the folder can be created and a file written in it."""
    try:
        os.makedirs(folder, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
        return True
    except OSError:
        return False


def _kernel_folder() -> str | None:
    """The ``__pycache__`` folder numba would use for the workers' kernels, if it is a plain folder."""
    from importlib.util import find_spec

    try:
        spec = find_spec("pointmill.workers")
    except (ImportError, ValueError):
        return None
    locations = list(spec.submodule_search_locations or []) if spec else []
    return os.path.join(locations[0], "__pycache__") if locations else None


def _numba_user_folder() -> str:
    from numba.misc.appdirs import AppDirs

    return AppDirs(appname="numba", appauthor=False).user_cache_dir


def configure(env=None, *, probe=writable, kernel_folder=_kernel_folder, user_folder=_numba_user_folder
              ) -> str | None:
    """Set ``NUMBA_CACHE_DIR`` (in ``env``, default ``os.environ``) when numba could cache nowhere.

    Returns the folder it set, or None when numba's own choice works (or was made by the user).
    """
    env = os.environ if env is None else env
    if env.get("NUMBA_CACHE_DIR"):
        return None
    folder = kernel_folder()
    if folder is None or probe(folder) or probe(user_folder()):
        return None
    uid = os.getuid() if hasattr(os, "getuid") else os.getpid()
    private = os.path.join(tempfile.gettempdir(), f"pointmill-numba-{uid}")
    env["NUMBA_CACHE_DIR"] = private
    if env is os.environ and "numba" in sys.modules:  # numba read its config already
        import numba

        numba.config.CACHE_DIR = private
    log.info("neither %s nor numba's user cache folder is writable: numba kernels are cached in %s", folder, private)
    return private
