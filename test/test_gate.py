"""Observation gate: the ROS-free core, and the node's pose / tick streams."""

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from node_process import node_processes, ros_harness, write_node_params  # noqa: F401  (pytest fixtures)
from std_msgs.msg import String

from blind_planner.cores.gate import GateCore
from blind_planner.geometry.boxes import Box
from blind_planner.nodes.common import STATUS_QOS, STEP_QOS
from msg_adapters import decode_json, pose_to_state, stamp_to_ns, state_to_pose

A = Box.from_bounds([[-2, 0], [-1, 1]])
B = Box.from_bounds([[0, 2], [-1, 1]])      # touches A along x1 = 0
C = Box.from_bounds([[6, 8], [4, 8]])       # touches the workspace [-8, 8]^2 at x1 = 8 and x2 = 8
BOXES = [A, B, C]
UP = math.nextafter

#: (point, blind?) covering interiors, faces, shared faces, corners and points just outside.
CASES = [
    ((-5.0, -5.0), False),
    ((-1.0, 0.0), True),
    ((0.0, 0.0), True),                     # shared face of A and B
    ((0.0, 1.0), True),                     # shared corner edge of A and B
    ((1.0, 0.5), True),
    ((2.0, 1.0), True),                     # corner of B
    ((UP(2.0, 3.0), 0.0), False),           # just outside B
    ((0.0, UP(1.0, 2.0)), False),           # just above the A/B seam
    ((-2.0, -1.0), True),                   # corner of A
    ((8.0, 8.0), True),                     # C's corner on the workspace corner
    ((7.0, 8.0), True),                     # C's face on the workspace boundary
    ((8.0, UP(4.0, 0.0)), False),           # workspace boundary just below C
    ((UP(6.0, 0.0), 5.0), False),           # just left of C
    ((-8.0, -8.0), False),                  # workspace corner, observed
    ((8.5, 8.5), False),                    # outside the workspace: the gate still forwards it
]


# ---------------------------------------------------------------------------------------------
# core
# ---------------------------------------------------------------------------------------------

def test_core_blind_boxes_are_closed_and_observed_poses_unchanged():
    gate = GateCore(BOXES)
    for x, blind in CASES:
        observed, x_out, dropped = gate.filter(x)
        assert observed is (not blind), x
        assert not dropped
        if blind:
            assert x_out is None
        else:
            assert x_out.tolist() == list(x)   # bit-identical
    n_blind = sum(b for _, b in CASES)
    assert gate.counters() == {"forwarded": len(CASES) - n_blind, "dropped": 0, "noisy": 0, "blind": n_blind}


def test_core_without_blind_boxes_forwards_everything():
    gate = GateCore([])
    assert all(gate.filter(x).observed for x, _ in CASES)


def test_core_noise_and_drops_only_in_observed_regions_and_seeded():
    points = np.random.default_rng(1).uniform(-8, 8, (4000, 2))
    gate = GateCore(BOXES, noise_std=0.1, drop_probability=0.25, seed=5)
    decisions = [gate.filter(p) for p in points]
    blind = np.array([any(b.contains(p) for b in BOXES) for p in points])
    assert not any(d.observed or d.dropped for d, bl in zip(decisions, blind) if bl)
    obs = [d for d, bl in zip(decisions, blind) if not bl]
    drop_rate = np.mean([d.dropped for d in obs])
    assert abs(drop_rate - 0.25) < 0.03
    errors = np.array([d.x_out - p for d, p, bl in zip(decisions, points, blind) if not bl and d.observed])
    assert abs(errors.std() - 0.1) < 0.01 and abs(errors.mean()) < 0.01
    assert gate.noisy == gate.forwarded == len(errors) and gate.dropped + gate.forwarded == len(obs)
    twin = GateCore(BOXES, noise_std=0.1, drop_probability=0.25, seed=5)
    other = GateCore(BOXES, noise_std=0.1, drop_probability=0.25, seed=6)
    same = different = 0
    for p, d in zip(points[:200], decisions):
        t, o = twin.filter(p), other.filter(p)
        assert (t.observed, t.dropped) == (d.observed, d.dropped)
        if d.observed:
            assert np.array_equal(t.x_out, d.x_out)  # same seed: bit-identical noise
            same += 1
        different += o.observed != d.observed or (o.observed and not np.array_equal(o.x_out, d.x_out))
    assert same > 50 and different > 50


def test_core_rejects_bad_parameters():
    with pytest.raises(ValueError):
        GateCore(BOXES, noise_std=-1.0)
    with pytest.raises(ValueError):
        GateCore(BOXES, drop_probability=1.0)


# ---------------------------------------------------------------------------------------------
# node
# ---------------------------------------------------------------------------------------------

PERIOD_NS = 50_000_000


def _scenario(**gate) -> dict:
    return {"workspace": [[-8, 8], [-8, 8]], "input_bounds": [[-5, 5], [-5, 5]], "dynamics": "single_integrator_2d",
            "blind_regions": [b.bounds() for b in BOXES], "start": [-5, -5], "target": [5, -5],
            "gate": {"noise_std": 0.0, "drop_probability": 0.0, "seed": 0, **gate}}


