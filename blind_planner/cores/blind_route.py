"""From the policy to one open-loop schedule across the nominal blind sequence (paper §IV-C).

Starting in the blind tile that contains the entry state, follow the policy's intended successors
through blind tiles until the first observed tile (paper: ``a_k = pi*(v_k), v_{k+1} = tau(v_k,
a_k)`` until ``v_K in V_obs``) and hand the legs to :func:`open_loop.build_schedule`. With entry-conditioned
policies (``Policy.entry_actions``, docs/ARCHITECTURE.md §4.8) each blind tile plays the action of the
facet it is entered through: the first one the facet facing the last observed tile, each next one the
facet facing back across the previous leg's exit facet; unknown (RECOVER, no adjacent observed tile)
or not in the policy: the tile's unknown-entry action ``Policy.actions``.

RECOVER (a schedule ran out while still blind, docs/ARCHITECTURE.md §4.9) starts the fresh schedule
in :func:`recovery_blind_tile`: the blind tile holding the dead-reckoned state, or, when dead
reckoning puts the state in sight although no pose came, the blind tile nearest to it.
"""

from __future__ import annotations

import numpy as np

from blind_planner.abstraction.document import Abstraction, Policy
from blind_planner.blind.schedule import MAX_SCHEDULE_TIME_S
from blind_planner.geometry.partition import entry_facet_index

#: Longest nominal blind sequence followed (guards against policy cycles).
MAX_LEGS = 64


def first_blind_step(entry_state, abstraction: Abstraction, policy: Policy, last_observed_tile=None):
    """``(blind tile, predecessor)`` the schedule starts with: the tile containing ``entry_state``,
    entered from ``last_observed_tile``; or, when that one-step prediction still lies in an observed
    tile, the policy's successor of that tile (entered from it), else of ``last_observed_tile``.
    ``(None, None)`` when none applies. The predecessor decides the entry facet, so it is the tile
    whose policy action leads into the blind tile, not always the last observed one."""
    tile = abstraction.locate(entry_state)
    if tile is not None and abstraction.tiles[tile].blind:
        return tile, last_observed_tile
    for start in (tile, last_observed_tile):
        if start is not None and start in policy.actions:
            successor = policy.actions[start][1]
            if successor in abstraction.tiles and abstraction.tiles[successor].blind:
                return successor, start
    return None, None


def recovery_blind_tile(state, abstraction: Abstraction) -> int | None:
    """The blind tile a RECOVER schedule starts in: the one containing the dead-reckoned ``state``,
    else (the state is predicted in sight, or outside every tile, yet no pose came) the blind tile
    whose box is nearest to it (Euclidean point-box distance, ties to the lowest id); None without
    blind tiles. The schedule's entry is ``state`` clipped into that box, so it is the state itself
    whenever the state lies in a blind tile."""
    x = np.asarray(state, dtype=float)
    tile = abstraction.locate(x)
    if tile is not None and abstraction.tiles[tile].blind:
        return tile
    best, best_d = None, np.inf
    for tid in sorted(abstraction.tiles):
        info = abstraction.tiles[tid]
        if info.blind:
            d = float(np.linalg.norm(x - np.clip(x, info.box.lo, info.box.hi)))
            if d < best_d:
                best, best_d = tid, d
    return best


def entry_facet_of(abstraction: Abstraction, tile, last_observed_tile) -> int | None:
    """The facet of blind ``tile`` it is entered through from ``last_observed_tile`` (the facet facing
    it), or None (unknown: no such tile, or not a face neighbour)."""
    if tile is None or last_observed_tile is None or last_observed_tile not in abstraction.tiles \
            or tile not in abstraction.tiles:
        return None
    return abstraction.facing_facet(tile, last_observed_tile)


def blind_action_of(policy: Policy, tile, entry: int | None):
    """The policy's ``(facet, successor)`` at blind ``tile`` entered through ``entry`` (its entry
    action, else the unknown-entry action), or None."""
    action = policy.entry_actions.get((tile, entry)) if entry is not None else None
    return policy.actions.get(tile) if action is None else action


def nominal_blind_legs(entry_state, abstraction: Abstraction, policy: Policy, last_observed_tile=None,
                       start_tile=None):
    """``(legs, final_observed_tile)`` for the blind sequence starting at ``start_tile`` (default
    :func:`first_blind_step`, entered from its predecessor; a given ``start_tile`` (RECOVER)
    has an unknown entry). Each tile plays :func:`blind_action_of` its entry facet.

    Returns ``([], None)`` when there is no blind tile to start in, no usable policy action, or the
    sequence comes back to a (tile, entry facet) it has played (a cycle). A tile re-entered through
    another facet is another SSP state (docs/ARCHITECTURE.md §4.8) and is played again.
    """
    from blind_planner.blind.schedule import Leg

    if start_tile is None:
        tile, predecessor = first_blind_step(entry_state, abstraction, policy, last_observed_tile)
        entry = entry_facet_of(abstraction, tile, predecessor)
    else:
        tile, entry = start_tile, None
    legs = []
    seen = set()   # (tile, entry): an entry-conditioned policy may cross a tile twice, through other facets
    while tile is not None and abstraction.tiles[tile].blind and (tile, entry) not in seen and len(legs) < MAX_LEGS:
        seen.add((tile, entry))
        action = blind_action_of(policy, tile, entry)
        if action is None:
            return [], None
        facet, successor = action
        info = abstraction.tiles[tile]
        match = [a for a in info.blind_actions if a.facet == facet and a.successor == successor]
        if not match:
            return [], None
        a = match[0]
        legs.append(Leg(info.box, facet, a.nominal, a.vertex_inputs, tile_id=tile, fixed=a.played))
        tile, entry = successor, entry_facet_index(facet)
    if tile is None or abstraction.tiles[tile].blind:
        return [], None
    return legs, tile


def build_blind_schedule(entry_state, abstraction: Abstraction, policy: Policy, dt: float, robust: bool = True,
                         max_time: float = MAX_SCHEDULE_TIME_S, input_box=None, last_observed_tile=None,
                         recover: bool = False):
    """``(OpenLoopSchedule, expected first observed tile)`` or None when no blind sequence applies.

    ``recover``: start in :func:`recovery_blind_tile` of ``entry_state`` (RECOVER) instead of
    :func:`first_blind_step` (the first blind step)."""
    from blind_planner.blind.schedule import build_schedule

    entry_state = np.asarray(entry_state, dtype=float)
    start = recovery_blind_tile(entry_state, abstraction) if recover else None
    if recover and start is None:
        return None
    legs, final_tile = nominal_blind_legs(entry_state, abstraction, policy, last_observed_tile, start)
    if not legs:
        return None
    # The entry state may sit outside the first blind box (it was predicted one step ahead).
    box = legs[0].box
    entry = np.clip(entry_state, box.lo, box.hi)
    schedule = build_schedule(entry, legs, dt, max_time=max_time, robust=robust, input_box=input_box)
    return schedule, final_tile
