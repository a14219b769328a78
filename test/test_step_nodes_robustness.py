"""The identification, planner and controller nodes log and drop malformed inputs, and keep working."""

import math

import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from node_process import node_processes, ros_harness  # noqa: F401  (pytest fixtures)
from std_msgs.msg import String

from blind_planner.nodes.common import LATCHED_QOS, STEP_QOS
from blind_planner.scenario.config import Scenario, node_parameter_files
from msg_adapters import encode_json, input_to_twist, state_to_pose

pytestmark = pytest.mark.ros

BAD_STRINGS = [
    String(data="{not json"),
    # Hostile documents (issue 13 item 2): deep nesting used to raise RecursionError, 1e999 read as inf.
    String(data="[" * 100_000),
    String(data='{"schema": "blind_planner/tick", "version": 1, "data": {"stamp_ns": 0, "observed": true, '
                '"abstraction_version": 0, "excitation_u": [1e999, 0.0], "policy_version": 0}}'),
    String(data='{"schema": "blind_planner/tick", "version": 99, "data": {}}'),
    String(data='{"schema": "blind_planner/tick", "version": 1, "data": {"observed": true}}'),
    String(data='{"schema": "blind_planner/tick", "version": 1, "data": {"stamp_ns": "zero"}}'),
    String(data='{"schema": "blind_planner/abstraction", "version": 1, "data": {"tiles": 3}}'),
    # Well-formed ticks with wrong-typed fields: a string "false" must not read as True.
    String(data='{"schema": "blind_planner/tick", "version": 1, "data": {"stamp_ns": 0, "observed": "false", '
                '"abstraction_version": 0, "excitation_u": null, "policy_version": 0}}'),
    String(data='{"schema": "blind_planner/tick", "version": 1, "data": {"stamp_ns": 0, "observed": true, '
                '"abstraction_version": "x", "excitation_u": "abc", "policy_version": -1}}'),
    String(data='{"schema": "blind_planner/tick", "version": 1, "data": {"stamp_ns": 0, "observed": true, '
                '"abstraction_version": 0, "excitation_u": [1.0], "policy_version": 0}}'),
]


def _nan_pose() -> PoseStamped:
    msg = state_to_pose([0.5, 3.0], 0)
    msg.pose.position.x = math.nan
    return msg


N = len(BAD_STRINGS)


# Rejections each node must log per per-step topic (latched topics keep only their last message, and
# the last typed tick cases are valid where a node does not need those fields).
@pytest.mark.parametrize("node, topics, expected", [
    ("identification", ["blind_planner/gate_tick", "pose", "cmd_vel"],
     {"blind_planner/gate_tick": N - 2, "pose": 2, "cmd_vel": 1}),
    ("ssp_planner", ["blind_planner/identification_tick", "pose", "blind_planner/abstraction", "goal_pose"],
     {"blind_planner/identification_tick": N - 1, "pose": 2}),
    ("controller", ["blind_planner/identification_tick", "blind_planner/planner_tick", "pose",
                    "blind_planner/abstraction", "blind_planner/policy"],
     {"blind_planner/identification_tick": N, "blind_planner/planner_tick": N - 2, "pose": 2}),
])
def test_node_survives_malformed_messages(node, topics, expected, node_processes, ros_harness,  # noqa: F811
                                          tmp_path):
    params = node_parameter_files(Scenario.load("config/ci_small.yaml", ["risk.n_samples=200"]), tmp_path)
    proc = node_processes(f"blind_planner.nodes.{node}", params[node])
    h = ros_harness
    pubs = {}
    for t in topics:
        if t in ("pose", "goal_pose"):
            pubs[t] = h.node.create_publisher(PoseStamped, t, LATCHED_QOS if t == "goal_pose" else STEP_QOS)
        elif t == "cmd_vel":
            pubs[t] = h.node.create_publisher(TwistStamped, t, STEP_QOS)
        else:
            pubs[t] = h.node.create_publisher(String, t, LATCHED_QOS if t.endswith(("abstraction", "policy"))
                                              else STEP_QOS)
    assert h.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), 30.0)
    h.spin_for(0.5)
    for t, pub in pubs.items():
        if t in ("pose", "goal_pose"):
            pub.publish(_nan_pose())
            bad_frame = state_to_pose([0.5, 3.0], 0, frame_id="odom")
            pub.publish(bad_frame)
        elif t == "cmd_vel":
            msg = input_to_twist([1.0, 1.0], 0)
            msg.twist.linear.x = math.inf
            pub.publish(msg)
        else:
            for bad in BAD_STRINGS:
                pub.publish(bad)
    # delivery takes its time under load (reliable UDP, 100 kB documents): wait for the log lines
    def logged() -> bool:
        out = proc.output()
        return all(out.count(f"[{topic}]") >= count for topic, count in expected.items())
    h.spin_until(logged, 30.0)
    assert proc.alive(), proc.output()
    out = proc.output()
    for topic, count in expected.items():
        assert out.count(f"[{topic}]") >= count, (topic, out)
    assert "levels deep" in out and "out of the float range" in out, out
    # Still working: a valid gate tick + pose drives the identification node to its own tick.
    if node == "identification":
        ticks = h.record("blind_planner/identification_tick", String)
        assert h.wait_matched(["blind_planner/identification_tick"], 30.0)
        # well-formed gate ticks whose stamp is no step of the run (off the grid, wall-clock time) are
        # bad ticks too: a real-time joiner would give up every step before one it kept
        for stamp in (1, 1_765_000_000 * 10**9):
            pubs["blind_planner/gate_tick"].publish(encode_json("blind_planner/tick", {
                "node": "observation_gate", "stamp_ns": stamp, "observed": True, "dropped": False}))
        pubs["pose"].publish(state_to_pose([0.5, 3.0], 0))
        pubs["blind_planner/gate_tick"].publish(encode_json("blind_planner/tick", {
            "node": "observation_gate", "stamp_ns": 0, "observed": True, "dropped": False}))
        assert h.spin_until(lambda: len(ticks) >= 1, 60.0), proc.output()
        assert h.spin_until(lambda: "is not a multiple of the step period" in proc.output()
                            and "after the run's last step" in proc.output(), 30.0), proc.output()[-3000:]
    assert proc.alive()


