"""Round trips and rejections for every message adapter."""

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from std_msgs.msg import String

from msg_adapters import (
    clock_to_ns,
    controller_state_from_payload,
    decode_controller_state,
    decode_gate_tick,
    decode_json,
    decode_tick,
    encode_controller_state,
    encode_gate_tick,
    encode_identification_tick,
    encode_json,
    encode_planner_tick,
    input_to_twist,
    is_controller_state,
    ns_to_clock,
    ns_to_stamp,
    odometry_to_state,
    path_to_route,
    pose_to_state,
    route_to_path,
    stamp_to_ns,
    state_to_odometry,
    state_to_pose,
    twist_to_input,
    with_position,
)
from msg_adapters.errors import MessageError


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


# -- layering -------------------------------------------------------------------------------------

def test_msg_adapters_imports_nothing_of_blind_planner():
    import subprocess
    import sys

    code = ("import importlib, pkgutil, sys, msg_adapters; "
            "[importlib.import_module(f'msg_adapters.{m.name}') for m in pkgutil.iter_modules(msg_adapters.__path__)]; "
            "[getattr(msg_adapters, name) for name in msg_adapters.__all__]; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'blind_planner'); "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_errors_module_loads_no_message_package():
    """blind_planner.errors (imported by the ROS-free cores) pulls in no ROS message package."""
    import subprocess
    import sys

    code = ("import sys, blind_planner.errors; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0].endswith('_msgs') or m.startswith('rclpy')); "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_blind_planner_message_error_is_both_errors():
    from blind_planner.errors import BlindPlannerError
    from blind_planner.errors import MessageError as PlannerMessageError

    err = PlannerMessageError("bad", "pose")
    assert isinstance(err, BlindPlannerError) and isinstance(err, MessageError) and isinstance(err, ValueError)
    assert str(err) == "[pose] bad" and err.topic == "pose" and err.reason == "bad"
    with pytest.raises(MessageError):      # what msg_adapters raises is caught by the base class
        pose_to_state(state_to_pose([0.0, 0.0], 0, frame_id="odom"), 2)


# -- odometry, clock, pose copies (byte-identical to the encodings they replace) -------------------

def _serialized(msg) -> bytes:
    from rclpy.serialization import serialize_message
    return serialize_message(msg)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_odometry_round_trip_and_bytes(n):
    from nav_msgs.msg import Odometry

    x, v = np.arange(1, n + 1) * 0.75, np.arange(1, n + 1) * -1.5
    msg = state_to_odometry(x, v, 123_000_000, "map", 1.25)
    pose = state_to_pose(x, 123_000_000, "map", 1.25)
    legacy = Odometry()                                    # what quadrotor_sim built inline
    legacy.header, legacy.child_frame_id, legacy.pose.pose = pose.header, "base_link", pose.pose
    legacy.twist.twist.linear.x = float(v[0])
    if n > 1:
        legacy.twist.twist.linear.y = float(v[1])
    if n > 2:
        legacy.twist.twist.linear.z = float(v[2])
    assert _serialized(msg) == _serialized(legacy)
    x2, v2, ns = odometry_to_state(msg, n)
    assert np.array_equal(x2, x) and np.array_equal(v2, v) and ns == 123_000_000


def test_odometry_rejections():
    msg = state_to_odometry([1.0, 2.0], [0.0, 0.0], 0)
    msg.twist.twist.linear.y = math.nan
    with pytest.raises(MessageError, match="velocity contains a non-finite"):
        odometry_to_state(msg, 2, topic="odom")
    with pytest.raises(MessageError, match="frame_id"):
        odometry_to_state(state_to_odometry([1.0, 2.0], [0.0, 0.0], 0, frame_id="world"), 2)
    with pytest.raises(ValueError):
        state_to_odometry([1.0, 2.0], [0.0] * 4, 0)


def test_clock_round_trip():
    from rosgraph_msgs.msg import Clock

    assert clock_to_ns(ns_to_clock(5_250_000_000)) == 5_250_000_000
    assert _serialized(ns_to_clock(7)) == _serialized(Clock(clock=ns_to_stamp(7)))


def test_with_position_replaces_the_first_coordinates_only():
    import copy

    msg = state_to_pose([1.0, 2.0], 42, altitude=3.0)
    out = with_position(msg, [1.5, -2.5])
    legacy = copy.deepcopy(msg)                            # what observation_gate did inline
    legacy.pose.position.x, legacy.pose.position.y = 1.5, -2.5
    assert _serialized(out) == _serialized(legacy)
    assert msg.pose.position.x == 1.0                      # the input is not modified
    y, ns = pose_to_state(out, 2)
    assert np.array_equal(y, [1.5, -2.5]) and ns == 42 and out.pose.position.z == 3.0


# -- ticks and the controller state (byte-identical to the payload dicts they replace) -----------

def test_tick_encodings_match_the_old_payloads_and_round_trip():
    gate = encode_gate_tick("observation_gate", 50, True, False, np.array([0.5, 3.0]))
    assert gate.data == encode_json("blind_planner/tick", {"node": "observation_gate", "stamp_ns": 50,
                                                           "observed": True, "dropped": False,
                                                           "pose": [0.5, 3.0]}).data
    assert decode_gate_tick(gate, "gate_tick") == (50, True, False)
    ident = encode_identification_tick("identification", 100, False, 3, np.array([0.5, -1.0]), 7)
    assert ident.data == encode_json("blind_planner/tick", {
        "node": "identification", "stamp_ns": 100, "observed": False, "abstraction_version": 3,
        "excitation_u": [0.5, -1.0], "tile": 7, "pose": None}).data
    # the pose a tick carries must have the state dimension (it becomes pose k of the step)
    with pytest.raises(MessageError, match="pose"):
        decode_tick(encode_gate_tick("observation_gate", 0, True, False, [1.0, 2.0, 3.0]), "gate_tick", n=2)
    d = decode_tick(ident, "identification_tick", ("observed", "abstraction_version", "excitation_u"), m=2)
    assert d["excitation_u"] == [0.5, -1.0] and d["tile"] == 7 and d["stamp_ns"] == 100
    none = encode_identification_tick("identification", 0, True, 0, None, None)
    assert decode_tick(none, "t", ("excitation_u", "tile"), m=2)["excitation_u"] is None
    plan = encode_planner_tick("ssp_planner", 150, 2)
    assert plan.data == encode_json("blind_planner/tick", {"node": "ssp_planner", "stamp_ns": 150,
                                                           "policy_version": 2}).data
    assert decode_tick(plan, "planner_tick", ("policy_version",))["policy_version"] == 2


@pytest.mark.parametrize("data, required", [
    ({"stamp_ns": -1}, ()),
    ({"stamp_ns": True}, ()),
    ({"stamp_ns": 1.0}, ()),
    ({"stamp_ns": 0, "observed": "false"}, ("observed",)),
    ({"stamp_ns": 0}, ("observed",)),
    ({"stamp_ns": 0, "policy_version": -1}, ("policy_version",)),
    ({"stamp_ns": 0, "abstraction_version": False}, ("abstraction_version",)),
    ({"stamp_ns": 0, "excitation_u": [1.0]}, ("excitation_u",)),
    ({"stamp_ns": 0, "excitation_u": ["a", 1.0]}, ("excitation_u",)),
    ({"stamp_ns": 0, "tile": -3}, ("tile",)),
])
def test_decode_tick_rejections(data, required):
    with pytest.raises(MessageError, match=r"^\[tick_topic\] tick with an invalid"):
        decode_tick(encode_json("blind_planner/tick", data), "tick_topic", required, m=2)


def test_gate_tick_dropped_must_be_a_bool():
    msg = encode_json("blind_planner/tick", {"stamp_ns": 0, "observed": False, "dropped": "yes"})
    with pytest.raises(MessageError, match="dropped must be"):
        decode_gate_tick(msg, "gate_tick")
    msg = encode_json("blind_planner/tick", {"stamp_ns": 0, "observed": False})
    assert decode_gate_tick(msg, "gate_tick").dropped is False


def test_controller_state_matches_the_old_payload_and_round_trips():
    msg = encode_controller_state("controller", 250, "reach", 4, np.bool_(True))
    assert msg.data == encode_json("blind_planner/status", {
        "kind": "controller_state", "node": "controller", "stamp_ns": 250, "mode": "reach", "tile": 4,
        "tile_blind": True}).data
    state = decode_controller_state(msg, "controller_state")
    assert state == (250, "reach", 4, True)
    assert is_controller_state(decode_json(msg, "blind_planner/status"))
    assert decode_controller_state(encode_controller_state("controller", 0, "blind", None, False)).tile is None
    assert controller_state_from_payload({"stamp_ns": 3}) == (3, None, None, None)


@pytest.mark.parametrize("payload, match", [
    ({"stamp_ns": "0"}, "stamp_ns"), ({"stamp_ns": 0, "mode": 3}, "mode"), ({"stamp_ns": 0, "tile": 1.5}, "tile"),
    ({"stamp_ns": 0, "tile": True}, "tile"), ({"stamp_ns": 0, "tile_blind": "no"}, "tile_blind"),
])
def test_controller_state_rejections(payload, match):
    with pytest.raises(MessageError, match=match):
        decode_controller_state(encode_json("blind_planner/status", payload), "controller_state")


# -- hostile JSON (issue 13 item 2) ---------------------------------------------------------------

def _doc(data_text: str, schema: str = "blind_planner/status") -> String:
    return String(data=f'{{"schema": "{schema}", "version": 1, "data": {data_text}}}')


@pytest.mark.parametrize("text", ["[" * 100_000, "{\"a\":" * 100_000, "[" * 100_000 + "]" * 100_000])
def test_deeply_nested_json_is_a_message_error(text):
    with pytest.raises(MessageError, match="nests .* levels deep"):
        decode_json(String(data=text), "blind_planner/status", topic="blind_planner/status")


def test_nesting_inside_strings_does_not_count():
    data = decode_json(_doc('{"s": "' + "[" * 1000 + '\\"{{"}'), "blind_planner/status")
    assert data["s"].startswith("[[[")


def test_nesting_limit_is_exact():
    from msg_adapters.json_msgs import MAX_DEPTH

    ok = "[" * (MAX_DEPTH - 2) + "]" * (MAX_DEPTH - 2)       # envelope + data object + the lists
    assert decode_json(_doc(f'{{"x": {ok}}}'), "blind_planner/status")["x"]
    with pytest.raises(MessageError, match="levels deep"):
        decode_json(_doc(f'{{"x": [{ok}]}}'), "blind_planner/status")


@pytest.mark.parametrize("number", ["1e999", "-1e999", "1E400", "123456789e999999", "NaN", "Infinity", "-Infinity"])
def test_non_finite_numbers_are_rejected(number):
    with pytest.raises(MessageError, match="not valid JSON"):
        decode_json(_doc(f'{{"x": {number}}}'), "blind_planner/status", topic="blind_planner/status")


def test_integers_beyond_64_bits_and_oversized_documents_are_rejected():
    with pytest.raises(MessageError, match="64 bits"):
        decode_json(_doc(f'{{"x": {2**63}}}'), "blind_planner/status")
    assert decode_json(_doc(f'{{"x": {2**63 - 1}, "y": {-2**63}}}'), "blind_planner/status") == {
        "x": 2**63 - 1, "y": -2**63}
    with pytest.raises(MessageError, match="not valid JSON"):
        decode_json(_doc('{"x": ' + "9" * 5000 + "}"), "blind_planner/status")
    with pytest.raises(MessageError, match="characters long"):
        decode_json(_doc('{"x": "' + "a" * 2000 + '"}'), "blind_planner/status", max_chars=1000)


@pytest.mark.parametrize("text", ['{"schema": "blind_planner/status", "version": true, "data": {}}',
                                  '{"schema": "blind_planner/status", "version": 1.0, "data": {}}',
                                  '{"schema": ["blind_planner/status"], "version": 1, "data": {}}',
                                  '{"schema": "blind_planner/status", "version": 1, "data": []}',
                                  '[1, 2]', '"text"', "", "\ud800", "\x00"])
def test_bad_envelopes_are_message_errors(text):
    with pytest.raises(MessageError):
        decode_json(String(data=text), "blind_planner/status")


@pytest.mark.parametrize("doc", [{"tiles": 3}, {"tiles": [{"id": "x"}]}, {"tiles": [], "version": [1]},
                                 {"tiles": {"a": 1}}, [], {"tiles": [{"id": 0, "lo": [0, 0], "hi": [0, 1],
                                                                      "blind": False}], "version": 1,
                                                           "stamp_ns": 0, "target_tile": 0}])
def test_malformed_abstraction_is_a_message_error(doc):
    from blind_planner.abstraction.document import Abstraction, decode_document

    with pytest.raises(MessageError, match=r"^\[blind_planner/abstraction\] malformed Abstraction"):
        decode_document(Abstraction, doc, "blind_planner/abstraction")


def test_decode_document_round_trips_policy():
    from blind_planner.abstraction.document import Policy, decode_document

    p = Policy(1, 3, 0, 1, {1: (0, 0)}, {0: 0.0, 1: math.inf}, [1, 0], goal=[1.0, 2.0])
    wire = decode_json(encode_json("blind_planner/policy", p.to_dict()), "blind_planner/policy")
    assert decode_document(Policy, wire, "blind_planner/policy") == p


def test_markers_have_the_figures_layers_with_stable_ids():
    """Issue 12 item 2: facet reachability arrows (certified blue, explorable orange, excluded red), start and target
    tiles, the route strip; ids derived from tile and facet so viewers update in place."""
    from visualization_msgs.msg import Marker

    from blind_planner.abstraction.document import Abstraction, Policy, TileInfo
    from blind_planner.geometry.boxes import Box
    from msg_adapters.markers import abstraction_markers

    labels0 = ["excluded", "certified", "uncertain", "boundary"]
    tiles = {0: TileInfo(0, Box([0, 0], [1, 1]), False, facet_labels=labels0),
             1: TileInfo(1, Box([1, 0], [2, 1]), False,
                         facet_labels=["certified", "boundary", "explorable", "uncertain"]),
             2: TileInfo(2, Box([2, 0], [3, 1]), True)}
    a = Abstraction(3, 0, tiles, target_tile=0)
    p = Policy(1, 3, 0, 2, {2: (0, 1), 1: (0, 0)}, {0: 0.0, 1: 1.0, 2: 2.0}, [2, 1, 0])
    first, again = abstraction_markers(a, p, 5), abstraction_markers(a, p, 6)
    facets = [m for m in first.markers if m.ns == "facets"]
    assert sorted((m.id, m.color.b > m.color.r) for m in facets) == [(0, False), (1, True), (4, True), (6, False)]
    explorable = next(m for m in facets if m.id == 6)
    assert (explorable.color.r, explorable.color.g) == (1.0, 0.55)          # orange, not the excluded red
    colours = {m.id: (m.color.r, m.color.g) for m in first.markers if m.ns == "tiles"}
    assert colours[2] == (1.0, 1.0) and colours[0] == (1.0, 0.8)      # start yellow, target gold
    route = [m for m in first.markers if m.ns == "route"]
    assert len(route) == 1 and route[0].type == Marker.LINE_STRIP
    assert [pt.x for pt in route[0].points] == [2.5, 1.5, 0.5]
    assert [(m.ns, m.id) for m in first.markers] == [(m.ns, m.id) for m in again.markers]
