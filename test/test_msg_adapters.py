"""Round trips and rejections for every message adapter."""

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from std_msgs.msg import String

from blind_planner.errors import MessageError
from msg_adapters import (
    decode_json,
    encode_json,
    input_to_twist,
    ns_to_stamp,
    path_to_route,
    pose_to_state,
    route_to_path,
    stamp_to_ns,
    state_to_pose,
    twist_to_input,
)


@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, 123_456_789_012])
def test_stamp_round_trip(ns):
    assert stamp_to_ns(ns_to_stamp(ns)) == ns


@pytest.mark.parametrize("n", [1, 2, 3])
def test_pose_round_trip(n):
    x = np.arange(1, n + 1) * 1.25 - 3.0
    msg = state_to_pose(x, 50_000_000, altitude=1.5)
    assert isinstance(msg, PoseStamped) and msg.header.frame_id == "map"
    if n == 2:
        assert msg.pose.position.z == 1.5
    y, ns = pose_to_state(msg, n)
    assert np.array_equal(x, y) and ns == 50_000_000


def test_pose_rejections():
    msg = state_to_pose([1.0, 2.0], 0)
    msg.pose.position.x = math.nan
    with pytest.raises(MessageError, match="non-finite"):
        pose_to_state(msg, 2, topic="pose")
    msg = state_to_pose([1.0, 2.0], 0, frame_id="odom")
    with pytest.raises(MessageError, match="frame_id is 'odom'") as info:
        pose_to_state(msg, 2, topic="pose")
    assert info.value.topic == "pose"
    with pytest.raises(ValueError):
        state_to_pose([np.inf, 0.0], 0)


def test_twist_round_trip_and_rejections():
    msg = input_to_twist([0.5, -4.0], 7)
    assert isinstance(msg, TwistStamped)
    u, ns = twist_to_input(msg, 2)
    assert np.array_equal(u, [0.5, -4.0]) and ns == 7
    msg.twist.linear.z = 1.0
    with pytest.raises(MessageError, match="beyond input dimension"):
        twist_to_input(msg, 2)
    msg = input_to_twist([0.5, -4.0], 7)
    msg.twist.angular.z = math.inf
    with pytest.raises(MessageError, match="non-finite"):
        twist_to_input(msg, 2)


def test_path_round_trip():
    pts = np.array([[0.0, 0.0], [0.5, 1.0], [-2.0, 3.0]])
    msg = route_to_path(pts, 10)
    back, ns = path_to_route(msg, 2)
    assert np.array_equal(back, pts) and ns == 10
    msg.poses[1].pose.position.y = math.nan
    with pytest.raises(MessageError):
        path_to_route(msg, 2)


def test_json_round_trip_and_rejections():
    data = {"tiles": [1, 2], "p": [0.25, 0.75], "name": "x"}
    msg = encode_json("blind_planner/policy", data)
    assert decode_json(msg, "blind_planner/policy") == data
    with pytest.raises(MessageError, match="schema is"):
        decode_json(msg, "blind_planner/abstraction")
    bad_version = String(data='{"schema": "blind_planner/policy", "version": 99, "data": {}}')
    with pytest.raises(MessageError, match="unknown blind_planner/policy version 99"):
        decode_json(bad_version, "blind_planner/policy", topic="blind_planner/policy")
    nan_doc = String(data='{"schema": "blind_planner/policy", "version": 1, "data": {"x": NaN}}')
    with pytest.raises(MessageError, match="not valid JSON"):
        decode_json(nan_doc, "blind_planner/policy")
    with pytest.raises(MessageError):
        decode_json(String(data="{not json"), "blind_planner/policy")
    with pytest.raises(ValueError):
        encode_json("blind_planner/policy", {"x": float("nan")})
    with pytest.raises(ValueError):
        encode_json("unknown/schema", {})


def test_markers_show_every_tile_and_policy_arrow():
    from visualization_msgs.msg import Marker

    from blind_planner.abstraction.document import Abstraction, Policy, TileInfo
    from blind_planner.geometry.boxes import Box
    from msg_adapters.markers import abstraction_markers

    tiles = {0: TileInfo(0, Box([0, 0], [1, 1]), False), 1: TileInfo(1, Box([1, 0], [2, 1]), True)}
    a = Abstraction(3, 0, tiles, target_tile=0)
    p = Policy(1, 3, 0, 1, {1: (0, 0)}, {0: 0.0, 1: 1.0}, [1, 0])
    arr = abstraction_markers(a, p, 5)
    assert arr.markers[0].action == Marker.DELETEALL
    cubes = [m for m in arr.markers if m.ns == "tiles"]
    arrows = [m for m in arr.markers if m.ns == "policy"]
    assert len(cubes) == 2 and len(arrows) == 1
    assert arrows[0].points[1].x < arrows[0].points[0].x          # tile 1 points toward -x1 (facet 0)
    assert all(m.header.frame_id == "map" for m in cubes)
