"""Scenario validation: every kind of error names its key path; good files load; overrides apply."""

import copy
import subprocess
import sys

import pytest
import yaml

from blind_planner.errors import ConfigError
from blind_planner.scenario.config import Scenario, ScenarioError, apply_overrides, node_parameter_files, validate

ROOT_SCENARIO = yaml.safe_load(open("config/case_study.yaml"))


def _problems(mutate):
    raw = copy.deepcopy(ROOT_SCENARIO)
    mutate(raw)
    with pytest.raises(ScenarioError) as info:
        validate(raw, "test.yaml")
    return info.value.problems, str(info.value)


def test_case_study_loads_with_defaults():
    s = Scenario.load("config/case_study.yaml")
    assert s["risk.lambda"] == 1.0
    assert s["risk.estimator"] == "rollout"      # default filled in
    assert s.n == 2 and s.m == 2
    assert s.workspace.contains(s.start) and s.workspace.contains(s.target)


@pytest.mark.parametrize(
    "mutate, key, words",
    [
        (lambda r: r.update(bogus=1), "bogus", "unknown key"),
        (lambda r: r["partition"].update(hmin=1), "partition.hmin", "unknown key"),
        (lambda r: r.update(workspace=[[-8, 8]]), "start", "state dimension 1"),
        (lambda r: r.update(workspace=[[8, -8], [-8, 8]]), "workspace[0]", "not below upper bound"),
        (lambda r: r.update(input_bounds=[[-5, 5]]), "input_bounds", "wrong shape"),
        (lambda r: r.update(blind_regions=[[[1, 0], [0, 1]]]), "blind_regions[0][0]", "not below upper bound"),
        (lambda r: r.update(start=[9.0, 0.0]), "start", "outside the workspace"),
        (lambda r: r.update(target=[-20.0, 0.0]), "target", "outside the workspace"),
        (lambda r: r.update(start=[2.0, 0.0]), "start", "Assumption 3"),
        (lambda r: r.update(target=[1.5, 2.0]), "target", "Assumption 3"),
        (lambda r: r["control"].update(rate_hz=0), "control.rate_hz", "positive"),
        (lambda r: r["control"].update(rate_hz=-5), "control.rate_hz", "positive"),
        (lambda r: r["partition"].update(h_min=-1.0), "partition.h_min", "positive"),
        (lambda r: r["risk"].update({"lambda": -1}), "risk.lambda", "non-negative"),
        (lambda r: r.update(dynamics={"f": ["x1 +", "0"], "g": [["1", "0"], ["0", "1"]]}), "dynamics.f[0]",
         "unparsable"),
        (lambda r: r.update(dynamics={"f": ["__import__('os')", "0"], "g": [["1", "0"], ["0", "1"]]}),
         "dynamics.f[0]", "unparsable"),
        (lambda r: r.update(dynamics={"f": ["x3", "0"], "g": [["1", "0"], ["0", "1"]]}), "dynamics.f[0]",
         "unknown symbols"),
        (lambda r: r.update(dynamics="nope"), "dynamics", "unknown preset"),
        (lambda r: r["sim"].update(lockstep="yes"), "sim.lockstep", "true or false"),
        (lambda r: r["risk"].update(estimator="magic"), "risk.estimator", "one of"),
        (lambda r: r.pop("target"), "target", "missing"),
        (lambda r: r.update(partition=3), "partition", "mapping"),
        (lambda r: r["exploration"].update(p_prior="abc"), "exploration.p_prior", "probability"),
        (lambda r: r["exploration"].update(p_prior=5), "exploration.p_prior", "probability"),
        (lambda r: r["sim"].update(lockstep=False), "sim.lockstep", "real_time_factor > 0"),
        (lambda r: r.update(reachability={"exit_margin": 0}), "reachability.exit_margin", "positive"),
        (lambda r: r["risk"].update(blind_exit_margin=0), "risk.blind_exit_margin", "positive"),
        (lambda r: r["risk"].update(blind_exit_margin=-0.1), "risk.blind_exit_margin", "positive"),
        (lambda r: r["risk"].update(blind_exit_margin="fast"), "risk.blind_exit_margin", "positive"),
        (lambda r: r.update(identification={"min_samples": 1}), "identification.min_samples", "at least 3"),
        (lambda r: r["control"].update(max_dropout_steps=-1), "control.max_dropout_steps", "non-negative integer"),
        (lambda r: r["control"].update(max_dropout_steps=1.5), "control.max_dropout_steps", "non-negative integer"),
        (lambda r: r["control"].update(max_dropout_steps="3"), "control.max_dropout_steps", "non-negative integer"),
        (lambda r: r["control"].update(max_dropout_steps=True), "control.max_dropout_steps", "non-negative integer"),
        (lambda r: r.update(goal_changes={"at_s": 1}), "goal_changes", "expected a list"),
        (lambda r: r.update(goal_changes=[{"at_s": 1, "goal": [0, 0], "x": 1}]), "goal_changes[0]", "exactly the keys"),
        (lambda r: r.update(goal_changes=[{"at_s": 0, "goal": [0, 0]}]), "goal_changes[0].at_s", "positive"),
        (lambda r: r.update(goal_changes=[{"at_s": 1e9, "goal": [0, 0]}]), "goal_changes[0].at_s",
         "before sim.max_sim_time"),
        (lambda r: r.update(goal_changes=[{"at_s": 1, "goal": [0, 0]}, {"at_s": 2, "goal": [2.0, 0.0]}]),
         "goal_changes[1].goal", "blind region 0"),
        (lambda r: r.update(goal_changes=[{"at_s": 1, "goal": [20.0, 0.0]}]), "goal_changes[0].goal",
         "outside the workspace"),
        (lambda r: r.update(goal_changes=[{"at_s": 1, "goal": [0.0]}]), "goal_changes[0].goal", "2 finite numbers"),
        (lambda r: r.update(goal_changes=[{"at_s": 1 + i, "goal": [0, 0]} for i in range(64)]), "goal_changes",
         "at most 63"),
    ],
)
def test_each_error_names_its_key(mutate, key, words):
    problems, text = _problems(mutate)
    keys = [k for k, _ in problems]
    assert key in keys, problems
    reason = dict(problems)[key]
    assert words in reason, (key, reason)
    assert key in text


