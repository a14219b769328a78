"""Edge weights (paper §III-C): hand-computed time bounds, entropies and exploratory weights."""

import math

import numpy as np
import pytest

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box, barycentric_weights
from blind_planner.models.affine import AffineModel
from blind_planner.reach.edge_weights import (
    binary_entropy,
    certified_time_bound,
    exit_extent,
    expected_information_gain,
    nominal_crossing_time,
    time_bound,
    uncertain_edge_weight,
    uncertain_edge_weights,
)
from blind_planner.reach.facet import ModelBatch, facet_reachability, tile_facet_reachability


def test_exit_extent_is_box_size_along_the_normal():
    lo = np.array([[0.0, 1.0], [-2.0, -2.0]])
    hi = np.array([[2.0, 1.5], [2.0, 2.0]])
    np.testing.assert_allclose(exit_extent(lo, hi), [[2, 2, 0.5, 0.5], [4, 4, 4, 4]])


def test_time_bound_hand_cases():
    # Tile [0,2] x [0,1], exit +x1 with c1 = 0.5 m/s: (beta - alpha) / c1 = 2 / 0.5 = 4 s.
    tb = certified_time_bound(np.array([[0.0, 0.0]]), np.array([[2.0, 1.0]]), np.array([[np.nan, 0.5, 0.25, 0.0]]))
    np.testing.assert_allclose(tb, [[np.inf, 4.0, 4.0, np.inf]])
    assert time_bound(1.0, -0.1) == np.inf


def test_time_bound_from_reachability_single_integrator():
    # xdot = u, |u_i| <= 1, tile [0,1]^2: max exit speed 1 at every vertex, so T <= 1 s, and the
    # closed-form alpha/beta of the paper give the same as the tile size.
    box = Box(np.zeros(2), np.ones(2))
    model = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), box.center)
    r = tile_facet_reachability(box, model, Box(-np.ones(2), np.ones(2)))
    np.testing.assert_allclose(certified_time_bound(box.lo[None], box.hi[None], r.exit_speed_min), 1.0)


def test_nominal_crossing_time_hand_cases():
    # Constant field xdot = c = (0.5, -0.25) (u = 0) in the tile [0,2] x [0,1]: +x1 takes 2 / 0.5 = 4 s,
    # -x2 takes 1 / 0.25 = 4 s; -x1 and +x2 are never reached (inf).
    lo, hi = np.array([[0.0, 0.0]]), np.array([[2.0, 1.0]])
    U = np.zeros((1, 4, 4, 2))
    B, xr = np.eye(2)[None], np.zeros((1, 2))
    t = nominal_crossing_time(lo, hi, np.zeros((1, 2, 2)), B, np.array([[0.5, -0.25]]), xr, U)
    np.testing.assert_allclose(t, [[np.inf, 4.0, 4.0, np.inf]])
    # xdot1 = 0.2 + 0.5 x1 along x1 alone: w ln(v1/v0) / (v1 - v0) with v0 = 0.2, v1 = 1.2, w = 2.
    A = np.array([[[0.5, 0.0], [0.0, 0.0]]])
    t = nominal_crossing_time(lo, hi, A, B, np.array([[0.2, 0.0]]), xr, U, steps=200)
    assert t[0, 1] == pytest.approx(2.0 * math.log(1.2 / 0.2) / 1.0, rel=1e-4)
    with pytest.raises(ShapeError, match="vertex_controls"):
        nominal_crossing_time(lo, hi, A, B, np.array([[0.2, 0.0]]), xr, np.zeros((1, 4, 2, 2)))


def _euler_crossing_time(box: Box, model: AffineModel, U: np.ndarray, k: int, dt: float = 1e-4) -> float:
    """Independent reference: explicit Euler in time with the pointwise barycentric interpolation."""
    axis, side = k // 2, k % 2
    x = box.center.copy()
    x[axis] = box.hi[axis] if side == 0 else box.lo[axis]
    t = 0.0
    while (x[axis] < box.hi[axis]) if side == 1 else (x[axis] > box.lo[axis]):
        u = barycentric_weights(box, np.clip(x, box.lo, box.hi)) @ U
        x = x + dt * (model.A @ (x - model.x_ref) + model.B @ u + model.c)
        t += dt
        assert t < 100.0
    return t


def test_nominal_crossing_time_matches_a_time_stepped_closed_loop_and_is_below_the_paper_bound():
    # A coupled model (drift against +x1, cross terms in A and B) with the reach law the builder chooses.
    box = Box(np.array([1.0, -2.0]), np.array([2.0, -1.0]))
    model = AffineModel(np.array([[0.3, 0.2], [-0.1, 0.4]]), np.array([[1.0, 0.1], [0.05, 0.9]]),
                        np.array([-3.5, -1.0]), box.center)
    fr = facet_reachability(box.lo[None], box.hi[None], ModelBatch.from_models([model]), Box(-5 * np.ones(2),
                                                                                               5 * np.ones(2)))
    assert fr.feasible[0].sum() >= 2
    t = nominal_crossing_time(box.lo[None], box.hi[None], model.A[None], model.B[None], model.c[None],
                              model.x_ref[None], fr.vertex_controls)
    bound = certified_time_bound(box.lo[None], box.hi[None], fr.exit_speed_min)
    for k in np.flatnonzero(fr.feasible[0]):
        ref = _euler_crossing_time(box, model, fr.vertex_controls[0, k], k)
        assert t[0, k] == pytest.approx(ref, rel=2e-3, abs=2e-3)
        assert t[0, k] <= bound[0, k] + 1e-9
    assert np.all(np.isinf(t[0, ~fr.feasible[0]]))


