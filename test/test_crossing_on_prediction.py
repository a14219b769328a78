"""Crossing an unidentified tile on its predicted certificate (``control.unidentified_tiles: cross_certified``;
docs/ARCHITECTURE.md §4.9 "Crossing on a prediction")."""

from __future__ import annotations

import json

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import CERTIFIED, Policy
from blind_planner.cores.controller import ControllerCore, Mode
from blind_planner.geometry.boxes import interpolate_vertex_values
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.scenario.config import Scenario
from blind_planner.tools.reachability_map import true_closed_loop_check_batch


def _world(mode: str = "cross_certified", *overrides: str):
    """The case study with only the start tile and its neighbours given their true linearisations: the
    other observed tiles are predicted from them (paper §III-A)."""
    s = Scenario.load("config/case_study.yaml",
                      ["risk.n_samples=200", f"control.unidentified_tiles={mode}", *overrides])
    b = AbstractionBuilder(s)
    dyn = s.dynamics()
    start = b.partition.locate(s.start)
    near = [start] + [nb.tile_id for k in range(2 * s.n) for nb in b.partition.neighbors(start, k)]
    for t in near:
        if not b.partition.is_blind(t):
            b.add_identified(t, true_affine_linearisation(dyn, b.partition.box(t).center))
    return s, b.build(0), set(near)


def _predicted_certified(abstraction, identified: set[int]):
    """(tile, action) for every CERTIFIED action of an unidentified observed tile."""
    return [(t, a) for t, info in abstraction.tiles.items() if not info.blind and info.model is None
            for a in info.observed_actions if a.label == CERTIFIED and t not in identified]


@pytest.fixture(scope="module")
def world():
    return _world()


def test_predicted_certificates_carry_controls_that_the_true_dynamics_obey(world):
    s, a, identified = world
    found = _predicted_certified(a, identified)
    assert len(found) >= 5                              # the drift-side tiles are certified by prediction
    lo = np.array([a.tiles[t].box.lo for t, _ in found])
    hi = np.array([a.tiles[t].box.hi for t, _ in found])
    controls = np.array([act.vertex_controls for _, act in found])
    assert np.all(np.isfinite(controls))
    assert np.all(controls >= s.input_box.lo - 1e-9) and np.all(controls <= s.input_box.hi + 1e-9)
    check = true_closed_loop_check_batch(lo, hi, controls, np.array([act.facet for _, act in found]),
                                         s.dynamics(), grid=11, facet_grid=21)
    assert np.all(check.ok)          # the truth lies in Theta, so the certificate holds for it
    # no controls where the prediction does not certify the facet
    for info in a.tiles.values():
        if not info.blind and info.model is None:
            for act in info.observed_actions:
                if info.facet_labels[act.facet] != CERTIFIED:
                    assert act.vertex_controls is None


def _policy_for(tile: int, action) -> Policy:
    return Policy(1, 0, 0, tile, {tile: (action.facet, action.successor)}, {tile: 1.0}, [tile, action.successor])


def test_the_controller_crosses_with_the_predicted_reach_law(world):
    s, a, identified = world
    tile, action = next((t, act) for t, act in _predicted_certified(a, identified)
                        if not a.tiles[act.successor].blind)
    x = a.tiles[tile].box.center
    core = ControllerCore(s)
    out = core.step(0, x, a, _policy_for(tile, action), np.array([1.0, 0.0]))
    assert out.mode is Mode.REACH and out.tile == tile
    assert np.allclose(out.u, interpolate_vertex_values(a.tiles[tile].box, action.vertex_controls, x))
    assert [e["event"] for e in out.events].count("predicted_reach") == 1
    again = core.step(50_000_000, x, a, _policy_for(tile, action), np.array([1.0, 0.0]))
    assert again.mode is Mode.REACH and "predicted_reach" not in [e["event"] for e in again.events]


