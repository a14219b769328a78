"""quadrotor_sim + observation_gate + a tick-driven scripted controller flying straight through a blind box.

The controller follows the lockstep protocol the real downstream nodes use: for step k it waits for
gate tick k; observed=True means pose k is (or will be) on ``pose`` and it waits for it, observed=False
means the step is blind and it answers open loop at once.
"""

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from node_process import node_processes, ros_harness, write_node_params  # noqa: F401  (pytest fixtures)
from std_msgs.msg import String

from blind_planner.geometry.boxes import Box
from blind_planner.nodes.common import STATUS_QOS, STEP_QOS
from blind_planner.topics import CMD_VEL, GATE_TICK, POSE, STATUS
from msg_adapters import decode_json, input_to_twist, pose_to_state, stamp_to_ns

PERIOD_NS = 50_000_000
BLIND = Box.from_bounds([[-1.0, 1.0], [-3.0, 3.0]])
SPEED = 2.0        # m/s along +x1: 0.1 m per step
START = (-5.05, 0.3)


class TickDrivenController:
    """Answers step k once gate tick k (and pose k when observed) are in; records what it saw."""

    def __init__(self, harness):
        node = harness.node
        self.ticks: dict[int, dict] = {}
        self.poses: dict[int, tuple] = {}
        self.answered: dict[int, tuple] = {}
        self.in_flight = 0      # observed ticks that arrived before their pose
        self.pub = node.create_publisher(TwistStamped, CMD_VEL, STEP_QOS)
        node.create_subscription(String, GATE_TICK, self._on_tick, STEP_QOS)
        node.create_subscription(PoseStamped, POSE, self._on_pose, STEP_QOS)

    def _on_tick(self, msg) -> None:
        tick = decode_json(msg, "blind_planner/tick")
        stamp = tick["stamp_ns"]
        if stamp in self.answered:          # a resend: answer the same again
            self.pub.publish(input_to_twist(self.answered[stamp], stamp))
            return
        self.ticks[stamp] = tick
        if tick["observed"] and stamp not in self.poses:
            self.in_flight += 1             # wait for the pose: it is in flight, not blind
            return
        self._answer(stamp)

    def _on_pose(self, msg) -> None:
        x, stamp = pose_to_state(msg, 2)
        self.poses.setdefault(stamp, tuple(x.tolist()))
        if stamp in self.ticks and stamp not in self.answered:
            self._answer(stamp)

    def _answer(self, stamp: int) -> None:
        if self.ticks[stamp]["observed"]:
            y = self.poses[stamp][1]
            u = (SPEED, 0.3 - y)            # closed loop on the measured lateral position
        else:
            u = (SPEED, 0.0)                # blind: open loop
        self.answered[stamp] = u
        self.pub.publish(input_to_twist(u, stamp))


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_pose_stream_stops_at_the_blind_box_and_resumes_after(node_processes, ros_harness, tmp_path):  # noqa: F811
    K = 102
    raw = {"workspace": [[-8, 8], [-8, 8]], "input_bounds": [[-5, 5], [-5, 5]], "dynamics": "single_integrator_2d",
           "blind_regions": [BLIND.bounds()], "start": list(START), "target": [5.0, 0.3],
           "control": {"rate_hz": 20.0}, "sim": {"max_sim_time": K * PERIOD_NS * 1e-9}}
    params = write_node_params(raw, tmp_path / "params")
    node_processes("blind_planner.nodes.observation_gate", params["observation_gate"])
    node_processes("blind_planner.nodes.quadrotor_sim", params["quadrotor_sim"])
    h = ros_harness
    truth = h.record("ground_truth/pose", PoseStamped)
    measured = h.record(POSE, PoseStamped)
    status = h.record(STATUS, String, STATUS_QOS)
    ctl = TickDrivenController(h)
    assert h.spin_until(lambda: K * PERIOD_NS in ctl.answered, 60), f"stuck after {len(ctl.answered)} steps"
    h.spin_for(1.5)  # the gate's rate-limited status

    true_x = {}
    for m in truth:
        x, stamp = pose_to_state(m, 2)
        true_x.setdefault(stamp, x)
    stamps = sorted(true_x)
    assert stamps == [k * PERIOD_NS for k in range(K + 1)]
    blind = [BLIND.contains(true_x[s]) for s in stamps]
    first_blind, last_blind = blind.index(True), len(blind) - 1 - blind[::-1].index(True)
    assert all(blind[first_blind:last_blind + 1]) and sum(blind) == 20   # one contiguous crossing, 2 m / 0.1 m

    # ticks: one per step, observed exactly outside the box
    assert sorted(ctl.ticks) == stamps
    assert [ctl.ticks[s]["observed"] for s in stamps] == [not b for b in blind]
    assert not any(t["dropped"] for t in ctl.ticks.values())
    # measured poses: exactly the observed steps, unchanged, in order; the stream stops at the box edge
    m_stamps = [stamp_to_ns(m.header.stamp) for m in measured]
    assert m_stamps == [s for s, b in zip(stamps, blind) if not b]
    for m in measured:
        x, stamp = pose_to_state(m, 2)
        np.testing.assert_array_equal(x, true_x[stamp])
    before = true_x[stamps[first_blind - 1]][0]
    after = true_x[stamps[last_blind + 1]][0]
    assert -1.0 - 0.1 - 1e-9 < before < -1.0 and 1.0 < after < 1.0 + 0.1 + 1e-9
    assert true_x[stamps[-1]][0] == pytest.approx(START[0] + SPEED * K * PERIOD_NS * 1e-9, abs=1e-9)

    gate = [d for d in (decode_json(m, "blind_planner/status") for m in status) if d["node"] == "observation_gate"]
    assert gate and gate[-1]["blind"] == sum(blind) and gate[-1]["forwarded"] == len(m_stamps)
