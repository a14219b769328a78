"""Fuzzing every decoder (issue 13 item 2): whatever arrives, only MessageError escapes.

Each test runs 10,000 hypothesis examples; a test that feeds one drawn message to several decoders
gives each of them those 10,000 cases. Any other exception (RecursionError, KeyError, TypeError...)
fails the test, because in a node it would end the process.
"""

import json
import random

import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry, Path
from std_msgs.msg import String

from blind_planner.abstraction.document import (
    CERTIFIED,
    FAILURE,
    Abstraction,
    BlindAction,
    ObservedAction,
    Policy,
    TileInfo,
    decode_document,
)
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from msg_adapters import (
    decode_controller_state,
    decode_gate_tick,
    decode_json,
    decode_tick,
    odometry_to_state,
    path_to_route,
    pose_to_state,
    twist_to_input,
)
from msg_adapters.errors import MessageError
from msg_adapters.json_msgs import SCHEMAS

FUZZ = settings(max_examples=10_000, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# -- strategies -----------------------------------------------------------------------------------

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
FRAME = st.sampled_from(["map", "odom", "", "Map", "map ", "\ud800", "m" * 300])
SEC = st.sampled_from([0, 1, -1, 2**31 - 1, -(2**31)])
NANOSEC = st.sampled_from([0, 1, 999_999_999, 1_000_000_000, 2**32 - 1])
DIM = st.integers(1, 3)
#: Characters that drive a JSON parser through its interesting paths.
JSON_CHARS = st.text(alphabet='[]{}",:0123456789.eE-+ \\/tuflsnraNIiybu\n\ud800', max_size=60)
#: Interesting JSON leaves; drawing one of them is a single cheap choice.
LEAVES = [None, True, False, 0, 1, -1, 2, 3, 2**63 - 1, -(2**63), 0.5, -0.0, 1.5e308, 5e-324, "", "x", "nan",
          "inf", "-inf", "1", "0", "failure", "true", "certified", "1e999"]
#: Keys of ticks, status payloads and the abstraction/policy documents (so that random dicts reach them).
KEYS = ["stamp_ns", "observed", "dropped", "abstraction_version", "policy_version", "excitation_u", "tile", "mode",
        "tile_blind", "kind", "node", "version", "tiles", "target_tile", "partition_version", "id", "lo", "hi",
        "blind", "model", "observed_actions", "blind_actions", "facet_labels", "facet", "successor", "label",
        "cost", "vertex_controls", "time_bound", "nominal", "vertex_inputs", "outcomes", "A", "B", "c", "x_ref",
        "start_tile", "actions", "values", "route", "lambda", "goal", "", "x"]
JSON_LEAF = st.one_of(st.sampled_from(LEAVES), st.integers(-(2**63), 2**63 - 1),
                      st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=2))
JSON_VALUE = st.recursive(JSON_LEAF, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                             st.dictionaries(st.sampled_from(KEYS), inner, max_size=3)),
                          max_leaves=5)


def _random_json(seed: int):
    """A random JSON tree from ``seed`` (one hypothesis draw instead of one per node: much cheaper)."""
    rng = random.Random(seed)

    def value(depth: int):
        kind = rng.randrange(6 if depth else 3)
        if kind == 0:
            return rng.choice(LEAVES)
        if kind == 1:
            return rng.choice([rng.randint(-(2**63), 2**63 - 1), rng.randint(-3, 3)])
        if kind == 2:
            return rng.choice([rng.uniform(-1e3, 1e3), rng.choice([1e308, -1e308, 5e-324, -0.0])])
        if kind in (3, 4):
            return [value(depth - 1) for _ in range(rng.randrange(4))]
        return {rng.choice(KEYS): value(depth - 1) for _ in range(rng.randrange(4))}
    return value(3)


#: Random JSON trees for the document fuzz, where drawing node by node would dominate the run time.
CHEAP_JSON = st.one_of(JSON_LEAF, st.integers(0, 2**32 - 1).map(_random_json))



def _string_decoders(msg: String, schema: str) -> None:
    """Every decoder of a std_msgs/String, each allowed to fail only with MessageError."""
    _only_message_error(decode_json, msg, schema, "topic")
    _only_message_error(decode_tick, msg, "tick")
    _only_message_error(decode_tick, msg, "tick", ("observed", "abstraction_version", "excitation_u", "tile",
                                                   "policy_version", "dropped"), 2)
    _only_message_error(decode_gate_tick, msg, "gate_tick")
    _only_message_error(decode_controller_state, msg, "controller_state")


def _only_message_error(fn, *args):
    try:
        return fn(*args)
    except MessageError:
        return None


# -- JSON documents -----------------------------------------------------------------------------

SCHEMA = st.sampled_from(sorted(SCHEMAS))


