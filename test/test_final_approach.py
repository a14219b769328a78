"""The tile-invariant final approach (cores.controller.tile_invariant_input; docs/ARCHITECTURE.md §4.9):
at a saturated corner it keeps the next state in the target tile where the plain bounded least squares
slides out, it leaves the tile least when nothing keeps it, and a goal at the edge of the control
authority on ci_small is reached."""

from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from blind_planner.cores.controller import (
    _least_squares_with_inequalities,
    bounded_least_squares_input,
    tile_invariant_input,
)
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario

ROOT = Path(__file__).resolve().parents[1]
DT = 0.05
INPUTS = Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
TILE = Box(np.array([-3.0, 2.0]), np.array([-2.0, 3.0]))
# Case-study-like drift (-4.5 per axis) with a strong coupling: u2 also pushes -x1, so lifting x2 at full
# u2 takes input that x1 needs to hold against the drift.
COUPLED = AffineModel(np.zeros((2, 2)), np.array([[1.0, 0.5], [0.0, -1.0]]), np.array([-4.5, -4.5]),
                      TILE.center)


def next_state(model: AffineModel, x, u) -> np.ndarray:
    """One period under the affine model (A = 0: the velocity is constant over the period, so exact)."""
    return np.asarray(x) + DT * model.velocity(x, u)


def test_saturated_corner_keeps_the_next_state_in_the_tile():
    x = TILE.lo + np.array([0.05, 0.4])           # near the left facet, lower half
    goal = np.array([TILE.lo[0] + 0.1, TILE.hi[1]])  # up along the left facet
    desired = 2.0 * (goal - x)
    plain = bounded_least_squares_input(COUPLED, x, desired, INPUTS)
    assert np.isclose(plain[0], INPUTS.hi[0])                 # saturated: u1 at its bound against the drift
    assert not TILE.contains(next_state(COUPLED, x, plain))   # ... so u2's push on x1 slides it out
    margin = 0.01
    u, violation = tile_invariant_input(COUPLED, x, desired, INPUTS, TILE, DT, margin)
    assert violation == 0.0
    assert np.all(u >= INPUTS.lo - 1e-12) and np.all(u <= INPUTS.hi + 1e-12)
    nxt = next_state(COUPLED, x, u)
    assert np.all(nxt >= TILE.lo + margin - 1e-9) and np.all(nxt <= TILE.hi - margin + 1e-9)
    # and of the inputs that keep it there, none is closer to the desired velocity (a fine grid)
    grid = np.stack(np.meshgrid(*[np.linspace(-5.0, 5.0, 201)] * 2, indexing="ij"), -1).reshape(-1, 2)
    nxt_grid = x + DT * COUPLED.velocity(np.broadcast_to(x, grid.shape), grid)
    keeps = np.all((nxt_grid >= TILE.lo + margin) & (nxt_grid <= TILE.hi - margin), axis=1)
    err_grid = np.sum((COUPLED.velocity(np.broadcast_to(x, grid.shape), grid) - desired) ** 2, axis=1)[keeps]
    assert np.sum((COUPLED.velocity(x, u) - desired) ** 2) <= err_grid.min() + 1e-9


def test_without_an_invariant_input_the_tile_is_left_least():
    # Drift -6 along x1 with |u1| <= 5: at the left facet no input holds x1, the best keeps u1 at +5.
    model = AffineModel(np.zeros((2, 2)), np.eye(2), np.array([-6.0, 0.0]), TILE.center)
    x = TILE.lo + np.array([0.01, 0.5])
    u, violation = tile_invariant_input(model, x, np.array([0.0, 1.0]), INPUTS, TILE, DT, 0.0)
    best_x1 = x[0] + DT * (-6.0 + INPUTS.hi[0])
    assert violation == pytest.approx(TILE.lo[0] - best_x1)
    assert u[0] == pytest.approx(INPUTS.hi[0])
    assert model.velocity(x, u)[1] == pytest.approx(1.0)     # the free axis still follows the desired velocity


def test_inequality_least_squares_matches_a_general_solver():
    rng = np.random.default_rng(3)
    for _ in range(30):
        M = rng.normal(size=(2, 2))
        r = rng.normal(scale=3.0, size=2)
        C = np.vstack([rng.normal(size=(4, 2)), np.eye(2), -np.eye(2)])
        e = np.concatenate([rng.uniform(0.5, 2.0, size=4), [2.0, 2.0, 2.0, 2.0]])   # u = 0 feasible
        u = _least_squares_with_inequalities(M, r, C, e)
        assert u is not None and np.all(C @ u <= e + 1e-7)
        ref = minimize(lambda z, M=M, r=r: np.sum((M @ z - r) ** 2), np.zeros(2), method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda z, C=C, e=e: e - C @ z}], options={"ftol": 1e-12})
        assert np.sum((M @ u - r) ** 2) <= ref.fun + 1e-6


def test_ci_small_goal_at_the_edge_of_the_authority_is_reached_inside_its_tile():
    s = Scenario.load(ROOT / "config" / "ci_small.yaml", ["target=[-3, 2.5]"])
    res = run_closed_loop(s)
    assert res.result.success, res.failure_reason
    approach = [r for r in res.rows if r.mode == "FINAL_APPROACH"]
    assert approach
    tiles = {r.tile for r in approach}
    assert len(tiles) == 1                                      # never slid into a neighbour
