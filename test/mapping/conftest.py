"""Fixtures of the map and rendering tests."""

from __future__ import annotations

import pytest
from box_room import box_map


@pytest.fixture(scope="module")
def boxmap():
    """The box room integrated from an orbit: (map, scene, poses)."""
    return box_map()
