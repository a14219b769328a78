"""RECOVER: a blind schedule that runs out while still blind restarts in the blind tile that holds the
dead-reckoned state (issue "Honest risk", item 7; docs/ARCHITECTURE.md §4.9), on the oracle ci_small world."""

import dataclasses

import numpy as np

from blind_planner.cores.blind_route import recovery_blind_tile
from blind_planner.cores.controller import ControllerCore, Mode

DT_NS = 50_000_000


def _go_blind(core, a, p):
    """Seen just inside the last observed tile's exit facet at step 0, blind from step 1."""
    first = next(i for i, t in enumerate(p.route) if a.tiles[t].blind)
    last_obs = p.route[first - 1]
    facet, _ = p.actions[last_obs]
    box = a.tiles[last_obs].box
    core.step(0, box.facet_center(facet) + 0.02 * (box.center - box.facet_center(facet)), a, p, None)
    out = core.step(DT_NS, None, a, p, None)
    assert out.mode is Mode.BLIND_OPEN_LOOP and core.schedule is not None
    return out


def _play_blind_until_recover(core, a, p, n_steps: int):
    """Blind steps 2..n_steps+1 (the schedule armed at step 1 runs out at step n_steps + 1)."""
    for k in range(1, n_steps):
        assert core.step((1 + k) * DT_NS, None, a, p, None).mode is Mode.BLIND_OPEN_LOOP
    return core.step((1 + n_steps) * DT_NS, None, a, p, None)


def test_recover_from_a_state_predicted_in_sight_starts_in_the_nearest_blind_tile(oracle_world):
    """The ci_small bug: the schedule completed (its end state lies in the observed exit tile), no pose
    came, and the fresh schedule used to start clipped into the route's *first* blind tile."""
    s, a, p = oracle_world
    core = ControllerCore(s)
    _go_blind(core, a, p)
    old = core.schedule
    assert old.completed and len(old.tile_sequence) >= 2, old.message   # the route crosses two blind tiles
    end = np.asarray(old.nominal_states[-1])
    assert not a.tiles[a.locate(end)].blind
    out = _play_blind_until_recover(core, a, p, old.n_steps)
    assert out.mode is Mode.RECOVER and core.schedule is not old
    new = core.schedule
    # the blind tile nearest to the dead-reckoned state: the old schedule's last blind tile, not its first
    last_blind = old.tile_sequence[-1]
    assert new.tile_sequence[0] == last_blind != old.tile_sequence[0]
    box = a.tiles[last_blind].box
    start = new.nominal_states[0]
    assert box.contains(start, tol=1e-12)
    np.testing.assert_allclose(start, np.clip(end, box.lo, box.hi), atol=1e-12)
    # only the coordinate across the exit facet moves, onto the facet (the nearest point of that tile)
    gap = float(np.linalg.norm(start - end))
    others = [a.tiles[t].box for t in a.tiles if a.tiles[t].blind]
    nearest = min(float(np.linalg.norm(end - np.clip(end, b.lo, b.hi))) for b in others)
    assert gap == nearest < 1.0
    assert np.array_equal(out.u, new.inputs[0])


def test_recover_from_a_schedule_that_ends_blind_starts_at_the_dead_reckoned_state(oracle_world):
    """A schedule cut while its nominal state is inside the second blind tile (as ``max_time`` or a wrong
    facet ends one): the fresh schedule starts exactly there and follows the policy from that tile."""
    s, a, p = oracle_world
    core = ControllerCore(s)
    _go_blind(core, a, p)
    full = core.schedule
    second = full.tile_sequence[1]
    j = next(i for i in range(1, full.n_steps) if a.locate(full.nominal_states[i]) == second)
    core.schedule = dataclasses.replace(full, inputs=full.inputs[:j], nominal_states=full.nominal_states[:j + 1],
                                        leg_index=full.leg_index[:j], completed=False, message="cut")
    end = np.asarray(full.nominal_states[j])
    out = _play_blind_until_recover(core, a, p, j)
    assert out.mode is Mode.RECOVER
    new = core.schedule
    assert new.tile_sequence[0] == second == recovery_blind_tile(end, a)
    np.testing.assert_array_equal(new.nominal_states[0], end)
    assert out.tile == second
    # it follows the policy from there: the next tile is the policy's successor of the second blind tile
    if len(new.tile_sequence) > 1:
        assert new.tile_sequence[1] == p.actions[second][1]
    assert core.expected_exit_tile is not None and not a.tiles[core.expected_exit_tile].blind


def test_recovery_blind_tile_rules(oracle_world):
    s, a, p = oracle_world
    blind = sorted(t for t in a.tiles if a.tiles[t].blind)
    # inside a blind tile: that tile
    for t in blind:
        assert recovery_blind_tile(a.tiles[t].box.center, a) == t
    # in sight, 0.3 m from the blind region's lower edge below a blind tile: that blind tile
    t = blind[0]
    box = a.tiles[t].box
    below = np.array([box.center[0], box.lo[1] - 0.3])
    assert not a.tiles[a.locate(below)].blind
    got = recovery_blind_tile(below, a)
    assert a.tiles[got].blind and a.tiles[got].box.lo[1] == min(a.tiles[b].box.lo[1] for b in blind)
    assert a.tiles[got].box.lo[0] <= below[0] <= a.tiles[got].box.hi[0]
    # no blind tile at all: None
    sighted = dataclasses.replace(a, tiles={k: v for k, v in a.tiles.items() if not v.blind})
    assert recovery_blind_tile(below, sighted) is None
