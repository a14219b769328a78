"""Short pose dropouts (``control.max_dropout_steps``): dead reckoning instead of sight loss.

Core level, no ROS: the controller on an oracle abstraction (true linearisations stand in for
identification), the identification core driven by the true dynamics, and one in-process closed
loop with random gate drops.
"""

import numpy as np
import yaml
from dropout_events import ENDINGS, dropout_endings

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.cores.controller import ControllerCore, Mode
from blind_planner.cores.dead_reckoning import DropoutTracker
from blind_planner.cores.identification import IdentificationCore
from blind_planner.cores.sim import compile_velocity_field, kinematic_substeps, rk4_integrate
from blind_planner.geometry.boxes import interpolate_vertex_values
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.run.in_process import run_closed_loop
from blind_planner.run.results import RunResult
from blind_planner.scenario.config import Scenario, node_parameter_files

DT_NS = 50_000_000


def _with(s: Scenario, *overrides: str) -> Scenario:
    return Scenario.from_dict(s.data, list(overrides))


def _truth(s: Scenario):
    """One control period of the true dynamics (the simulator's kinematic integrator; tests only)."""
    field, sub = compile_velocity_field(s.dynamics()), kinematic_substeps(s.dt)
    return lambda x, u: rk4_integrate(field, x, u, s.dt, sub)


def _names(events) -> list[str]:
    return [e["event"] for e in events]


# -- configuration ---------------------------------------------------------------------------------
def test_default_is_three_and_reaches_the_nodes(tmp_path):
    s = Scenario.load("config/ci_small.yaml")
    assert s["control.max_dropout_steps"] == 3   # chosen from the loss figures (docs/RELIABILITY.md)
    # Identification and controller build their cores from the resolved scenario file.
    params = node_parameter_files(_with(s, "control.max_dropout_steps=5"), tmp_path)
    for node in ("identification", "controller"):
        p = yaml.safe_load(params[node].read_text())["/**"]["ros__parameters"]
        assert Scenario.load(p["scenario_file"])["control.max_dropout_steps"] == 5


# -- the tracker -----------------------------------------------------------------------------------
def test_tracker_rules(oracle_world):
    s, a, p = oracle_world
    x = np.asarray(s.start)
    u = np.zeros(s.m)
    t = DropoutTracker(2, s.dt)
    assert t.observed(x, a) == 0
    assert t.missing(u) and t.missing(u) and t.in_dropout        # two missing poses: a dropout
    assert not t.missing(u) and not t.in_dropout and t.lost       # the third: sight loss ...
    assert not t.missing(u)                                       # ... until the next pose
    assert t.observed(x, a) == 0                                  # a lost gap is no dropout
    assert t.missing(u) and t.observed(x, a) == 1
    assert not DropoutTracker(0, s.dt).missing(u)                 # 0: every missing pose is sight loss
    # steps it never saw (lost in real time): no dead reckoning across them, until the next pose
    skipped = DropoutTracker(3, s.dt)
    skipped.observed(x, a)
    assert skipped.missing(u) and skipped.in_dropout
    state = skipped.state.copy()
    skipped.skipped(1)
    assert not skipped.missing(u) and skipped.lost and np.array_equal(skipped.state, state)
    assert skipped.observed(x, a) == 0 and skipped.missing(u)     # a pose ends it: dead reckoning again
    # A tile without an identified model: no prediction, the last pose is kept.
    no_model = DropoutTracker(3, s.dt)
    a_unidentified = AbstractionBuilder(s).build(0)
    no_model.observed(x, a_unidentified)
    assert no_model.model is None and no_model.missing(u) and np.array_equal(no_model.state, x)


# -- controller ------------------------------------------------------------------------------------
def test_limit_zero_a_single_drop_is_sight_loss(oracle_world):
    s, a, p = oracle_world
    core = ControllerCore(_with(s, "control.max_dropout_steps=0"))   # the paper's behaviour
    assert core.step(0, np.asarray(s.start), a, p, None).mode is Mode.REACH
    out = core.step(DT_NS, None, a, p, None)
    assert "sight_lost" in _names(out.events) and "dropout" not in _names(out.events)
    assert out.mode in (Mode.BLIND_OPEN_LOOP, Mode.RECOVER)


