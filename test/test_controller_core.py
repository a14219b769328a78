"""ControllerCore modes on an oracle abstraction (true linearisations stand in for identification)."""

import numpy as np

from blind_planner.cores.controller import ControllerCore, Mode
from blind_planner.cores.planner import PlannerCore
from blind_planner.geometry.boxes import interpolate_vertex_values
from blind_planner.scenario.config import Scenario

DT_NS = 50_000_000


def test_identify_plays_the_excitation(oracle_world):
    s, a, p = oracle_world
    out = ControllerCore(s).step(0, s.start, a, p, np.array([1.0, -2.0]))
    assert out.mode is Mode.IDENTIFY and np.array_equal(out.u, [1.0, -2.0])


def test_reach_interpolates_the_certified_vertex_controls(oracle_world):
    s, a, p = oracle_world
    x = np.array(s.start)
    tile = a.locate(x)
    facet, succ = p.actions[tile]
    action = next(o for o in a.tiles[tile].observed_actions if o.facet == facet and o.successor == succ)
    out = ControllerCore(s).step(0, x, a, p, None)
    assert out.mode is Mode.REACH and out.tile == tile
    assert np.allclose(out.u, interpolate_vertex_values(a.tiles[tile].box, action.vertex_controls, x))
    # Under the tile's model the velocity points out through the chosen facet.
    normal = a.tiles[tile].box.normals[facet]
    assert normal @ a.tiles[tile].model.velocity(x, out.u) > 0


def test_final_approach_then_done(oracle_world):
    s, a, p = oracle_world
    core = ControllerCore(s)
    near = np.array(s.target) + np.array([0.3, 0.1])
    out = core.step(0, near, a, p, None)
    assert out.mode is Mode.FINAL_APPROACH
    model = a.tiles[a.locate(near)].model
    v = model.velocity(near, out.u)
    assert v @ (np.array(s.target) - near) > 0              # heads for the target
    x_done = np.array(s.target) + 0.05
    done = core.step(DT_NS, x_done, a, p, None)
    assert done.mode is Mode.DONE
    # holds at the goal: the final-approach law, a small velocity back toward the goal (tile kept)
    v_done = model.velocity(x_done, done.u)
    assert np.allclose(v_done, core.final_gain * (np.array(s.target) - x_done), atol=1e-6)
    # control.final_approach: least_squares keeps the earlier hold (zero velocity)
    old = ControllerCore(Scenario.from_dict(s.data, ["control.final_approach=least_squares"]))
    old.step(0, near, a, p, None)
    held = old.step(DT_NS, x_done, a, p, None)
    assert held.mode is Mode.DONE and np.linalg.norm(model.velocity(x_done, held.u)) < 0.05


def _go_blind(core, a, p):
    """Seen just before the route's blind region, then blind: the first blind step's output."""
    route = p.route
    last_obs = route[next(i for i, t in enumerate(route) if a.tiles[t].blind) - 1]
    facet, _ = p.actions[last_obs]
    box = a.tiles[last_obs].box
    core.step(0, box.facet_center(facet) + 0.02 * (box.center - box.facet_center(facet)), a, p, None)   # crossing
    return core.step(DT_NS, None, a, p, None)


def test_blind_open_loop_schedule_and_events(oracle_world):
    s, a, p = oracle_world
    core = ControllerCore(s)
    blind = _go_blind(core, a, p)
    assert blind.mode is Mode.BLIND_OPEN_LOOP and blind.tile_blind
    assert any(e["event"] == "sight_lost" for e in blind.events)
    assert core.schedule is not None and core.schedule.n_steps >= 1
    assert np.array_equal(blind.u, core.schedule.inputs[0])
    expected = core.expected_exit_tile
    assert expected is not None and not a.tiles[expected].blind
    # Sight regained in another observed tile than the expected one: an unintended transition.
    other = next(t for t in a.observed_tiles() if t != expected)
    back = core.step(2 * DT_NS, a.tiles[other].box.center, a, p, None)
    assert any(e["event"] == "unintended_transition" and e["expected_tile"] == expected for e in back.events)
    assert any(e["event"] == "sight_regained" for e in back.events)


