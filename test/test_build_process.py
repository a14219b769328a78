"""Full builds in a niced child process (blind_planner.nodes.build_process): same abstraction as a
build in the node's own process, and errors and shutdown handled."""

import os

import pytest

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.nodes.build_process import BuildProcess, BuildProcessError
from blind_planner.scenario.config import Scenario

OVERRIDES = ["risk.n_samples=200", "blind_regions=[[[0,2],[0,2]]]", "start=[-2.5,3.0]", "target=[-2.5,-3.0]"]


def _summary(a):
    return {t: ([(x.facet, x.successor, x.label, x.cost) for x in info.observed_actions],
                [(x.facet, x.successor, x.time_bound, sorted(x.outcomes.items(), key=str)) for x in info.blind_actions])
            for t, info in a.tiles.items()}


def test_the_child_builds_what_the_node_would_build():
    s = Scenario.load("config/ci_small.yaml", OVERRIDES)
    b = AbstractionBuilder(s)
    tid = b.partition.locate(s.start)
    b.add_identified(tid, true_affine_linearisation(s.dynamics(), b.partition.box(tid).center))
    proc = BuildProcess(s.data)
    try:
        snap = b.snapshot()
        remote, stats = proc.build(snap, 123)
        local = snap.build(123)
        assert remote.version == local.version == 1 and remote.stamp_ns == 123
        assert _summary(remote) == _summary(local)
        assert stats.blind_solved > 0                 # the child's own stats come back
        assert os.getpriority(os.PRIO_PROCESS, proc.pid) >= os.getpriority(os.PRIO_PROCESS, 0) + 1   # niced
    finally:
        proc.close()
    assert not proc._proc.is_alive()


def test_a_failing_build_raises_with_the_childs_traceback():
    s = Scenario.load("config/ci_small.yaml", OVERRIDES)
    proc = BuildProcess(s.data)
    try:
        b = AbstractionBuilder(s)
        snap = b.snapshot()
        snap.partition = None                         # not a partition: the child's build fails
        with pytest.raises(BuildProcessError, match="Traceback"):
            proc.build(snap, 0)
        remote, _ = proc.build(AbstractionBuilder(s).snapshot(), 0)   # the child goes on serving
        assert remote.version == 1
    finally:
        proc.close()