def test_binary_entropy_values():
    np.testing.assert_allclose(binary_entropy([0.0, 0.5, 1.0]), [0.0, math.log(2), 0.0])
    p = 0.2
    assert binary_entropy(p) == pytest.approx(-(p * math.log(p) + (1 - p) * math.log(1 - p)))
    with pytest.raises(ValueError):
        binary_entropy(1.5)


def test_expected_information_gain_and_weights_hand_computed():
    # Tiles 0 -> 1 (uncertain), 1 has uncertain out-edges 1->2, 1->3, 1->0 and a certified 1->4.
    edge_from = [0, 1, 1, 1, 1, 2]
    edge_to = [1, 2, 3, 0, 4, 1]
    uncertain = [True, True, True, True, False, True]
    ig = expected_information_gain(edge_from, edge_to, uncertain)
    ln2 = math.log(2)
    assert ig[0] == pytest.approx(0.5 * 3 * ln2)  # three uncertain out-edges of tile 1, H = ln 2 each
    assert ig[1] == pytest.approx(0.5 * 1 * ln2)  # tile 2 has one uncertain out-edge (2 -> 1)
    assert ig[2] == pytest.approx(0.0)  # tile 3 has none
    assert ig[3] == pytest.approx(0.5 * ln2)  # back to tile 0: its one uncertain edge 0 -> 1
    w = uncertain_edge_weights(edge_from, edge_to, uncertain, length=1.0, C_u=8.0, beta_u=0.4)
    assert w[0] == pytest.approx(8.0 / (1 + 0.4 * 1.5 * ln2))
    assert w[2] == pytest.approx(8.0)
    assert np.isnan(w[4])
    # A prior changes both p_e and the entropies.
    p = np.array([0.9, 0.2, 0.5, 0.5, 0.5, 0.5])
    ig_p = expected_information_gain(edge_from, edge_to, uncertain, p)
    assert ig_p[0] == pytest.approx(0.9 * (binary_entropy(0.2) + binary_entropy(0.5) + binary_entropy(0.5)))
    assert uncertain_edge_weight(2.0, 1.0, 8.0, 0.4) == pytest.approx(16.0 / 1.4)


def test_argument_validation():
    with pytest.raises(ShapeError):
        expected_information_gain([0, 1], [1], [True, True])
    with pytest.raises(ValueError):
        uncertain_edge_weight(1.0, 0.0, C_u=0.0, beta_u=0.4)


def test_the_builder_prices_certified_facets_at_the_nominal_crossing_time_when_asked():
    """``reachability.edge_time: nominal`` (docs/ARCHITECTURE.md §4.6) changes the costs of certified
    facets of identified tiles only: each becomes its model's crossing time under the played vertex
    controls, never above the paper's bound; an unknown value is refused naming the key."""
    from blind_planner.abstraction.builder import AbstractionBuilder
    from blind_planner.abstraction.document import CERTIFIED
    from blind_planner.errors import ConfigError
    from blind_planner.scenario.config import Scenario
    from blind_planner.tools.oracle import identify_with_true_models

    raw = {"name": "edge_time", "workspace": [[0, 4], [0, 3]], "input_bounds": [[-5, 5], [-5, 5]],
           "dynamics": "case_study", "lipschitz": {"L_df": 0.045, "L_g": 0.03}, "start": [0.5, 1.5],
           "target": [3.5, 1.5], "partition": {"coarse_size": 1.0, "h_min": 1.0}}
    costs, builders = {}, {}
    for mode in ("bound", "nominal"):
        s = Scenario.from_dict(raw, [f"reachability.edge_time={mode}"])
        b = AbstractionBuilder(s)
        identify_with_true_models(b, s.dynamics())
        a = b.build(0)
        costs[mode] = {(t, x.facet, x.successor): (x.label, x.cost, x.vertex_controls)
                       for t, info in a.tiles.items() for x in info.observed_actions}
        builders[mode] = b
    assert costs["bound"].keys() == costs["nominal"].keys()
    certified = [k for k, v in costs["bound"].items() if v[0] == CERTIFIED]
    assert len(certified) >= 10
    for k in certified:
        (_, bound, _), (label, nominal, vc) = costs["bound"][k], costs["nominal"][k]
        assert label == CERTIFIED and 0 < nominal <= bound + 1e-9
        t, facet = k[0], k[1]
        box, model = builders["nominal"].partition.box(t), builders["nominal"].models[t]
        U = np.full((1, 4, 4, 2), np.nan)
        U[0, facet] = vc
        ref = nominal_crossing_time(box.lo[None], box.hi[None], model.A[None], model.B[None], model.c[None],
                                    model.x_ref[None], U)[0, facet]
        assert nominal == pytest.approx(ref)
    assert sum(costs["nominal"][k][1] < 0.9 * costs["bound"][k][1] for k in certified) >= len(certified) // 2
    with pytest.raises(ConfigError, match="reachability.edge_time"):
        Scenario.from_dict(raw, ["reachability.edge_time=fastest"])