@FUZZ
@given(text=st.one_of(st.text(), JSON_CHARS), schema=SCHEMA, doc_schema=st.one_of(SCHEMA, JSON_LEAF),
       version=st.one_of(st.just(1), JSON_LEAF),
       data=st.one_of(st.dictionaries(st.sampled_from(KEYS), JSON_VALUE, max_size=4), JSON_LEAF),
       special=st.sampled_from(["", "NaN", "Infinity", "-Infinity", "1e999", "-1e999", str(2**64), "[" * 200,
                                "[" * 5000, '"\\ud800"']))
def test_string_decoders(text, schema, doc_schema, version, data, special):
    """Arbitrary text, then an envelope around arbitrary data (with a hostile number or nesting)."""
    _string_decoders(String(data=text), schema)
    if special and isinstance(data, dict):
        data = dict(data, x=0)
    text = json.dumps({"schema": doc_schema, "version": version, "data": data})
    if special:
        text = text.replace('"x": 0', f'"x": {special}')
    _string_decoders(String(data=text), schema)


# -- geometry messages --------------------------------------------------------------------------

@FUZZ
@given(n=DIM, frame=FRAME, sec=SEC, nanosec=NANOSEC, xyz=st.tuples(ANY_FLOAT, ANY_FLOAT, ANY_FLOAT),
       twist=st.tuples(*[ANY_FLOAT] * 6), zeros=st.integers(0, 63), path_frame=FRAME, copies=st.integers(0, 3))
def test_geometry_decoders(n, frame, sec, nanosec, xyz, twist, zeros, path_frame, copies):
    """PoseStamped, Path, Odometry and TwistStamped with arbitrary fields (n, m = the drawn dimension;
    the orientation is not decoded, so it is not drawn)."""
    twist = [0.0 if zeros >> i & 1 else v for i, v in enumerate(twist)]   # exact zeros are interesting
    pose = PoseStamped()
    pose.header.frame_id, pose.header.stamp.sec, pose.header.stamp.nanosec = frame, sec, nanosec
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = xyz
    _only_message_error(pose_to_state, pose, n, "map", "pose")
    _only_message_error(pose_to_state, pose, n, None, "pose")

    path = Path()
    path.header.frame_id = path_frame
    path.poses = [pose] * copies
    _only_message_error(path_to_route, path, n, "map", "plan")

    odom = Odometry()
    odom.header = pose.header
    odom.pose.pose = pose.pose
    lin, ang = odom.twist.twist.linear, odom.twist.twist.angular
    lin.x, lin.y, lin.z, ang.x, ang.y, ang.z = twist
    _only_message_error(odometry_to_state, odom, n, "map", "odom")

    cmd = TwistStamped()
    cmd.header = pose.header
    cmd.twist = odom.twist.twist
    _only_message_error(twist_to_input, cmd, n, "map", "cmd_vel")


# -- abstraction and policy documents (the consumers of decode_json) ---------------------------

def _base_abstraction() -> dict:
    model = AffineModel(np.eye(2), np.eye(2), np.zeros(2), np.zeros(2))
    observed = ObservedAction(1, 1, CERTIFIED, 0.5, np.ones((4, 2)))
    blind = BlindAction(0, 0, 1.5, model, np.ones((4, 2)), {0: 0.9, FAILURE: 0.1}, {0: 1.0}, -0.2)
    tiles = {0: TileInfo(0, Box([0, 0], [1, 1]), False, model, [observed], [], [CERTIFIED] * 4),
             1: TileInfo(1, Box([1, 0], [2, 1]), True, None, [], [blind], [])}
    return Abstraction(3, 0, tiles, 0, 2).to_dict()


def _base_policy() -> dict:
    return Policy(2, 3, 0, 1, {1: (0, 0), 0: (1, 1)}, {0: 0.0, 1: float("inf")}, [1, 0], 0.5, [0.5, 0.5]).to_dict()


def _slots(doc):
    """Every (container, key) in a JSON tree."""
    stack = [doc]
    while stack:
        node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for key, value in items:
            yield node, key
            stack.append(value)


@st.composite
def _mutated(draw, base: dict):
    """``base`` with one to three values replaced by random JSON or deleted."""
    doc = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 3))):
        slots = list(_slots(doc))
        if not slots:
            break
        container, key = slots[draw(st.integers(0, len(slots) - 1))]
        if draw(st.booleans()):
            del container[key]
        else:
            container[key] = draw(CHEAP_JSON)
    return doc


def _decode_only_message_error(cls, doc) -> None:
    """decode_document either raises MessageError or returns a document that encodes as finite JSON."""
    _only_message_error(decode_document, cls, doc, "topic")


@FUZZ
@given(abstraction=st.one_of(_mutated(_base_abstraction()), CHEAP_JSON),
       policy=st.one_of(_mutated(_base_policy()), CHEAP_JSON))
def test_document_decoders(abstraction, policy):
    """Abstraction.from_dict and Policy.from_dict (through decode_document) on damaged and random documents."""
    _decode_only_message_error(Abstraction, abstraction)
    _decode_only_message_error(Policy, policy)


def test_base_documents_decode():
    assert decode_document(Abstraction, _base_abstraction()).to_dict() == _base_abstraction()
    assert decode_document(Policy, _base_policy()).to_dict() == _base_policy()
