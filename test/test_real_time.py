"""Real time under ROS (docs/ARCHITECTURE.md §3 "Real time"): the simulator steps on its wall clock,
the controller commands every period without waiting for the identification → planner chain, and
the run reports its deadline misses and the controller's latency."""

import json
from pathlib import Path

import pytest

from blind_planner.tools import realtime_report

SCENARIO = "config/ci_small.yaml"
pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def real_time_run(tmp_path_factory):
    """One real-time run of ci_small at 1x through the report tool (which also runs the lockstep reference)."""
    base = tmp_path_factory.mktemp("rt")
    report = base / "report.json"
    assert realtime_report.main(["--scenario", SCENARIO, "--factors", "1", "--lambdas", "1", "--out", str(base),
                                 "--json", str(report)]) == 0
    data = json.loads(report.read_text())
    (row,) = data["rows"]
    return Path(row["run"]), row, data


def test_ci_small_succeeds_in_real_time(real_time_run):
    out, row, _ = real_time_run
    assert row["exit_code"] == 0, (out / "logs").exists() and sorted(p.name for p in (out / "logs").iterdir())
    m = json.loads((out / "metrics.json").read_text())
    assert m["result"] == "succeeded" and m["real_time"] is True
    assert set(m["node_exit_codes"].values()) == {0}
    assert m["node_status"]["quadrotor_sim"]["mode"] == "real_time"


def test_the_controller_commanded_every_period_and_the_run_reports_its_deadlines(real_time_run):
    out, row, data = real_time_run
    m = json.loads((out / "metrics.json").read_text())
    steps = m["steps"]
    # how many periods miss depends on the machine's load (docs/PERFORMANCE.md "Real time" has the
    # figures); what is tested is that they are counted and reported, not how many there are
    assert isinstance(m["deadline_misses"], int) and 0 <= m["deadline_misses"] <= steps + 1
    assert f"deadline misses {m['deadline_misses']}" in row["summary"]
    assert (row["deadline_misses"], row["steps"], row["result"]) == (m["deadline_misses"], steps, m["result"])
    assert data["lockstep"]["1.0"]["result"] == "succeeded"      # the reference the report compares with
    lat = m["controller_latency"]
    # the latency status goes out once a second: the last second's periods may not be in it
    assert lat["real_time"] is True and lat["periods"] >= steps - 20 - 5 - lat["skipped"]
    assert 0 < lat["p50_ms"] <= lat["p99_ms"] <= lat["max_ms"]
    # the controller never stopped commanding: a controller that stops leaves every later step without
    # a fresh command (a deadline miss) and nothing on cmd_vel; load alone misses a few percent
    # (docs/PERFORMANCE.md "Real time"). The recorder's count is not one per step: cmd_vel is volatile,
    # samples published while its subscription matches or after the run ends are not recorded, and the
    # answers to the simulator's re-sent step 0 (arming) add commands.
    assert m["deadline_misses"] <= steps // 2
    assert m["messages_received"]["/cmd_vel"] >= steps // 2