def test_identify_mode_keeps_the_papers_rule():
    # no predicted controls are published, and the controller identifies the tile
    s, a, identified = _world("identify")
    found = _predicted_certified(a, identified)
    assert found and all(act.vertex_controls is None for _, act in found)
    tile, action = found[0]
    out = ControllerCore(s).step(0, a.tiles[tile].box.center, a, _policy_for(tile, action), np.array([1.0, 0.0]))
    assert out.mode is Mode.IDENTIFY and np.array_equal(out.u, [1.0, 0.0])


def test_only_a_certified_action_is_crossed(world):
    # the same controls under any other label (an edge demoted to uncertain because its facet is larger
    # than the neighbour's, paper §III-C, keeps them) are not played: the tile is identified first
    import dataclasses

    s, a, identified = world
    tile, action = _predicted_certified(a, identified)[0]
    info = a.tiles[tile]
    demoted = dataclasses.replace(action, label="uncertain")
    actions = [demoted if o is action else o for o in info.observed_actions]
    info_copy = dataclasses.replace(info, observed_actions=actions)
    tiles = dict(a.tiles)
    tiles[tile] = info_copy
    a2 = dataclasses.replace(a, tiles=tiles)
    out = ControllerCore(s).step(0, info.box.center, a2, _policy_for(tile, demoted), np.array([1.0, 0.0]))
    assert out.mode is Mode.IDENTIFY


def test_a_tile_leading_into_a_blind_tile_is_identified_first(world):
    # the blind schedule starts from a one-step prediction with the last tile's model, and dead reckoning
    # needs that model to tell sight loss from a dropout
    s, a, identified = world
    into_blind = [(t, act) for t, act in _predicted_certified(a, identified) if a.tiles[act.successor].blind]
    into_sight = [(t, act) for t, act in _predicted_certified(a, identified) if not a.tiles[act.successor].blind]
    assert into_blind and into_sight
    tile, action = into_blind[0]
    out = ControllerCore(s).step(0, a.tiles[tile].box.center, a, _policy_for(tile, action), np.array([1.0, 0.0]))
    assert out.mode is Mode.IDENTIFY


def test_a_re_entry_is_a_new_crossing(world):
    s, a, identified = world
    tile, action = next((t, act) for t, act in _predicted_certified(a, identified)
                        if not a.tiles[act.successor].blind)
    policy = _policy_for(tile, action)
    core = ControllerCore(s)
    inside, outside = a.tiles[tile].box.center, a.tiles[action.successor].box.center
    events = []
    for k, x in enumerate((inside, outside, inside)):
        events += [e["event"] for e in core.step(k * 50_000_000, x, a, policy, None).events]
    assert events.count("predicted_reach") == 2


def test_the_goal_tile_is_identified_for_the_final_approach(world):
    s, a, identified = world
    tile, action = next((t, act) for t, act in _predicted_certified(a, identified)
                        if not a.tiles[act.successor].blind)
    box = a.tiles[tile].box
    policy = _policy_for(tile, action)
    policy.goal = box.center.tolist()           # a run-time goal in this tile: the final approach needs its model
    out = ControllerCore(s).step(0, box.center + 0.3, a, policy, np.array([1.0, 0.0]))
    assert out.mode is Mode.IDENTIFY


def test_no_crossing_on_a_prediction_from_a_noisy_reference():
    # a reference fitted on noisy poses carries a bound the predicted Theta does not include: its
    # certificates are planned with, not crossed on
    from blind_planner.models.identification import IdentificationError

    s = Scenario.load("config/case_study.yaml", ["risk.n_samples=200", "control.unidentified_tiles=cross_certified"])
    b = AbstractionBuilder(s)
    start = b.partition.locate(s.start)
    model = true_affine_linearisation(s.dynamics(), b.partition.box(start).center)
    b.add_identified(start, model, IdentificationError(0.01, 0.01, np.zeros(s.m), 0.01))
    a = b.build(0)
    certified = _predicted_certified(a, {start})
    assert certified                                   # still planned with
    assert all(act.vertex_controls is None for _, act in certified)


