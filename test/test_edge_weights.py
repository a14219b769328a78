"""Edge weights (paper §III-C): hand-computed time bounds, entropies and exploratory weights."""

import math

import numpy as np
import pytest

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from blind_planner.reach.edge_weights import (
    binary_entropy,
    certified_time_bound,
    exit_extent,
    expected_information_gain,
    time_bound,
    uncertain_edge_weight,
    uncertain_edge_weights,
)
from blind_planner.reach.facet import tile_facet_reachability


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
