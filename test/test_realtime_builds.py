"""Real-time builds (docs/ARCHITECTURE.md §3 "Real time"): builder snapshots, quick builds that carry
the newest full build's blind tiles, and the identification core's deferred build."""

import numpy as np

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import FAILURE
from blind_planner.cores.identification import IdentificationCore
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.scenario.config import Scenario

OVERRIDES = ["risk.n_samples=200", "blind_regions=[[[0,2],[0,2]]]", "start=[-2.5,3.0]", "target=[-2.5,-3.0]"]


def identified_builder() -> tuple[Scenario, AbstractionBuilder]:
    s = Scenario.load("config/ci_small.yaml", OVERRIDES)
    b = AbstractionBuilder(s)
    tid = b.partition.locate(s.start)
    b.add_identified(tid, true_affine_linearisation(s.dynamics(), b.partition.box(tid).center))
    return s, b


def test_a_snapshot_builds_what_the_builder_would_and_does_not_see_later_changes():
    s, b = identified_builder()
    snap = b.snapshot()
    other = s.start + np.array([0.0, -2.0])           # a second identification after the snapshot
    tid2 = b.partition.locate(other)
    b.add_identified(tid2, true_affine_linearisation(s.dynamics(), b.partition.box(tid2).center))
    b.refine_toward_target(other)
    a = snap.build(0)
    assert a.version == 1 and b.version == 1          # the snapshot's build took the version reserved
    assert tid2 not in snap.models and set(a.tiles) == set(snap.partition.tile_ids())
    direct = AbstractionBuilder(s)
    tid = direct.partition.locate(s.start)
    direct.add_identified(tid, true_affine_linearisation(s.dynamics(), direct.partition.box(tid).center))
    ref = direct.build(0)
    assert set(ref.tiles) == set(a.tiles)
    for t in ref.tiles:                               # equal to a build without the later changes
        assert [(x.facet, x.successor, x.label) for x in ref.tiles[t].observed_actions] == \
               [(x.facet, x.successor, x.label) for x in a.tiles[t].observed_actions]
        assert [(x.facet, x.successor) for x in ref.tiles[t].blind_actions] == \
               [(x.facet, x.successor) for x in a.tiles[t].blind_actions]
    assert b.build(0).version == 2                    # the live builder goes on after the reserved one


def test_a_quick_build_copies_the_full_builds_blind_actions_and_solves_none():
    s, b = identified_builder()
    full = b.build(0)
    blind = [t for t, info in full.tiles.items() if info.blind]
    assert blind and any(full.tiles[t].blind_actions for t in blind)
    quick = b.build(0, solve_blind=False, blind_from=full)
    assert b.stats.blind_solved == 0 and b.stats.details["blind_pending"] == len(blind)
    for t in blind:
        assert [(x.facet, x.successor, x.outcomes) for x in quick.tiles[t].blind_actions] == \
               [(x.facet, x.successor, x.outcomes) for x in full.tiles[t].blind_actions]
    empty = b.build(0, solve_blind=False, blind_from=None)
    assert all(not empty.tiles[t].blind_actions for t in blind)   # nothing to copy: pending, no actions
    for t in full.tiles:                                           # observed tiles are built as usual
        assert [(x.facet, x.successor, x.label) for x in full.tiles[t].observed_actions] == \
               [(x.facet, x.successor, x.label) for x in quick.tiles[t].observed_actions]


def test_copied_blind_actions_never_name_tiles_that_are_gone():
    s, b = identified_builder()
    full = b.build(0)
    b.refine_toward_target(np.array([0.9, -0.1]))      # splits tiles next to the blind box
    quick = b.build(0, solve_blind=False, blind_from=full)
    live = set(quick.tiles)
    for info in quick.tiles.values():
        for act in info.blind_actions:
            assert act.successor in live and set(act.outcomes) <= live | {FAILURE}


def test_the_deferred_identification_core_requests_builds_instead_of_building():
    s = Scenario.load("config/ci_small.yaml")
    core = IdentificationCore(s, deferred_build=True)
    out = core.step(0, s.start, None)
    assert out.abstraction is None and core.abstraction is None
    assert core.take_build_request() and not core.take_build_request()   # taken once
    out = core.step(s.period_ns, s.start, np.zeros(s.m))
    assert not core.take_build_request()             # the first build is pending: not requested again
    a = core.builder.snapshot().build(0)
    core.install(a)
    assert core.abstraction is a
    older = AbstractionBuilder(s).build(0)            # version 1, not newer than the installed one
    core.install(older)
    assert core.abstraction is a
