"""Where the conditioned rollouts enter a facet (``risk.entry_states``; docs/ARCHITECTURE.md §4.7
"Entry-conditioned outcomes"): ``central`` (the facet centre and the points halfway to its corners) or
``facet`` (a midpoint grid over the whole facet, the expectation over an entry point uniform on it)."""

from types import SimpleNamespace

import numpy as np
import pytest
from test_entry_outcomes import B1, B2, TINY  # the 4 x 3 grid with two blind tiles

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import Abstraction
from blind_planner.blind import exit_probability as ep
from blind_planner.blind.schedule import MAX_SCHEDULE_TIME_S, Leg, build_schedule
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel, ModelSet
from blind_planner.scenario.config import _ENUMS, Scenario, ScenarioError
from blind_planner.tools.calibration import random_facet_points
from blind_planner.tools.oracle import identify_with_true_models


def test_the_grid_covers_the_facet_in_equal_strata(monkeypatch):
    box = Box(np.array([0.0, -1.0]), np.array([2.0, 1.0]))
    pts = ep.facet_grid_entry_states(box, 0)              # facet -x1: x1 = 0, x2 free over [-1, 1]
    assert pts.shape == (ep.ENTRY_GRID, 2)
    np.testing.assert_allclose(pts[:, 0], 0.0, atol=1e-8)
    np.testing.assert_allclose(np.sort(pts[:, 1]), [-0.8, -0.4, 0.0, 0.4, 0.8], atol=1e-8)
    top = ep.facet_grid_entry_states(box, 3, points=2)    # facet +x2: x2 = 1, x1 free over [0, 2]
    np.testing.assert_allclose(top, [[0.5, 1.0], [1.5, 1.0]], atol=1e-8)
    assert all(box.contains(p) for p in top)
    cube = Box(np.zeros(3), np.ones(3))
    grid = ep.facet_grid_entry_states(cube, 5, points=3)  # +x3: a 3 x 3 grid on the top face
    thirds = [1 / 6, 1 / 2, 5 / 6]
    np.testing.assert_allclose(grid, [[a, b, 1.0] for a in thirds for b in thirds], atol=1e-8)
    monkeypatch.setattr(ep, "ENTRY_GRID", 2)              # the default grid size is read at call time
    assert ep.entry_states_of(cube, 5, "facet").shape == (4, 3)
    with pytest.raises(ValueError, match="entry_facet"):
        ep.facet_grid_entry_states(box, 4)
    with pytest.raises(ValueError, match="points"):
        ep.facet_grid_entry_states(box, 0, points=0)
    with pytest.raises(ValueError, match="entry_states"):
        ep.entry_states_of(box, 0, "corners")


def test_a_step_in_the_outcome_is_weighed_by_facet_length_only_with_the_facet_grid():
    """Constant drift (1, 0.45) m/s across the unit box, no uncertainty: entered through -x1 at height y
    the state leaves +x1 iff y < 0.55 (by hand), so an entry uniform on the facet leaves +x1 with 0.55.
    The central states (y = 0.25, 0.5, 0.75) give 2/3; the grid (y = 0.1, ..., 0.9) gives 3/5."""
    box = Box(np.zeros(2), np.ones(2))
    model = AffineModel(np.zeros((2, 2)), np.zeros((2, 2)), np.array([1.0, 0.45]), box.center)
    sol = SimpleNamespace(admissible=True, model=model, vertex_inputs=np.zeros((4, 2)))
    theta = ModelSet(model, 0.0, 0.0, 0.0)
    p = {rule: ep.tile_entries_rollout_probabilities(box, 1, [0], sol, theta, 0.05, n_samples=500,
                                                     entry_rule=rule)[0].p for rule in ep.ENTRY_STATE_RULES}
    assert p["central"][1] == pytest.approx(2 / 3) and p["central"][3] == pytest.approx(1 / 3)
    assert p["facet"][1] == pytest.approx(3 / 5) and p["facet"][3] == pytest.approx(2 / 5)


def test_the_key_defaults_to_central_and_is_checked():
    assert Scenario.from_dict(TINY)["risk.entry_states"] == "central"
    assert Scenario.from_dict(TINY, ["risk.entry_states=facet"])["risk.entry_states"] == "facet"
    with pytest.raises(ScenarioError, match="risk.entry_states"):
        Scenario.from_dict(TINY, ["risk.entry_states=corners"])
    with pytest.raises(ScenarioError, match="risk.entry_states.*entry_outcomes: conditioned") as err:
        Scenario.from_dict(TINY, ["risk.entry_states=facet", "risk.entry_outcomes=pooled"])
    assert "resolved from" not in str(err.value)
    with pytest.raises(ScenarioError, match="resolved from risk.estimator: paper"):   # pooled by default there
        Scenario.from_dict(TINY, ["risk.entry_states=facet", "risk.estimator=paper"])
    paper = Scenario.from_dict(TINY, ["risk.entry_states=facet", "risk.estimator=paper",
                                      "risk.entry_outcomes=conditioned"])
    assert paper["risk.entry_states"] == "facet"
    assert tuple(_ENUMS["risk.entry_states"]) == ep.ENTRY_STATE_RULES


def _built(rule: str) -> tuple[Scenario, AbstractionBuilder, Abstraction]:
    s = Scenario.from_dict(TINY, [f"risk.entry_states={rule}"])
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics(), [b.partition.locate(s.start)])
    return s, b, b.build(0)


def test_the_builder_outcomes_match_an_entry_drawn_uniformly_on_the_facet():
    """Blind tile 5, exit +x1 (toward 6), with ``facet``: each entry facet's p against an independent
    Monte Carlo that draws its own uniform entry point per schedule (300 points x 20 models of Theta,
    rollout_exit_probabilities, other seeds), within 4 standard errors of the per-point means + 0.01
    (the midpoint rule's own error). ``central`` gives other outcomes: the rule reaches the builder."""
    s, b, a = _built("facet")
    _, _, a_central = _built("central")
    (act,) = [x for x in a.tiles[B1].blind_actions if x.facet == 1]
    (act_c,) = [x for x in a_central.tiles[B1].blind_actions if x.facet == 1]
    assert act.successor == B2 and set(act.entry_outcomes) == {0, 2, 3}
    assert any(abs(act.entry_outcomes[j][B2] - act_c.entry_outcomes[j][B2]) > 0.01 for j in act.entry_outcomes)
    box, theta = b.partition.box(B1), b.blind_model_set(B1)
    legs = [Leg(box, 1, act.nominal, act.vertex_inputs, fixed=True)]
    rng = np.random.default_rng(2026)
    for j in (0, 3):
        per_point = []
        for x0 in random_facet_points(box, j, 300, rng):
            schedule = build_schedule(x0, legs, s.dt, MAX_SCHEDULE_TIME_S)
            per_point.append(ep.rollout_exit_probabilities(box, schedule, theta, x0, 20,
                                                           int(rng.integers(1 << 31))).raw[1])
        mc, se = float(np.mean(per_point)), float(np.std(per_point) / np.sqrt(len(per_point)))
        assert abs(act.entry_outcomes[j][B2] - mc) <= 4 * se + 0.01, (j, act.entry_outcomes[j][B2], mc, se)
