"""Test isolation: each test process gets its own ROS domain, localhost discovery and log dir."""

import os
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from blind_planner import ros_env  # noqa: E402

_LEASE = ros_env.domain_id_lease()
_DOMAIN_ID = _LEASE.__enter__()
_LOG_DIR = tempfile.mkdtemp(prefix="blind_planner_test_ros_log_")
os.environ.update(ros_env.isolated_env(_DOMAIN_ID, _LOG_DIR))


def pytest_unconfigure(config):
    try:
        _LEASE.__exit__(None, None, None)
    except Exception:
        pass


@pytest.fixture
def ros_domain_id() -> int:
    """The ROS_DOMAIN_ID this test process owns."""
    return _DOMAIN_ID


@pytest.fixture
def case_study_path() -> Path:
    return ROOT / "config" / "case_study.yaml"
