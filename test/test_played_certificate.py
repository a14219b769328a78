"""Certify what is played (issue 14 item 3; docs/ARCHITECTURE.md §4.7 "Certify what is played").

The robust schedule replaces the volume-maximising vertex inputs; the label, Theta_reach, the
worst-case time and the paper's probabilities must describe the inputs the controller plays, and the
controller's feedback in a blind tile and the blind route must play those inputs.
"""

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import BlindAction
from blind_planner.blind.nominal_model import (
    certified_slack,
    certify_inputs,
    exit_time_bound,
    select_nominal_model,
)
from blind_planner.blind.schedule import Leg, robust_legs, robust_vertex_inputs
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel, ModelSet
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models

# A 4 x 3 grid of 1 m tiles (case-study dynamics), two blind tiles; only the start tile identified.
TINY = {"name": "tiny", "workspace": [[0, 4], [0, 3]], "input_bounds": [[-5, 5], [-5, 5]], "dynamics": "case_study",
        "lipschitz": {"L_df": 0.3, "L_g": 0.1}, "blind_regions": [[[1, 3], [1, 2]]], "start": [0.5, 1.5],
        "target": [3.5, 1.5], "partition": {"coarse_size": 1.0, "h_min": 1.0}, "risk": {"n_samples": 600}}
BOX = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
INPUTS = Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
DRIFT = AffineModel(np.zeros((2, 2)), np.eye(2), np.array([-1.0, 0.0]), BOX.center)
THETA = ModelSet(DRIFT, 0.05, 0.02, 0.1)


@pytest.fixture(scope="module")
def built():
    s = Scenario.from_dict(TINY)
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics(), [b.partition.locate(s.start)])
    return s, b, b.build(0)


def _radii(cs: ModelSet):
    return cs.eps_A, cs.eps_B, cs.eps_c


def test_certify_inputs_is_step_c_for_the_given_inputs():
    sol = select_nominal_model(BOX, 1, THETA, INPUTS)   # +x1: against the drift
    cert = certify_inputs(BOX, 1, THETA, INPUTS, sol.vertex_inputs)
    assert sol.admissible and cert.admissible
    assert cert.log_volume_ratio >= sol.log_volume_ratio - 1e-6   # the optimum over (C, rho) for these inputs
    assert np.min(certified_slack(BOX, 1, cert.certified.center, sol.vertex_inputs, _radii(cert.certified),
                                  0.05, 0.1)) >= -1e-9
    inside = [np.linalg.norm(getattr(cert.certified.center, k) - getattr(THETA.center, k)) + r <= e + 1e-9
              for k, r, e in (("A", cert.certified.eps_A, THETA.eps_A), ("B", cert.certified.eps_B, THETA.eps_B),
                              ("c", cert.certified.eps_c, THETA.eps_c))]
    assert all(inside)   # Theta_reach within Theta (paper eq. constraintsRadius)


def test_inputs_that_reach_nothing_or_leave_the_input_box_are_not_certified():
    still = np.zeros((4, 2))          # zero input: the drift carries the robot out through -x1, never +x1
    assert not certify_inputs(BOX, 1, THETA, INPUTS, still).admissible
    outside = np.full((4, 2), 6.0)
    assert "input box" in certify_inputs(BOX, 1, THETA, INPUTS, outside).message


def test_the_robust_inputs_break_the_volume_certificate_and_get_their_own(built):
    """Why: on some action the played (robust) inputs violate the vertex conditions of the volume
    maximiser's Theta_reach; every published certificate holds for the inputs published with it."""
    s, b, a = built
    broken = 0
    actions = [(t, x) for t in a.tiles.values() if t.blind for x in t.blind_actions]
    assert actions
    for tile, act in actions:
        theta = b.blind_model_set(tile.tile_id)
        sol = select_nominal_model(tile.box, act.facet, theta, b.input_box, side_margin=b.side_margin,
                                   exit_margin=b.blind_exit_margin)
        U, _ = robust_vertex_inputs(tile.box, act.facet, sol.model, b.input_box)
        assert act.played and act.certified is not None
        played_slack = certified_slack(tile.box, act.facet, act.certified.center, act.vertex_inputs,
                                       _radii(act.certified), b.side_margin, b.blind_exit_margin)
        assert np.min(played_slack) >= -1e-9
        assert act.worst_case_time == pytest.approx(
            exit_time_bound(tile.box, act.facet, act.certified.center, act.vertex_inputs, _radii(act.certified)))
        if U is not None and np.allclose(act.vertex_inputs, U):
            assert act.volume_inputs is not None and np.allclose(act.volume_inputs, sol.vertex_inputs)
            old = certified_slack(tile.box, act.facet, sol.certified.center, U, _radii(sol.certified),
                                  b.side_margin, b.blind_exit_margin)
            broken += np.min(old) < -1e-6
    assert broken >= 1


def test_played_inputs_survive_the_document_and_are_not_rechosen(built):
    _, b, a = built
    act = next(x for t in a.tiles.values() if t.blind for x in t.blind_actions if x.volume_inputs is not None)
    back = BlindAction.from_dict(act.to_dict())
    assert back.played and np.array_equal(back.vertex_inputs, act.vertex_inputs)
    assert np.array_equal(back.volume_inputs, act.volume_inputs)
    assert back.certified.to_dict() == act.certified.to_dict()
    tile = next(t for t in a.tiles.values() if act in t.blind_actions)
    fixed = Leg(tile.box, act.facet, act.nominal, act.volume_inputs, fixed=True)
    assert robust_legs([fixed], b.input_box)[0] is fixed        # a fixed leg keeps its inputs
    free = robust_legs([Leg(tile.box, act.facet, act.nominal, act.volume_inputs)], b.input_box)[0]
    assert not np.allclose(free.vertex_inputs, act.volume_inputs)  # (a free one would be re-chosen)
    d = act.to_dict()
    d["volume_inputs"] = [[0.0, 0.0]]
    with pytest.raises(ValueError, match="volume_inputs"):
        BlindAction.from_dict(d)


def test_the_paper_schedule_plays_and_certifies_the_volume_inputs():
    s = Scenario.from_dict(TINY, ["risk.schedule=paper"])
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics(), [b.partition.locate(s.start)])
    a = b.build(0)
    acts = [x for t in a.tiles.values() if t.blind for x in t.blind_actions]
    assert acts and all(x.played and x.volume_inputs is None for x in acts)
