"""AbstractionBuilder: labels, actions, blind outcomes, caching, and ids that stay valid after refinement."""

import numpy as np
import pytest

from blind_planner.abstraction.builder import SEED_FACET_STRIDE, SEED_TILE_STRIDE, AbstractionBuilder, blind_facet_seed
from blind_planner.abstraction.document import CERTIFIED, FAILURE, Abstraction
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.scenario.config import Scenario

# Blind box edges on even coordinates, so the coarse tile below it is split later (the stale-id case).
OVERRIDES = ["risk.n_samples=300", "blind_regions=[[[0,2],[0,2]]]", "start=[-2.5,3.0]", "target=[-2.5,-3.0]"]


@pytest.fixture(scope="module")
def built():
    s = Scenario.load("config/ci_small.yaml", OVERRIDES)
    b = AbstractionBuilder(s)
    dyn = s.dynamics()
    tid = b.partition.locate(s.start)
    b.add_identified(tid, true_affine_linearisation(dyn, b.partition.box(tid).center))
    return s, b, b.build(0)


def test_every_reference_is_a_live_tile_and_probabilities_sum_to_one(built):
    s, b, a = built
    live = set(b.partition.tile_ids())
    assert set(a.tiles) == live
    for info in a.tiles.values():
        for act in info.observed_actions:
            assert act.successor in live and act.cost > 0
        for act in info.blind_actions:
            assert act.successor in live
            assert set(act.outcomes) <= live | {FAILURE}
            assert sum(act.outcomes.values()) == pytest.approx(1.0, abs=1e-12)
            assert act.time_bound > 0


def test_certified_actions_of_identified_tiles_carry_vertex_controls(built):
    s, b, a = built
    tid = b.partition.locate(s.start)
    cert = [act for act in a.tiles[tid].observed_actions if act.label == CERTIFIED]
    assert cert, "the identified start tile has no certified facet"
    for act in cert:
        assert act.vertex_controls.shape == (4, 2) and np.all(np.isfinite(act.vertex_controls))
        assert np.all(np.abs(act.vertex_controls) <= 5 + 1e-9)


def test_blind_results_are_cached_and_stay_valid_after_refinement(built):
    s, b, a = built
    assert b.stats.blind_solved > 0
    again = b.build(1)
    assert b.stats.blind_solved == 0 and b.stats.blind_cached > 0
    before = set(b.partition.tile_ids())
    # Refine toward the target from a point below the blind box: splits the coarse tile under it.
    assert b.refine_toward_target([1.0, -0.5])
    after = b.build(2)
    assert set(b.partition.tile_ids()) != before
    live = set(b.partition.tile_ids())
    for info in after.tiles.values():
        for act in info.blind_actions:
            assert act.successor in live and set(act.outcomes) <= live | {FAILURE}
    assert again.version < after.version


def test_json_round_trip_is_exact(built):
    _, _, a = built
    assert Abstraction.from_dict(a.to_dict()).to_dict() == a.to_dict()


def _blind_time_bounds(margin: float) -> dict[int, float]:
    """Time bound per facet of the one blind tile of a 1 m blind box, Theta from its west neighbour, under
    the paper-like time rule (``risk.blind_time: margin``)."""
    s = Scenario.load("config/ci_small.yaml", ["risk.n_samples=300", "blind_regions=[[[0,1],[0,1]]]",
                                               "start=[-2.5,3.0]", "target=[-2.5,-3.0]",
                                               f"risk.blind_exit_margin={margin}", "risk.blind_time=margin"])
    b = AbstractionBuilder(s)
    west = b.partition.locate([-0.5, 0.5])
    b.add_identified(west, true_affine_linearisation(s.dynamics(), b.partition.box(west).center))
    (tile,) = [t for t in b.partition.tile_ids() if b.partition.is_blind(t)]
    return {act.facet: act.time_bound for act in b.build(0).tiles[tile].blind_actions}


def test_blind_exit_margin_sets_the_blind_time_bound():
    """``risk.blind_exit_margin`` is the certified exit speed of a blind tile: where Theta is only partly
    certified (rho < 1) the bound is width / margin, so doubling the margin halves it; facets whose
    whole Theta is certified (exit with the drift, faster than the margin) keep their bound."""
    slow, fast = _blind_time_bounds(0.1), _blind_time_bounds(0.2)
    assert set(slow) == set(fast) == {0, 1, 2, 3}
    halved = [k for k in slow if slow[k] == pytest.approx(1.0 / 0.1, rel=1e-4)]   # 1 m tile
    assert halved, slow
    for k in slow:
        assert fast[k] == pytest.approx(slow[k] / 2 if k in halved else slow[k], rel=1e-3), (k, slow, fast)


def test_blind_facet_seeds_are_distinct_and_reproducible():
    seeds = {blind_facet_seed(7, t, k) for t in range(2000) for k in range(6)}
    assert len(seeds) == 2000 * 6
    assert blind_facet_seed(7, 3, 2) == 7 + SEED_TILE_STRIDE * 3 + SEED_FACET_STRIDE * 2
