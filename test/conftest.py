"""Test-wide settings: ROS traffic stays on this host, each run gets its own domain id."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))  # 100..199, one per test run
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("OMP_NUM_THREADS", "2")

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture
def fake_records():
    """Builder of discovery frame records: wall | floor | an object the map is unsure of."""
    from builders import fake_records

    return fake_records


@pytest.fixture
def make_record():
    """Builder of one discovery frame record with features, a rendering and an optional hole."""
    from builders import make_record

    return make_record
