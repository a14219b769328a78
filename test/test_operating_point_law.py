"""The operating-point law over a blind tile's Theta (``risk.theta_sampling: operating_point``,
docs/ARCHITECTURE.md §4.7 "Sampling Theta").

Checked: the cross-tile correction on hand-made fields (it recovers a linear field's gradient
exactly, and is zero where it cannot be checked), the samples (pinned at the operating input, carrying
the correction, never outside Theta), the identification results' operating inputs, the builder's
bookkeeping (stored, inherited on refinement, copied by snapshots, validated, part of the law and of
the cache rule), and the configuration rule.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from blind_planner.abstraction.builder import LAW_REFRESH, AbstractionBuilder, _radii_cover
from blind_planner.blind.exit_probability import sample_model_set
from blind_planner.errors import ConfigError, ShapeError
from blind_planner.models.affine import AffineModel, ModelSet
from blind_planner.models.identification import identify_affine
from blind_planner.models.prediction_error import OperatingPointLaw, operating_point_correction
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models

F = np.array([[0.3, -0.1], [0.2, 0.05]])     # 1/s, the gradient of the drift the ridge's A = 0 misses
G = np.array([[1.0, 0.2], [0.0, -1.0]])


def _field_model(x, B=G):
    """The model a tile at ``x`` identifies of ``xdot = F x + G u + f0`` with a zero (ridge) A."""
    x = np.asarray(x, dtype=float)
    return AffineModel(np.zeros((2, 2)), B, F @ x + np.array([-4.5, -4.5]), x)


def test_the_correction_recovers_a_linear_fields_gradient_and_shift():
    """Four tiles of a linear drift field identified with A = 0: every residual is F d_j, so E = F and
    the shift to a blind tile 2.5 m away is F (x_b - x_i), whatever the operating inputs (B equal)."""
    centres = {0: [0.5, 0.5], 1: [1.5, 0.5], 2: [0.5, 1.5], 3: [1.5, 1.5]}
    models = {t: _field_model(x) for t, x in centres.items()}
    inputs = {0: np.array([4.5, -4.5]), 1: np.array([4.0, -5.0]), 3: np.array([1.0, 2.0])}   # 2: unknown
    E, shift = operating_point_correction(models, inputs, 0, [3.0, -1.5])
    np.testing.assert_allclose(E, F, atol=1e-12)
    np.testing.assert_allclose(shift, F @ np.array([2.5, -2.0]), atol=1e-12)


def test_the_correction_compares_velocities_at_the_other_tiles_operating_inputs():
    """Tile 1's B differs by dB: its residual gains dB u_1 at its operating input (by hand: two more
    tiles with equal B keep E's second column; the first column absorbs dB u_1 / 1 m)."""
    dB = np.array([[0.05, 0.0], [0.0, 0.02]])
    models = {0: _field_model([0, 0]), 1: _field_model([1, 0], G + dB), 2: _field_model([0, 1]),
              3: _field_model([-1, 0])}
    u1 = np.array([4.0, -4.0])
    E, _ = operating_point_correction(models, {1: u1}, 0, [0, 0])
    # residuals: r1 = F[:, 0] + dB u1 at d = (1, 0); r2 = F[:, 1] at (0, 1); r3 = -F[:, 0] at (-1, 0)
    # least squares over d1, d3 on the first column: (r1 - r3) / 2 = F[:, 0] + dB u1 / 2
    np.testing.assert_allclose(E[:, 0], F[:, 0] + dB @ u1 / 2, atol=1e-12)
    np.testing.assert_allclose(E[:, 1], F[:, 1], atol=1e-12)


def test_the_correction_is_zero_where_no_fit_can_be_checked():
    line = {t: _field_model([t, 0.0]) for t in range(5)}            # collinear centres
    few = {t: _field_model(x) for t, x in enumerate([[0, 0], [1, 0], [0, 1]])}   # 2 others < n + 1
    for models in (line, few):
        E, shift = operating_point_correction(models, {}, 0, [5.0, 5.0])
        assert not E.any() and not shift.any()


CENTRE = AffineModel(np.zeros((2, 2)), G, np.array([-1.0, 0.5]), np.zeros(2))