def _gate_streams(harness, ns: str):
    poses = harness.record(f"{ns}/pose", PoseStamped)
    ticks = harness.record(f"{ns}/blind_planner/gate_tick", String)
    status = harness.record(f"{ns}/blind_planner/status", String, STATUS_QOS)
    pub = harness.node.create_publisher(PoseStamped, f"{ns}/ground_truth/pose", STEP_QOS)
    return pub, poses, ticks, status


def _decode_all(msgs, schema):
    return [decode_json(m, schema) for m in msgs]


@pytest.mark.ros
@pytest.mark.timeout(90)
def test_gate_node_pose_and_tick_streams(node_processes, ros_harness, tmp_path):  # noqa: F811
    plain = write_node_params(_scenario(), tmp_path / "plain")["observation_gate"]
    noisy = write_node_params(_scenario(noise_std=0.05, drop_probability=0.3, seed=7),
                              tmp_path / "noisy")["observation_gate"]
    node_processes("blind_planner.nodes.observation_gate", plain, ros_args=["-r", "__ns:=/plain"])
    node_processes("blind_planner.nodes.observation_gate", noisy, ros_args=["-r", "__ns:=/noisy"])
    h = ros_harness
    streams = {ns: _gate_streams(h, ns) for ns in ("/plain", "/noisy")}
    assert h.spin_until(lambda: all(s[0].get_subscription_count() >= 1 for s in streams.values()), 30), \
        "the gates did not subscribe"
    topics = [f"{ns}/{t}" for ns in streams for t in ("pose", "blind_planner/gate_tick", "blind_planner/status")]
    assert h.wait_matched(topics, 30, settle=0.5), "the gates' outputs did not match"

    sent = [state_to_pose(x, k * PERIOD_NS, "map", altitude=1.25) for k, (x, _) in enumerate(CASES)]
    repeat = sent[0]  # a resend of step 0 after later steps
    for pub, *_ in streams.values():
        for msg in sent:
            pub.publish(msg)
        pub.publish(repeat)
    total = len(CASES) + 1
    assert h.spin_until(lambda: all(len(s[2]) >= total for s in streams.values()), 20), "missing gate ticks"

    # plain gate: blind poses never appear; observed ones appear in order, unchanged; every pose ticks
    _, poses, ticks, status = streams["/plain"]
    observed_msgs = [m for m, (_, blind) in zip(sent, CASES) if not blind]
    assert h.spin_until(lambda: len(poses) >= len(observed_msgs) + 1, 5)
    h.spin_for(0.3)
    assert len(poses) == len(observed_msgs) + 1  # + the repeat of step 0 (observed)
    for got, want in zip(poses, observed_msgs + [repeat]):
        assert got.header == want.header and got.pose == want.pose
    for got in poses:
        x, _ = pose_to_state(got, 2)
        assert not any(b.contains(x) for b in BOXES)
    tick_data = _decode_all(ticks, "blind_planner/tick")
    assert [t["stamp_ns"] for t in tick_data] == [k * PERIOD_NS for k in range(len(CASES))] + [0]
    assert [t["observed"] for t in tick_data] == [not blind for _, blind in CASES] + [True]
    assert all(t["node"] == "observation_gate" and t["dropped"] is False for t in tick_data)

    n_blind = sum(b for _, b in CASES)

    def status_done():
        data = _decode_all(status, "blind_planner/status")
        return bool(data) and data[-1]["repeats"] == 1 and data[-1]["blind"] == n_blind

    assert h.spin_until(status_done, 5), _decode_all(status, "blind_planner/status")
    last = _decode_all(status, "blind_planner/status")[-1]
    assert last["forwarded"] == len(CASES) - n_blind and last["dropped"] == 0 and last["level"] == "ok"

    # noisy gate: same decisions as GateCore with the same seed; noise and drops only where observed
    _, poses_n, ticks_n, _ = streams["/noisy"]
    h.spin_for(0.3)
    core = GateCore(BOXES, noise_std=0.05, drop_probability=0.3, seed=7)
    expected = [core.filter(x) for x, _ in CASES]
    tick_n = _decode_all(ticks_n, "blind_planner/tick")
    assert [t["observed"] for t in tick_n[:-1]] == [d.observed for d in expected]
    assert [t["dropped"] for t in tick_n[:-1]] == [d.dropped for d in expected]
    assert tick_n[-1]["observed"] == expected[0].observed  # the repeat re-sends the same outcome
    got_n = {stamp_to_ns(m.header.stamp): pose_to_state(m, 2)[0] for m in poses_n}
    want_n = {k * PERIOD_NS: d.x_out for k, d in enumerate(expected) if d.observed}
    assert set(got_n) == set(want_n)
    for stamp, x in want_n.items():
        np.testing.assert_array_equal(got_n[stamp], x)
        assert not np.array_equal(x, CASES[stamp // PERIOD_NS][0])  # noise was added
    assert any(d.dropped for d in expected)