def test_sight_regained_in_a_split_expected_tile_is_intended(oracle_world):
    """The exit tile may be refined on the very step sight returns: inside its old box is intended."""
    import dataclasses

    from blind_planner.geometry.boxes import Box

    s, a, p = oracle_world
    core = ControllerCore(s)
    _go_blind(core, a, p)
    expected = core.expected_exit_tile
    old = a.tiles[expected].box
    # the expected tile split in two halves along axis 0, with new ids
    mid = 0.5 * (old.lo[0] + old.hi[0])
    lo_half = Box(old.lo, np.array([mid, *old.hi[1:]]))
    hi_half = Box(np.array([mid, *old.lo[1:]]), old.hi)
    tiles = {k: v for k, v in a.tiles.items() if k != expected}
    new_ids = (max(a.tiles) + 1, max(a.tiles) + 2)
    for tid, half in zip(new_ids, (lo_half, hi_half)):
        tiles[tid] = dataclasses.replace(a.tiles[expected], tile_id=tid, box=half)
    split = dataclasses.replace(a, version=a.version + 1, tiles=tiles)
    back = core.step(2 * DT_NS, hi_half.center, split, p, None)
    assert back.tile == new_ids[1] and any(e["event"] == "sight_regained" for e in back.events)
    assert not any(e["event"] == "unintended_transition" for e in back.events)


def test_watchdog_fires_when_blind_too_long(oracle_world):
    s, a, p = oracle_world
    # limit 0: every missing pose is blindness (the default 3 would bridge the first three as dropouts)
    core = ControllerCore(Scenario.from_dict(s.data, ["control.blind_watchdog_s=0.2", "control.max_dropout_steps=0"]))
    core.step(0, np.array(s.start), a, p, None)
    events = []
    for k in range(1, 8):
        events += core.step(k * DT_NS, None, a, p, None).events
    assert any(e["event"] == "blind_too_long" for e in events)


def test_seen_inside_a_blind_tile_uses_the_nominal_reach_law(oracle_world):
    s, a, p = oracle_world
    blind_tile = next(t for t in p.route if a.tiles[t].blind)
    info = a.tiles[blind_tile]
    x = info.box.center
    out = ControllerCore(s).step(0, x, a, p, None)
    action = next(b for b in info.blind_actions if (b.facet, b.successor) == p.actions[blind_tile])
    assert out.mode is Mode.REACH and out.tile_blind
    assert np.allclose(out.u, interpolate_vertex_values(info.box, action.vertex_inputs, x))


def test_first_blind_tile_falls_back_to_the_policy_successor(oracle_world):
    from blind_planner.cores.blind_route import first_blind_step

    s, a, p = oracle_world
    first = next(i for i, t in enumerate(p.route) if a.tiles[t].blind)
    last_obs = p.route[first - 1]
    inside_observed = a.tiles[last_obs].box.center          # a prediction that is still in sight
    assert first_blind_step(inside_observed, a, p, last_obs)[0] == p.route[first]
    assert first_blind_step(a.tiles[p.route[first]].box.center, a, p)[0] == p.route[first]


def test_final_approach_follows_the_policys_goal(oracle_world):
    s, a, p = oracle_world
    core_p = PlannerCore(s)
    assert core_p.set_goal([-3.0, -2.5]) is None
    policy = core_p.step(0, s.start, a, True).policy
    assert policy.goal == [-3.0, -2.5]
    near = np.array([-3.3, -2.3])
    assert a.locate(near) == a.locate(policy.goal)
    out = ControllerCore(s).step(0, near, a, policy, None)
    assert out.mode is Mode.FINAL_APPROACH
    v = a.tiles[a.locate(near)].model.velocity(near, out.u)
    assert v @ (np.array(policy.goal) - near) > 0
    assert ControllerCore(s).step(0, np.array(policy.goal), a, policy, None).mode is Mode.DONE