def test_samples_are_pinned_at_the_operating_input():
    """Without a correction and with radii the pinned draws never leave: each sample's velocity at u_op
    differs from the centre's by exactly the c-draw of the plain law (same seed, same draws)."""
    u_op = np.array([4.5, -4.5])
    theta = ModelSet(CENTRE, 0.2, 0.1, 10.0, radius_law=(0.2, 0.5, 0.9))
    law = OperatingPointLaw(u_op, np.zeros((2, 2)), np.zeros(2))
    A0, B0, c0 = sample_model_set(theta, 4000, seed=5)
    A, B, c = sample_model_set(dataclasses.replace(theta, operating_law=law), 4000, seed=5)
    np.testing.assert_array_equal(A, A0)
    np.testing.assert_array_equal(B, B0)
    v_op = c + np.einsum("sij,j->si", B, u_op)
    np.testing.assert_allclose(v_op - (CENTRE.c + G @ u_op), c0 - CENTRE.c, atol=1e-12)
    # with radii where eps_B ||u_op|| matters (0.2 x 6.4 against 0.3), independent draws (the plain law)
    # move the velocity at u_op by dB u_op too: far more spread than the pinned ones
    near = dataclasses.replace(theta, eps_B=0.2, eps_c=0.3)
    _, B0, c0 = sample_model_set(near, 4000, seed=6)
    _, B, c = sample_model_set(dataclasses.replace(near, operating_law=law), 4000, seed=6)

    def spread(B, c):
        return np.median(np.linalg.norm(c + np.einsum("sij,j->si", B, u_op) - (CENTRE.c + G @ u_op), axis=1))

    assert spread(B0, c0) > 2 * spread(B, c)


def test_samples_carry_the_correction_and_stay_in_theta():
    E = np.array([[0.05, 0.0], [0.0, -0.05]])
    shift = np.array([0.1, -0.05])
    theta = ModelSet(CENTRE, 0.3, 0.1, 0.6)
    A, B, c = sample_model_set(dataclasses.replace(theta, operating_law=OperatingPointLaw(np.zeros(2), E, shift)),
                               20000, seed=2)
    # uniform directions about the corrected model: the mean deviation is the correction (clipping is
    # rare this far inside the balls and pulls the mean inwards only slightly)
    np.testing.assert_allclose((A - CENTRE.A).mean(axis=0), E, atol=0.01)
    np.testing.assert_allclose((c - CENTRE.c).mean(axis=0), shift, atol=0.02)
    # a correction beyond Theta: every sample is scaled back onto its balls
    far = OperatingPointLaw(np.array([5.0, -5.0]), 10 * np.eye(2), np.array([3.0, 0.0]))
    A, B, c = sample_model_set(dataclasses.replace(theta, operating_law=far), 2000, seed=3)
    assert np.linalg.norm((A - CENTRE.A).reshape(2000, -1), axis=1).max() <= 0.3 + 1e-12
    assert np.linalg.norm((B - CENTRE.B).reshape(2000, -1), axis=1).max() <= 0.1 + 1e-12
    assert np.linalg.norm(c - CENTRE.c, axis=1).max() <= 0.6 + 1e-12


def test_identification_results_carry_their_mean_input():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.05, 0.05, (12, 2))
    U = rng.uniform(-1, 1, (12, 2)) + np.array([4.5, -4.5])
    Xdot = X @ F.T + U @ G.T + np.array([-4.5, -4.5])
    res = identify_affine(X, U, Xdot, np.zeros(2))
    np.testing.assert_allclose(res.operating_input, U.mean(axis=0))
    assert identify_affine(X[:0], U[:0], Xdot[:0], np.zeros(2)).operating_input is None


TINY = {"name": "tiny", "workspace": [[0, 4], [0, 3]], "input_bounds": [[-5, 5], [-5, 5]], "dynamics": "case_study",
        "lipschitz": {"L_df": 0.3, "L_g": 0.1}, "blind_regions": [[[1, 3], [1, 2]]], "start": [0.5, 1.5],
        "target": [3.5, 1.5], "partition": {"coarse_size": 1.0, "h_min": 1.0}}


def test_operating_point_sampling_needs_the_inflated_theta():
    with pytest.raises(ConfigError, match="risk.theta_sampling"):
        Scenario.from_dict(TINY, ["risk.theta_sampling=operating_point", "risk.theta_inflation=none"])
    assert Scenario.from_dict(TINY, ["risk.theta_sampling=operating_point"])["risk.theta_sampling"] == "operating_point"


def test_the_builder_keeps_operating_inputs_and_attaches_the_law():
    s = Scenario.from_dict(TINY, ["risk.theta_sampling=operating_point", "risk.n_samples=300"])
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics(), [0, 4, 8, 11])
    u = {0: [4.5, -4.5], 4: [4.4, -4.6], 8: [4.6, -4.4], 11: [4.5, -4.4]}
    for tid, v in u.items():
        b.add_identified(tid, b.models[tid], None, v)
    with pytest.raises(ShapeError, match="operating_input of tile 4"):
        b.add_identified(4, b.models[4], None, [1.0, 2.0, 3.0])
    a = b.build(0)                                             # measures the cross-tile errors (the radius law)
    assert any(act.outcomes for act in a.tiles[5].blind_actions)
    theta = b.blind_model_set(5)
    ref = b.nearest_identified(b.partition.box(5).center)[0]
    law = theta.operating_law
    np.testing.assert_array_equal(law.operating_input, u[ref])
    E, shift = operating_point_correction(b.models, b.operating_inputs, ref, b.partition.box(5).center)
    np.testing.assert_array_equal(law.correction_A, E)
    np.testing.assert_array_equal(law.correction_c, shift)
    assert theta.radius_law                                   # the empirical law's fractions, too
    snap = b.snapshot()
    assert snap.operating_inputs.keys() == b.operating_inputs.keys() and snap.operating_inputs is not b.operating_inputs
    b.add_identified(4, b.models[4], None, None)               # unknown again
    assert 4 not in b.operating_inputs


