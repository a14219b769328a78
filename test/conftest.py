"""Test isolation: each test process gets its own ROS domain, localhost discovery and log dir.

The log dir is removed when every test passed and kept (its path printed) when one failed."""

import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from blind_planner.run import ros_env  # noqa: E402

_LEASE = ros_env.domain_id_lease()
_DOMAIN_ID = _LEASE.__enter__()
_LOG_DIR = tempfile.mkdtemp(prefix="blind_planner_test_ros_log_")
os.environ.update(ros_env.isolated_env(_DOMAIN_ID, _LOG_DIR))


_EXIT_STATUS = {"value": None}


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS["value"] = int(exitstatus)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if int(exitstatus) != 0:
        terminalreporter.write_line(f"ROS logs of this test process kept in {_LOG_DIR}")


def pytest_unconfigure(config):
    try:
        _LEASE.__exit__(None, None, None)
    except Exception:
        pass
    if _EXIT_STATUS["value"] == 0:
        shutil.rmtree(_LOG_DIR, ignore_errors=True)


@pytest.fixture
def ros_domain_id() -> int:
    """The ROS_DOMAIN_ID this test process owns."""
    return _DOMAIN_ID


@pytest.fixture
def case_study_path() -> Path:
    return ROOT / "config" / "case_study.yaml"


@pytest.fixture(scope="session")
def oracle_world():
    """ci_small with every observed tile given the true linearisation (an oracle identification):
    ``(scenario, abstraction, policy from the start)``, for controller tests without a closed loop."""
    from blind_planner.abstraction.builder import AbstractionBuilder
    from blind_planner.cores.planner import PlannerCore
    from blind_planner.scenario.config import Scenario
    from blind_planner.tools.oracle import identify_with_true_models

    s = Scenario.load("config/ci_small.yaml", ["risk.n_samples=500"])
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics())
    a = b.build(0)
    policy = PlannerCore(s).step(0, s.start, a, True).policy
    return s, a, policy
