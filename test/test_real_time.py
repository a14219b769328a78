"""Real time under ROS (docs/ARCHITECTURE.md §3 "Real time"): the simulator steps on its wall clock,
the controller commands every period without waiting for the identification → planner chain, and
the run reports its deadline misses and the controller's latency."""

import io
import json
import sys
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


#: A planner whose identification_tick subscription matches late: the wrapper creates it ``sys.argv[1]``
#: seconds after the node on the node's clock (sim time, ``use_sim_time``: seconds of flight after
#: arming), as a discovery that completes late for that one topic would.
LATE_TICKS_PLANNER = """
import sys
from blind_planner.nodes import ssp_planner
delay = float(sys.argv.pop(1))
create = ssp_planner.SspPlanner.create_subscription

def create_late(self, msg_type, topic, callback, qos, **kw):
    if topic != ssp_planner.IDENTIFICATION_TICK:
        return create(self, msg_type, topic, callback, qos, **kw)
    def later():
        timer.cancel()
        create(self, msg_type, topic, callback, qos, **kw)
    timer = self.create_timer(delay, later)

ssp_planner.SspPlanner.create_subscription = create_late
raise SystemExit(ssp_planner.main())
"""


def test_a_planner_whose_tick_subscription_matches_late_gives_the_missed_steps_up(tmp_path):
    """Real time does not re-send: identification ticks sent before the planner's subscription matched
    are gone. The planner gives those steps up as lost (counted, logged) and plans from the ticks that
    come, instead of waiting for step 0 for ever (the controller then holds until the run times out)."""
    from blind_planner.run import orchestrator
    from blind_planner.scenario.config import Scenario

    scenario = Scenario.load(SCENARIO, ["sim.lockstep=false", "sim.real_time_factor=1"])
    out = tmp_path / "late"
    argv = [sys.executable, "-c", LATE_TICKS_PLANNER, "4", "--ros-args", "--params-file",
            str(out / "ssp_planner.params.yaml")]
    outcome = orchestrator.run(scenario, out, launcher="module", handle_signals=False, wall_limit_s=120,
                               command_overrides={"ssp_planner": argv}, err=io.StringIO())
    log = (out / "logs" / "ssp_planner.log").read_text()
    assert outcome.result.value == "succeeded", (outcome.metrics["failure_reason"], log[-2000:])
    assert outcome.metrics["step_latency"]["ssp_planner"]["lost_steps"] >= 10, log[-2000:]
    assert "lost (their inputs never arrived" in log
    assert "lost_steps" in outcome.metrics["step_latency"]["identification"]   # reported (0 unless a match was late)