def test_refined_children_inherit_the_operating_input_and_retired_tiles_lose_it():
    """A 2 m tile identified with an operating input is split by refining toward the target: its four
    children inherit its model and its operating input; the retired parent keeps neither."""
    scenario = {**TINY, "workspace": [[0, 4], [0, 4]], "blind_regions": [[[0, 1], [2, 3]]], "start": [0.5, 0.5],
                "target": [0.5, 3.5], "partition": {"coarse_size": 2.0, "h_min": 1.0}}
    s = Scenario.from_dict(scenario, ["risk.theta_sampling=operating_point"])
    b = AbstractionBuilder(s)
    tile = b.partition.locate([3.5, 0.5])
    identify_with_true_models(b, s.dynamics(), [tile])
    b.add_identified(tile, b.models[tile], None, [4.0, -4.0])
    assert b.refine_toward_target([3.5, 0.5]) and tile not in b.partition
    children = b.partition.children_of(tile)
    assert len(children) == 4 and tile not in b.operating_inputs
    for t in children:
        np.testing.assert_array_equal(b.operating_inputs[t], [4.0, -4.0])


def test_a_cached_result_is_re_solved_when_the_operating_law_moves():
    theta = ModelSet(CENTRE, 0.2, 0.1, 0.5, radius_law=(0.3,),
                     operating_law=OperatingPointLaw(np.array([4.0, -4.0]), np.zeros((2, 2)), np.zeros(2)))
    small = OperatingPointLaw(np.array([4.0, -4.0]), np.zeros((2, 2)), np.array([0.5 * LAW_REFRESH * 0.5, 0.0]))
    large = OperatingPointLaw(np.array([4.0, -4.0]), np.zeros((2, 2)), np.array([2 * LAW_REFRESH * 0.5, 0.0]))
    moved_input = OperatingPointLaw(np.array([4.0 + 2 * LAW_REFRESH * 0.5 / 0.1, -4.0]), np.zeros((2, 2)), np.zeros(2))
    assert _radii_cover(theta, dataclasses.replace(theta, operating_law=small))
    assert not _radii_cover(theta, dataclasses.replace(theta, operating_law=large))
    assert not _radii_cover(theta, dataclasses.replace(theta, operating_law=moved_input))
    assert not _radii_cover(theta, dataclasses.replace(theta, operating_law=None))


def test_on_the_case_study_the_correction_removes_most_of_the_large_errors(monkeypatch):
    """The case study flown with the law (it succeeds). At every blind tile, for the reference's operating
    input (the inputs that matter when flying against the drift), the truth's velocity error from Theta's
    centre and from the corrected one (the simulator's f and g as a referee only): the correction halves the
    largest errors (the tiles furthest along the field's gradient) and lowers the mean; where the error is
    already small it can add a few cm/s."""
    import blind_planner.cores.identification as core_module
    from blind_planner.run.in_process import run_closed_loop

    cores = []
    init = core_module.IdentificationCore.__init__

    def keep(self, *args, **kwargs):
        init(self, *args, **kwargs)
        cores.append(self)

    monkeypatch.setattr(core_module.IdentificationCore, "__init__", keep)
    s = Scenario.load("config/case_study.yaml", ["risk.theta_sampling=operating_point", "risk.n_samples=1000"])
    assert run_closed_loop(s).metrics["result"] == "succeeded"
    b, dyn = cores[0].builder, s.dynamics()
    plain, corrected = [], []
    for tile in b.partition.blind_ids():
        theta = b.blind_model_set(tile)
        law, c0 = theta.operating_law, theta.center
        assert law is not None and np.any(law.correction_c)
        x, u = b.partition.box(tile).center, law.operating_input
        error = dyn.velocity(x, u) - (c0.c + c0.B @ u)
        plain.append(np.linalg.norm(error))
        corrected.append(np.linalg.norm(error - law.correction_c))
    assert len(plain) >= 8
    assert max(corrected) < 0.6 * max(plain)
    assert np.mean(corrected) < 0.85 * np.mean(plain)
