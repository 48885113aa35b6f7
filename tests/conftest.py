"""Shared fixtures: where the real sample data is, and small synthetic scenes with truth."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

# ../shared/data beside the checkout; POINTMILL_SHARED_DATA points elsewhere (a git worktree)
SHARED_DATA = Path(os.environ.get("POINTMILL_SHARED_DATA")
                   or Path(__file__).resolve().parents[1].parent / "shared" / "data")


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