def test_closed_loop_crosses_tiles_on_their_prediction():
    from blind_planner.run.in_process import run_closed_loop
    from blind_planner.tools.crossing_soundness import check_crossings, predicted_crossings

    s = Scenario.load("config/case_study.yaml", ["risk.n_samples=500", "control.unidentified_tiles=cross_certified"])
    seen = {}

    def observer(t_ns, x, observed, abstraction, policy):
        if abstraction is not None:
            seen[abstraction.version] = abstraction

    crossed = run_closed_loop(s, observer=observer)
    assert crossed.metrics["success"]
    # soundness with the models the run FITTED (not true linearisations): every predicted certificate with
    # controls in any abstraction the run built holds under the true dynamics (with 4 samples per fit, 2 of
    # them did not before the crossing Theta was widened by the cross-tile error, docs/ARCHITECTURE.md §4.9)
    crossings = predicted_crossings(seen.values())
    assert len(crossings) >= 20
    assert np.all(check_crossings(crossings, s).ok)
    assert crossed.metrics["tiles_crossed_on_prediction"] >= 1
    assert crossed.metrics["tiles_crossed_on_prediction"] == sum(e["event"] == "predicted_reach"
                                                                 for e in crossed.events)
    paper = run_closed_loop(Scenario.load("config/case_study.yaml",
                                          ["risk.n_samples=500", "control.unidentified_tiles=identify"]))
    assert paper.metrics["success"] and paper.metrics["tiles_crossed_on_prediction"] == 0
    # the crossed tile was not identified on the way: fewer identifications than with the paper's rule
    assert crossed.metrics["identified_tiles"] < paper.metrics["identified_tiles"]


def test_crossing_controls_must_hold_for_theta_widened_by_the_cross_tile_error(monkeypatch):
    """The identified references' cross-tile error widens the predicted Theta a tile is crossed on: the
    labels stay the paper's prediction, the controls are the widened Theta's (none where it fails), and
    ``risk.theta_inflation: none`` keeps the paper's radii for crossing too."""
    import blind_planner.abstraction.builder as builder_module
    from blind_planner.models.prediction_error import PredictionError

    _, plain, identified = _world()
    monkeypatch.setattr(builder_module, "cross_tile_prediction_error",
                        lambda *args, **kwargs: PredictionError(0.0, 0.5, 2))
    _, huge, _ = _world()
    found = _predicted_certified(plain, identified)
    assert found and all(act.vertex_controls is not None for _, act in found)
    assert _predicted_certified(huge, identified) and all(
        act.vertex_controls is None for _, act in _predicted_certified(huge, identified))
    assert {(t, a.facet) for t, a in _predicted_certified(huge, identified)} == {(t, a.facet) for t, a in found}
    monkeypatch.setattr(builder_module, "cross_tile_prediction_error",
                        lambda *args, **kwargs: PredictionError(0.0, 0.02, 2))
    _, small, _ = _world()
    kept = [(t, a) for t, a in _predicted_certified(small, identified) if a.vertex_controls is not None]
    assert 0 < len(kept) <= len(found)


def test_paper_radii_for_crossing_without_theta_inflation(monkeypatch):
    import blind_planner.abstraction.builder as builder_module
    from blind_planner.models.prediction_error import PredictionError

    monkeypatch.setattr(builder_module, "cross_tile_prediction_error",
                        lambda *args, **kwargs: PredictionError(0.0, 0.5, 2))
    _, a, identified = _world("cross_certified", "risk.theta_inflation=none")
    found = _predicted_certified(a, identified)
    assert found and all(act.vertex_controls is not None for _, act in found)


def test_the_soundness_tool_reports_every_predicted_crossing(tmp_path):
    from blind_planner.tools.crossing_soundness import main

    out = tmp_path / "rows.json"
    code = main(["--scenario", "config/ci_small.yaml", "--lambdas", "1", "--json", str(out)])
    (row,) = json.loads(out.read_text())
    assert row["scenario"] == "config/ci_small.yaml" and row["lambda"] == 1.0 and row["result"] == "succeeded"
    assert row["certificates"] > 0 and row["hold"] == row["certificates"] and row["failed"] == []
    assert code == 0
