"""The real test data in ../shared/data (real RGB-D frames with poses, a ScanNet export sample): tests that
need it skip with the reason where it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("SCIM_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_path(rel: str) -> Path:
    """Path in ../shared/data, or skip the test with the reason when it is absent."""
    p = SHARED_DATA / rel
    if not p.exists():
        pytest.skip(f"shared test data {p} is absent")
    return p
