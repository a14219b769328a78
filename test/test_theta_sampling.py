"""Sampling Theta with the law of the cross-tile errors (``risk.theta_sampling: empirical``,
docs/ARCHITECTURE.md §4.7 "Sampling Theta").

Theta certifies; the law only weighs the models the rollouts draw from it. Checked: the law's
definition on hand cases (pair usage, quantiles, samples on the law's shells), that the paper's volume
ratio ignores it, the configuration rule, the builder's use and cache rule, and the evidence the law
rests on: on the case study's own identified abstraction the truth lies about as far out in the blind
tiles' Theta as the identified tiles' errors reach in the Theta predicted from each other, and much
less far than a uniform sample of the set.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder, _radii_cover
from blind_planner.blind.exit_probability import paper_exit_probabilities, sample_model_set
from blind_planner.errors import ConfigError
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel, ModelSet, predicted_model_set
from blind_planner.models.prediction_error import (
    RADIUS_LAW_POINTS,
    PredictionError,
    cross_tile_prediction_error,
    inflated_model_set,
    radius_law,
)
from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models

IB = Box(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))


def _model(c, x_ref):
    return AffineModel(np.zeros((2, 2)), np.eye(2), np.array(c, dtype=float), np.array(x_ref, dtype=float))


def test_pair_usage_is_the_share_of_the_bound_the_residual_takes():
    """Three tiles on a line, L_df 0.1, L_g 0: 0 <-> 1 (1 m, drifts 0.3 apart) set e_A = 0.25 and use all of
    0.05 + 0.25; 0 <-> 2 (2 m, 0.3 apart) use 0.3 / (0.2 + 0.5); 1 <-> 2 (equal drifts) use nothing; with
    L_g 0 and equal B every input gives the same ratio."""
    models = {0: _model([0.0, 0.0], [0, 0]), 1: _model([0.3, 0.0], [1, 0]), 2: _model([0.3, 0.0], [2, 0])}
    err = cross_tile_prediction_error(models, 0.1, 0.0, IB)
    assert err.e_A == pytest.approx(0.25) and err.n_pairs == 6
    # pair order (0,1) (0,2) (1,0) (1,2) (2,0) (2,1), each at u = 0 and the 4 vertices (B equal: the same)
    per_pair = [1.0, 0.3 / 0.7, 1.0, 0.0, 0.3 / 0.7, 0.0]
    np.testing.assert_allclose(err.usage, np.repeat(per_pair, 5), atol=1e-12)
    assert cross_tile_prediction_error({0: models[0]}, 0.1, 0.0, IB).usage == ()


def test_radius_law_is_the_rounded_midpoint_quantiles_of_the_usage():
    err = PredictionError(0.0, 0.2, 4, (0.0, 0.1, 0.5, 1.0))
    law = radius_law(err)
    probs = (np.arange(RADIUS_LAW_POINTS) + 0.5) / RADIUS_LAW_POINTS
    expected = np.ceil(np.quantile([0.0, 0.1, 0.5, 1.0], probs) / 0.01 - 1e-9) * 0.01
    assert len(law) == RADIUS_LAW_POINTS and np.all(np.diff(law) >= 0)
    np.testing.assert_allclose(law, expected, atol=1e-12)
    assert min(law) >= 0.0 and max(law) <= 1.0
    assert radius_law(PredictionError()) == ()


def test_samples_lie_on_the_laws_shells_and_the_uniform_law_is_unchanged():
    centre = AffineModel(np.eye(2), np.eye(2), np.array([1.0, -1.0]), np.zeros(2))
    uniform = ModelSet(centre, 0.4, 0.2, 0.6)
    law = (0.1, 0.5, 0.9)
    A, B, c = sample_model_set(dataclasses.replace(uniform, radius_law=law), 30000, seed=3)
    qA = np.linalg.norm((A - centre.A).reshape(len(A), -1), axis=1) / 0.4
    qB = np.linalg.norm((B - centre.B).reshape(len(B), -1), axis=1) / 0.2
    qc = np.linalg.norm(c - centre.c, axis=1) / 0.6
    np.testing.assert_allclose(qA, qB, atol=1e-12)               # one fraction per sample, every ball
    np.testing.assert_allclose(qA, qc, atol=1e-12)
    values, counts = np.unique(np.round(qA, 9), return_counts=True)
    np.testing.assert_allclose(values, law)
    assert np.all(np.abs(counts / len(qA) - 1 / 3) < 4 * np.sqrt((1 / 3) * (2 / 3) / len(qA)))
    # directions are uniform: the mean offset of c is about zero
    assert np.all(np.abs((c - centre.c).mean(axis=0)) < 0.01)
    # without a law: the ball sampler as before (the same stream, the same draws)
    again = sample_model_set(uniform, 1000, seed=3)
    first = sample_model_set(uniform, 1000, seed=3)
    for x, y in zip(again, first):
        np.testing.assert_array_equal(x, y)
    assert np.max(np.linalg.norm(first[2] - centre.c, axis=1)) <= 0.6 + 1e-12
    with pytest.raises(ValueError, match="radius_law"):
        sample_model_set(dataclasses.replace(uniform, radius_law=(1.5,)), 10)


def test_the_papers_volume_ratio_ignores_the_law():
    box = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    theta = ModelSet(AffineModel(np.zeros((2, 2)), np.eye(2), np.array([-0.5, 0.0]), box.center), 0.3, 0.1, 0.4)
    inputs = np.tile([-1.0, 0.0], (4, 1))
    plain = paper_exit_probabilities(box, inputs, theta, 2000, seed=1)
    lawful = paper_exit_probabilities(box, inputs, dataclasses.replace(theta, radius_law=(0.0, 0.1)), 2000, seed=1)
    np.testing.assert_array_equal(plain.p, lawful.p)


TINY = {"name": "tiny", "workspace": [[0, 4], [0, 3]], "input_bounds": [[-5, 5], [-5, 5]], "dynamics": "case_study",
        "lipschitz": {"L_df": 0.3, "L_g": 0.1}, "blind_regions": [[[1, 3], [1, 2]]], "start": [0.5, 1.5],
        "target": [3.5, 1.5], "partition": {"coarse_size": 1.0, "h_min": 1.0}}


def test_empirical_sampling_needs_the_inflated_theta():
    with pytest.raises(ConfigError, match="risk.theta_sampling"):
        Scenario.from_dict(TINY, ["risk.theta_sampling=empirical", "risk.theta_inflation=none"])
    with pytest.raises(ConfigError, match="risk.theta_sampling"):
        Scenario.from_dict(TINY, ["risk.theta_sampling=gaussian"])
    assert Scenario.from_dict(TINY)["risk.theta_sampling"] == "uniform"


def test_the_builder_attaches_the_law_and_re_solves_when_it_moves():
    laws = {}
    for mode in ("uniform", "empirical"):
        s = Scenario.from_dict(TINY, [f"risk.theta_sampling={mode}", "risk.n_samples=500"])
        b = AbstractionBuilder(s)
        identify_with_true_models(b, s.dynamics(), [4, 0, 8])
        a = b.build(0)
        laws[mode] = b.blind_model_set(5).radius_law
        assert any(act.outcomes for act in a.tiles[5].blind_actions)
        if mode == "empirical":
            assert laws[mode] == radius_law(b._prediction_error) and len(laws[mode]) == RADIUS_LAW_POINTS
    assert laws["uniform"] == ()
    theta = ModelSet(_model([0.0, 0.0], [0, 0]), 0.1, 0.1, 0.1)
    law = tuple(np.linspace(0.1, 0.6, RADIUS_LAW_POINTS))
    with_law = dataclasses.replace(theta, radius_law=law)
    assert _radii_cover(with_law, dataclasses.replace(theta, radius_law=tuple(v + 0.05 for v in law)))
    assert not _radii_cover(with_law, dataclasses.replace(theta, radius_law=tuple(v + 0.15 for v in law)))
    assert not _radii_cover(theta, with_law) and not _radii_cover(with_law, theta)
    assert _radii_cover(theta, theta)


def _usage_in_theta(scenario, abstraction):
    """(truth's usage of the blind tiles' Theta, the law) on one abstraction: at each blind tile's centre and
    the inputs 0 and the input box's vertices, ``||v_true - v_centre|| / (eps_B ||u|| + eps_c)`` (the simulator's
    f and g as a referee only)."""
    dyn, ib = scenario.dynamics(), scenario.input_box
    L_df, L_g = float(scenario["lipschitz.L_df"]), float(scenario["lipschitz.L_g"])
    ident = {t.tile_id: t.model for t in abstraction.tiles.values() if t.model is not None}
    err = cross_tile_prediction_error(ident, L_df, L_g, ib)
    inputs = np.vstack([np.zeros(2), ib.vertices])
    truth = []
    for tile in (t for t in abstraction.tiles.values() if t.blind):
        centre = tile.box.center
        ref = min(ident, key=lambda t: (float(np.linalg.norm(ident[t].x_ref - centre)), t))
        d = float(np.linalg.norm(ident[ref].x_ref - centre))
        th = inflated_model_set(predicted_model_set(ident[ref], centre, L_df, L_g), tile.box, d, err, L_df, L_g)
        for u in inputs:
            gap = np.linalg.norm(dyn.velocity(centre, u) - (th.center.B @ u + th.center.c))
            truth.append(gap / (th.eps_B * np.linalg.norm(u) + th.eps_c))
    return np.asarray(truth), np.asarray(radius_law(err))


def test_the_truth_lies_where_the_law_puts_models_not_where_uniform_sampling_does():
    s = Scenario.load("config/case_study.yaml")
    seen = {}

    def observer(t_ns, x, observed, abstraction, policy):
        if abstraction is not None:
            seen[abstraction.version] = abstraction

    assert run_closed_loop(s, observer=observer).metrics["result"] == "succeeded"
    truth, law = _usage_in_theta(s, seen[max(seen)])
    assert law.size == RADIUS_LAW_POINTS
    # uniform over a ball of dimension d puts the median sample at 2^(-1/d) of the radius: 0.71 for c (d = 2)
    uniform_median = 2 ** -0.5
    assert np.median(truth) < 0.6 * uniform_median
    assert np.quantile(law, 0.25) <= np.median(truth) <= np.quantile(law, 0.75)