def test_single_drop_keeps_reach_and_dead_reckons(oracle_world):
    s, a, p = oracle_world
    step = _truth(s)
    core = ControllerCore(_with(s, "control.max_dropout_steps=3"))
    x0 = np.asarray(s.start)
    out0 = core.step(0, x0, a, p, None)
    assert out0.mode is Mode.REACH
    x1 = step(x0, out0.u)
    out1 = core.step(DT_NS, None, a, p, None)
    assert out1.events == [{"event": "dropout", "steps": 1}]     # no sight loss, no mode change
    assert out1.mode is Mode.REACH and out1.tile == out0.tile and not out1.tile_blind
    pred = core.dropouts.state
    # Dead reckoning vs the truth: within the model's error over the tile (docs/ARCHITECTURE.md §9.3), ~1 % of the
    # distance travelled (holding the last pose would be 100 %).
    err = np.linalg.norm(pred - x1)
    assert err < 1e-2 and err < 0.02 * np.linalg.norm(x1 - x0), (pred, x1)
    info = a.tiles[out0.tile]
    action = next(o for o in info.observed_actions if (o.facet, o.successor) == p.actions[out0.tile])
    assert np.allclose(out1.u, interpolate_vertex_values(info.box, action.vertex_controls, pred))
    x2 = step(x1, out1.u)
    out2 = core.step(2 * DT_NS, x2, a, p, None)
    assert {"event": "dropout_recovered", "steps": 1} in out2.events
    assert "sight_regained" not in _names(out2.events) and out2.mode is Mode.REACH


def test_gap_longer_than_the_limit_becomes_sight_loss(oracle_world):
    s, a, p = oracle_world
    step = _truth(s)
    core = ControllerCore(_with(s, "control.max_dropout_steps=3"))
    x = np.asarray(s.target) + np.array([0.3, 0.1])               # final approach: slow, stays in the tile
    out = core.step(0, x, a, p, None)
    assert out.mode is Mode.FINAL_APPROACH
    events = []
    for k in range(1, 4):                                         # three missing poses: a dropout
        x = step(x, out.u)
        out = core.step(k * DT_NS, None, a, p, None)
        events += out.events
        assert out.mode is Mode.FINAL_APPROACH
        assert np.linalg.norm(core.dropouts.state - x) < 1e-2 * k
    assert events == [{"event": "dropout", "steps": 1}]
    x = step(x, out.u)
    out = core.step(4 * DT_NS, None, a, p, None)                  # the fourth: sight loss from here on
    assert "sight_lost" in _names(out.events) and out.mode in (Mode.BLIND_OPEN_LOOP, Mode.RECOVER)
    back = core.step(5 * DT_NS, step(x, out.u), a, p, None)
    assert "sight_regained" in _names(back.events) and "dropout_recovered" not in _names(back.events)


def _same_as_limit_zero(s, a, p, x, n_missing: int = 2):
    """Drive a max=3 and a max=0 controller through the same steps: the same outputs (today's
    sight loss). Returns the max=3 controller and its outputs."""
    outs, cores = [], []
    for limit in (3, 0):
        core = ControllerCore(_with(s, f"control.max_dropout_steps={limit}"))
        seq = [core.step(0, x, a, p, None)]
        seq += [core.step(k * DT_NS, None, a, p, None) for k in range(1, 1 + n_missing)]
        outs.append(seq)
        cores.append(core)
    for o3, o0 in zip(*outs):
        assert o3.mode is o0.mode and np.array_equal(o3.u, o0.u) and o3.events == o0.events
    return cores[0], outs[0]


def test_last_pose_in_a_blind_tile_is_sight_loss(oracle_world):
    s, a, p = oracle_world
    blind_tile = next(t for t in p.route if a.tiles[t].blind)
    core, seq = _same_as_limit_zero(s, a, p, a.tiles[blind_tile].box.center)
    assert seq[0].tile_blind and core.dropouts.tile_blind and core.dropouts.lost
    assert "sight_lost" in _names(seq[1].events)
    assert not any("dropout" in _names(o.events) for o in seq)


def test_prediction_into_a_blind_tile_is_sight_loss(oracle_world):
    s, a, p = oracle_world
    first_blind = next(i for i, t in enumerate(p.route) if a.tiles[t].blind)
    last_obs = p.route[first_blind - 1]
    facet, _ = p.actions[last_obs]
    box = a.tiles[last_obs].box
    x = box.facet_center(facet) + 0.02 * (box.center - box.facet_center(facet))   # about to cross
    core, seq = _same_as_limit_zero(s, a, p, x)
    assert not a.tiles[seq[0].tile].blind and not core.dropouts.tile_blind   # last pose: observed tile
    assert core.dropouts.lost                                     # lost on the prediction, not the limit
    assert "sight_lost" in _names(seq[1].events) and seq[1].mode is Mode.BLIND_OPEN_LOOP