def test_planner_node_accepts_and_rejects_goals(node_processes, ros_harness, tmp_path):  # noqa: F811
    import json

    params = node_parameter_files(Scenario.load("config/ci_small.yaml", ["risk.n_samples=200"]), tmp_path)
    proc = node_processes("blind_planner.nodes.ssp_planner", params["ssp_planner"])
    h = ros_harness
    statuses = h.record("blind_planner/status", String)
    goal_pub = h.node.create_publisher(PoseStamped, "goal_pose", LATCHED_QOS)
    assert h.spin_until(lambda: goal_pub.get_subscription_count() >= 1, 30.0)
    assert h.wait_matched(["blind_planner/status"], 30.0)

    def events():
        return [json.loads(m.data)["data"] for m in statuses]

    for goal in ([9.0, 0.0], [0.5, 0.0], [-3.0, -2.5]):       # outside, blind, valid
        goal_pub.publish(state_to_pose(goal, 0))
        n = len(events())
        assert h.spin_until(lambda n=n: len(events()) > n, 20.0), proc.output()
    # RViz's "2D Goal Pose" and a default ros2 topic pub are volatile publishers: they must reach the planner
    # too, and a goal stamped ahead of time holds from its step.
    volatile_pub = h.node.create_publisher(PoseStamped, "goal_pose", 10)
    assert h.spin_until(lambda: volatile_pub.get_subscription_count() >= 1, 30.0)
    n = len(events())
    volatile_pub.publish(state_to_pose([-2.5, -2.0], 2_000_000_000))
    assert h.spin_until(lambda: len(events()) > n, 20.0), proc.output()
    # The first goal again (a new message with the same content, as `ros2 topic pub` sends), and a goal
    # stamped with wall-clock time as RViz does: both are heard, the latter read as unset.
    for pub, goal, stamp in ((goal_pub, [-3.0, -2.5], 0), (volatile_pub, [-2.0, -2.0], 1_765_000_000 * 10**9)):
        n = len(events())
        pub.publish(state_to_pose(goal, stamp))
        assert h.spin_until(lambda n=n: len(events()) > n, 20.0), proc.output()
    h.spin_for(1.0)   # a second delivery of a latched goal (it reaches both subscriptions) would show here
    kinds = [(e.get("event"), e.get("goal")) for e in events()]
    assert kinds[0][0] == "goal_rejected" and kinds[1][0] == "goal_rejected"
    assert kinds[2] == ("goal_accepted", [-3.0, -2.5]) and events()[2]["stamp_ns"] == 0
    assert kinds[3] == ("goal_accepted", [-2.5, -2.0]) and events()[3]["stamp_ns"] == 2_000_000_000
    assert kinds[4] == ("goal_accepted", [-3.0, -2.5])
    assert kinds[5] == ("goal_accepted", [-2.0, -2.0]) and events()[5]["wall_clock"] is True
    assert events()[5]["stamp_ns"] == 0 and events()[5]["level"] == "warn"
    assert len(kinds) == 6, kinds
    assert "outside the workspace" in events()[0]["reason"] and "blind region" in events()[1]["reason"]
    assert proc.alive()
