"""The scenario loader never raises anything but ConfigError, whatever the file or override holds.

Hypothesis, 10,000 cases each: random values at random key paths of a valid scenario, random YAML
text, random ``--set`` overrides. Plus the regression cases of the reliability probe.
"""

import copy
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blind_planner.errors import ConfigError
from blind_planner.scenario.config import DEFAULTS, REQUIRED, Scenario, parse_yaml, read_yaml

ROOT = Path(__file__).resolve().parents[1]
BASE = yaml.safe_load((ROOT / "config" / "ci_small.yaml").read_text())
FUZZ = settings(max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))


def _paths(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        out.append(prefix + k)
        if isinstance(v, dict):
            out.extend(_paths(v, prefix + k + "."))
    return out


PATHS = sorted(set(_paths(DEFAULTS)) | set(REQUIRED)) + ["unknown_key", "risk.unknown", "sim.seed.deeper"]

_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10 ** 30), max_value=10 ** 30),
    st.sampled_from([10 ** 400, -(10 ** 400)]),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=30),
    st.sampled_from(["case_study", "x1/0", "log(0)", "sqrt(-1)", "9**9**9**9", "pi.evalf(100)", "1e5", "nan"]),
)
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                       max_leaves=12)


def _set(d: dict, path: str, value) -> None:
    parts = path.split(".")
    cur = d
    for p in parts[:-1]:
        if not isinstance(cur.get(p), dict):
            cur[p] = {}
        cur = cur[p]
    cur[parts[-1]] = value


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(PATHS), _values), min_size=1, max_size=3), st.booleans())
def test_random_values_at_random_keys_are_accepted_or_config_errors(edits, delete_first):
    raw = copy.deepcopy(BASE)
    for i, (path, value) in enumerate(edits):
        if delete_first and i == 0 and path in raw:
            del raw[path]
            continue
        _set(raw, path, value)
    try:
        Scenario.from_dict(raw)
    except ConfigError as exc:
        assert len(str(exc)) < 20_000  # values are echoed clipped


_YAML_TOKENS = st.sampled_from(["a", ":", " ", "\n", "- ", "[", "]", "{", "}", "&x ", "*x", "!!python/object ",
                                "'", '"', "#", "1e999", "workspace", "start", "1", "-8", ",", "\t", "\x00", "%YAML"])


@FUZZ
@given(st.lists(_YAML_TOKENS, max_size=40).map("".join))
def test_random_yaml_text_only_ever_raises_config_error(text):
    try:
        raw = parse_yaml(text)
    except ConfigError:
        return
    try:
        Scenario.from_dict(raw)
    except ConfigError:
        pass


@FUZZ
@given(st.lists(st.text(max_size=40), max_size=3))
def test_random_overrides_only_ever_raise_config_error(overrides):
    try:
        Scenario.from_dict(copy.deepcopy(BASE), overrides)
    except ConfigError:
        pass


def test_regressions_from_the_reliability_probe(tmp_path):
    cases = {
        "non_utf8": b"name: \xff\xfe\n",
        "deep": ("name: x\nblind_regions: " + "[" * 5000 + "]" * 5000 + "\n").encode(),
        "bomb": ('a: &a ["xxxxxxxxxx","xxxxxxxxxx","xxxxxxxxxx","xxxxxxxxxx","xxxxxxxxxx","xxxxxxxxxx"]\n'
                 + "".join(f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n"
                           for p, c in zip("abcdefg", "bcdefgh", strict=True))
                 + "name: [*h, *h, *h, *h, *h, *h, *h, *h, *h]\n").encode(),
        "huge": b"name: " + b"x" * (2 << 20) + b"\n",
    }
    expected = {"non_utf8": "not UTF-8", "deep": "nested deeper", "bomb": "alias", "huge": "larger than"}
    for name, data in cases.items():
        path = tmp_path / f"{name}.yaml"
        path.write_bytes(data)
        with pytest.raises(ConfigError, match=expected[name]) as info:
            read_yaml(path)
        assert len(str(info.value)) < 2000


@pytest.mark.parametrize("override, key", [
    ("partition.h_min=1e-6", "partition.h_min"),
    ("control.rate_hz=1e10", "control.rate_hz"),
    ("control.rate_hz=1e-3", "control.rate_hz"),
    ("risk.n_samples=1000000000000", "risk.n_samples"),
    ("workspace=[[-4, 4], [-4, 4], [-4, 4], [-4, 4]]", "workspace"),
    ("name=" + "x" * 100_000, "name"),
    ("dynamics={f: ['1/(x1 - 0.5)', '0'], g: [['1', '0'], ['0', '1']]}", "dynamics.f[0]"),
    ("dynamics={f: ['x1/0', '0'], g: [['1', '0'], ['0', '1']]}", "dynamics.f[0]"),
])
def test_resource_and_range_bounds_are_checked_before_any_process_starts(override, key):
    with pytest.raises(ConfigError) as info:
        Scenario.load(ROOT / "config" / "ci_small.yaml", [override])
    assert f"{key}:" in str(info.value)
    assert len(str(info.value)) < 2000


def test_dynamic_tracking_needs_a_planar_state():
    raw = copy.deepcopy(BASE)
    raw.update(workspace=[[-4, 4], [-4, 4], [0, 2]], start=[0.5, 3.0, 1.0], target=[0.5, -3.0, 1.0],
               input_bounds=[[-5, 5]] * 3, blind_regions=[[[-1, 2], [-1, 1], [0, 2]]],
               dynamics={"f": ["0", "0", "0"], "g": [["1", "0", "0"], ["0", "1", "0"], ["0", "0", "1"]]})
    raw["sim"] = {"tracking": "dynamic"}
    with pytest.raises(ConfigError, match="sim.tracking: dynamic tracking needs a planar state"):
        Scenario.from_dict(raw)
    raw["sim"] = {"tracking": "kinematic"}
    assert Scenario.from_dict(raw).n == 3


def test_a_number_without_a_dot_is_a_number_in_overrides():
    s = Scenario.load(ROOT / "config" / "ci_small.yaml", ["sim.max_sim_time=1e5"])
    assert s.data["sim"]["max_sim_time"] == 1e5