def test_blind_exit_margin_default_and_override():
    assert Scenario.load("config/case_study.yaml")["risk.blind_exit_margin"] == 0.1
    assert Scenario.from_dict(ROOT_SCENARIO, ["risk.blind_exit_margin=0.25"])["risk.blind_exit_margin"] == 0.25


@pytest.mark.parametrize("rate_hz, max_sim_time, steps", [
    (20.0, 2000.0, 40000),     # a multiple of the period
    (20.0, 0.12, 3),           # not a multiple: the first step at or after 0.12 s is t = 0.15 s
    (20.0, 0.1, 2),            # exactly on a step
    (30.0, 1.0, 31),           # period 33333333 ns: step 30 is at 0.99999999 s < 1 s
])
def test_max_steps_is_the_first_step_at_or_after_max_sim_time(rate_hz, max_sim_time, steps):
    s = Scenario.from_dict(ROOT_SCENARIO, [f"control.rate_hz={rate_hz}", f"sim.max_sim_time={max_sim_time}"])
    assert s.max_steps == steps
    assert s.max_stamp_ns == steps * s.period_ns >= s.max_sim_time_ns > (steps - 1) * s.period_ns


def test_all_problems_reported_at_once():
    def mutate(r):
        r["risk"]["lambda"] = -3
        r["control"]["rate_hz"] = 0
        r["extra"] = True
    problems, _ = _problems(mutate)
    assert {"risk.lambda", "control.rate_hz", "extra"} <= {k for k, _ in problems}


def test_overrides_are_validated():
    raw = apply_overrides(ROOT_SCENARIO, ["risk.lambda=300", "sim.seed=4"])
    s = Scenario.from_dict(raw)
    assert s["risk.lambda"] == 300 and s["sim.seed"] == 4
    with pytest.raises(ScenarioError):
        Scenario.from_dict(ROOT_SCENARIO, ["risk.lambda=-1"])
    with pytest.raises(ConfigError):
        apply_overrides(ROOT_SCENARIO, ["no_equals_sign"])


def test_param_files_are_ros_params(tmp_path):
    s = Scenario.load("config/case_study.yaml")
    paths = node_parameter_files(s, tmp_path)
    assert set(paths) == {"quadrotor_sim", "observation_gate", "identification", "ssp_planner", "controller"}
    doc = yaml.safe_load(paths["controller"].read_text())
    params = doc["/**"]["ros__parameters"]
    assert params["use_sim_time"] is True
    assert Scenario.load(params["scenario_file"]).data == s.data


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        Scenario.load(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("workspace: [[-1, 1]\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        Scenario.load(bad)


def test_dynamics_expressions_evaluate_like_the_paper():
    import numpy as np
    s = Scenario.from_dict({**ROOT_SCENARIO, "dynamics": {
        "f": ["-0.5*sin(0.1*x1 - 0.2*x2) - 4.5", "-0.2*sin(0.3*x1 - 0.1*x2) - 4.5"],
        "g": [["1 + 0.02*x1", "0.02*x2"], ["0.02*x1", "-1 + 0.02*x2"]]}})
    dyn = s.dynamics()
    x, u = np.array([1.5, -2.0]), np.array([0.3, -4.0])
    f = np.array([-0.5 * np.sin(0.15 + 0.4) - 4.5, -0.2 * np.sin(0.45 + 0.2) - 4.5])
    g = np.array([[1.03, -0.04], [0.03, -1.04]])
    assert np.allclose(dyn.velocity(x, u), f + g @ u, atol=1e-12)


def test_eval_is_never_used_for_expressions():
    """An expression that would run code under eval is rejected before it can run."""
    marker = "/tmp/blind_planner_eval_marker"
    code = f"open('{marker}', 'w')"
    r = subprocess.run([sys.executable, "-c", (
        "from blind_planner.models.expressions import parse_expression\n"
        "from blind_planner.errors import ConfigError\n"
        f"try:\n    parse_expression({code!r}, 2, 'dynamics.f[0]')\n"
        "except ConfigError as e:\n    print('rejected')\n")],
        capture_output=True, text=True)
    assert "rejected" in r.stdout
    import os
    assert not os.path.exists(marker)