# -- identification --------------------------------------------------------------------------------
def _identify(s: Scenario, drops: set[int], n_steps: int):
    """Identification and controller on the true dynamics (no planner: IDENTIFY, then HOLD)."""
    step = _truth(s)
    ident, ctrl = IdentificationCore(s), ControllerCore(s)
    x, u_prev, abstraction, log = s.start.copy(), None, None, []
    for k in range(n_steps):
        meas = None if k in drops else x.copy()
        io = ident.step(k * DT_NS, meas, u_prev)
        abstraction = io.abstraction or abstraction
        out = ctrl.step(k * DT_NS, meas, abstraction, None, io.excitation_u)
        # Both cores take the same decision on every missing pose.
        assert ident.dropouts.in_dropout == ctrl.dropouts.in_dropout
        log.append({"io": io, "out": out, "identifier": ident.identifier})
        x, u_prev = step(x, out.u), out.u
    return ident, log


NO_BLIND = "blind_regions=[]"     # identification only: no blind-tile solves, fast


def test_identification_limit_zero_a_drop_ends_the_identifier():
    s = Scenario.load("config/ci_small.yaml", [NO_BLIND, "control.max_dropout_steps=0"])
    _, log = _identify(s, {3}, 5)
    assert log[2]["identifier"] is not None
    assert log[3]["identifier"] is None and log[3]["io"].tile is None
    assert log[4]["identifier"] is not log[2]["identifier"]               # a fresh one
    assert "tile_entry" in _names(log[4]["io"].events)


def test_identification_keeps_the_identifier_over_a_dropout():
    s = Scenario.load("config/ci_small.yaml", [NO_BLIND, "control.max_dropout_steps=3"])
    ident, log = _identify(s, {3}, 5)
    first = log[2]["identifier"]
    assert first is not None and all(e["identifier"] is first for e in log[3:])
    assert log[3]["io"].tile == log[2]["io"].tile and log[3]["io"].excitation_u is None
    assert log[3]["io"].events == [] and log[3]["out"].mode is Mode.IDENTIFY
    assert np.array_equal(log[3]["out"].u, log[2]["out"].u)                 # repeats the last command
    assert "tile_entry" not in _names(log[4]["io"].events)
    assert {"event": "dropout_recovered", "steps": 1} in log[4]["out"].events
    # Fed steps 0..3; the pairs (2, 3) and (3, 4) span the gap: only (0, 1), (1, 2) are samples.
    X, U, Xdot = first.samples()
    assert first.n_steps == 4 and X.shape[0] == 2


def test_identifications_over_dropouts_still_fit_the_truth():
    """A one-step gap in the first (prior-less) identification and a two-step gap in the second."""
    s = Scenario.load("config/ci_small.yaml", [NO_BLIND, "control.max_dropout_steps=3"])
    ident, log = _identify(s, {3, 11, 12}, 20)
    done = [e for r in log for e in r["io"].events if e["event"] == "tile_identified"]
    # the prior-less one is the bootstrap, handed over as the next one's prior (identification.bootstrap)
    boot = [e for r in log for e in r["io"].events if e["event"] == "identification_bootstrap"]
    assert len(done) + len(boot) == 2 and not any("identification_abandoned" in _names(r["io"].events) for r in log)
    models = [ident.builder.models[e["tile"]] for e in done] + ([ident.bootstrap_model] if boot else [])
    for model in models:
        truth = true_affine_linearisation(s.dynamics(), model.x_ref)
        # A sample spanning a gap would be off by metres per second; these are ordinary fits.
        assert np.linalg.norm(model.B - truth.B) < 0.1 and np.linalg.norm(model.c - truth.c) < 0.2, model


# -- closed loop -----------------------------------------------------------------------------------
def test_closed_loop_with_random_drops_succeeds_with_dropouts():
    s = Scenario.load("config/ci_small.yaml", ["gate.drop_probability=0.05", "control.max_dropout_steps=3"])
    res = run_closed_loop(s)
    assert res.result is RunResult.SUCCEEDED, res.failure_reason
    names = _names(res.events)
    endings = dropout_endings(names)
    assert endings.count("dropout_recovered") >= 1
    # every gap here was short: bridged, or it ran into the blind region and the blind logic took over
    assert set(endings) <= set(ENDINGS) and names.count("dropout_recovered") == endings.count("dropout_recovered")
    assert res.metrics["dropouts"] == names.count("dropout")              # the run record counts them too
    box = s.blind_regions[0]
    starts = [e["t"] for e in res.events if e["event"] == "dropout"]
    for t, end in zip(starts, endings):
        if end == "sight_lost":                                            # the gap ended inside the box
            k = int(round(t / s.dt))
            assert any(box.contains(r.x) for r in res.rows[k:k + 4])
    # Outside the blind box a missing pose never started the blind logic.
    assert all(r.mode not in ("BLIND_OPEN_LOOP", "RECOVER") for r in res.rows if not box.contains(r.x))
