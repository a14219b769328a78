"""Issue 11, the scenario-family failures (docs/ARCHITECTURE.md §4.3, §4.11, §7.5): a tile at the edge of the
control authority is held while it is identified, a tile the robot cannot be held in is identified from
its prior, and an explorable action whose reach law stalls short of its facet is given up."""

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import EXPLORABLE
from blind_planner.cores.identification import UNHELD_PASSES, IdentificationCore
from blind_planner.cores.planner import (
    EXPLORATION_ATTEMPTS,
    EXPLORATION_STALL_FRACTION,
    EXPLORATION_STALL_S,
    PlannerCore,
)
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from blind_planner.models.identification import OnlineIdentifier
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models

DT = 0.05
DT_NS = 50_000_000

# --------------------------------------------------------------------------- holding the robot in its tile
#: Constant drift (m/s) just inside the input box [-5, 5]^2 with B = I: at full input the robot gains
#: 0.1 m/s against it, the case-study situation where the family's runs cycled (scenarios 000, 007).
THIN_DRIFT = np.array([-4.9, -4.9])
TILE = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
INPUTS = Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0]))


def _fly(hold_margin, steps=120):
    """The robot enters ``TILE`` at its lower-left corner (the drift pushes it back out there) and an
    identifier with the exact model as prior drives it; ``(poses, identifier)`` until ready or out."""
    prior = AffineModel(np.zeros((2, 2)), np.eye(2), THIN_DRIFT, TILE.center)
    ident = OnlineIdentifier(TILE, INPUTS, DT, prior=prior, excitation_amplitude=0.25, hold_margin=hold_margin)
    x, poses = np.array([0.002, 0.002]), []
    for k in range(steps):
        poses.append(x.copy())
        if not TILE.contains(x) or ident.ready():
            break
        u = ident.next_input(x, k * DT)
        ident.add(k * DT, x, u)
        x = x + DT * (THIN_DRIFT + u)
    return np.array(poses), ident


def test_an_excitation_that_would_carry_the_robot_out_of_its_tile_waits():
    """Before: the first probe (-1 m/s on the saturated input) took the robot back across the facet it came
    in by, at every entry. Now the probe waits while the centring input gains ground, and the tile is
    identified without the robot leaving it."""
    poses, ident = _fly(hold_margin=None)
    assert not TILE.contains(poses[-1]) and len(poses) <= 3 and not ident.ready()
    poses, ident = _fly(hold_margin=DT * 0.16)
    assert ident.ready() and all(TILE.contains(p) for p in poses)
    assert 0 < ident.postponed_steps < ident.max_hold_steps
    assert ident.n_steps * DT < 3.0
    # the sequence is the usual one, shifted: the first probe is still the first input axis
    U = np.array(ident._u)
    first = int(np.flatnonzero(np.any(np.abs(U - U[0]) > 1e-9, axis=1))[0])
    assert abs(U[first, 0] - U[0, 0]) == pytest.approx(1.0) and abs(U[first, 1] - U[0, 1]) < 1e-9


def test_without_a_prior_or_deep_inside_nothing_waits():
    """The bootstrap's probes are what learns the input columns (never held back), and an offset whose
    predicted next state stays inside the tile is played at once: excitation is unchanged there."""
    ident = OnlineIdentifier(TILE, INPUTS, DT, prior=None, hold_margin=0.008)
    x = np.array([0.002, 0.002])
    for k in range(3):
        ident.next_input(x, k * DT)
        ident.add(k * DT, x, np.zeros(2))
    assert ident.postponed_steps == 0
    prior = AffineModel(np.zeros((2, 2)), np.eye(2), THIN_DRIFT, TILE.center)
    held = OnlineIdentifier(TILE, INPUTS, DT, prior=prior, hold_margin=0.008)
    free = OnlineIdentifier(TILE, INPUTS, DT, prior=prior, hold_margin=None)
    for k in range(8):
        x = TILE.center
        assert np.array_equal(held.next_input(x, k * DT), free.next_input(x, k * DT))
        held.add(k * DT, x, free._base)
        free.add(k * DT, x, free._base)
    assert held.postponed_steps == 0


# ------------------------------------------------------------------------- a tile that cannot be held
def _core():
    s = Scenario.load("config/ci_small.yaml", ["blind_regions=[]"])
    core = IdentificationCore(s)
    part = core.builder.partition
    a = part.locate(s.start)
    core.builder.add_identified(a, true_affine_linearisation(s.dynamics(), part.box(a).center))
    box = part.box(a)
    inside = np.array([s.start[0], box.lo[1] + 0.05])
    below = np.array([s.start[0], box.lo[1] - 0.05])        # just across the lower facet
    b = part.locate(below)
    assert b != a and not part.is_blind(b)
    return s, core, a, b, inside, below


def test_a_tile_crossed_in_one_step_twice_is_identified_from_its_prior():
    """Each one-step visit adds one record and no sample (no two poses one period apart in the tile), so
    before the identification of ``b`` never became ready and the robot cycled to the time limit (family
    scenario 000). After UNHELD_PASSES such passes ``b`` gets the nearest identified model with the
    Lipschitz radii as its error bound; a pass that gains a sample does not count."""
    s, core, a, b, inside, below = _core()
    prior, radii = core.builder.prior_for(b), core.builder.prior_radii_for(b)
    u = np.zeros(2)
    k = 0

    def step(x):
        nonlocal k
        out = core.step(k * DT_NS, x, None if k == 0 else u)
        k += 1
        return out

    step(inside)
    step(below), step(below + [0.0, -0.01])        # two steps in b: one sample, not a futile pass
    step(inside)
    assert core.unheld_passes.get(b, 0) == 0 and b not in core.builder.models
    outs = []
    for _ in range(UNHELD_PASSES):
        step(below)                                 # one step in b ...
        outs.append(step(inside))                   # ... and out again
    assert core.unheld_passes[b] == UNHELD_PASSES and b not in core.paused
    (event,) = [e for e in outs[-1].events if e["event"] == "tile_identified"]
    assert event["tile"] == b and event["method"] == "prior" and event["passes"] == UNHELD_PASSES
    assert outs[-1].abstraction is not None and outs[-1].abstraction.tiles[b].model is not None
    model, error = core.builder.models[b], core.builder.errors[b]
    np.testing.assert_allclose(model.B, prior.B)
    np.testing.assert_allclose(model.c, prior.c)
    assert (error.eps_B, error.eps_c) == pytest.approx(radii) and np.all(error.u_ref == 0)
    # identified now: entering b again starts no identification
    step(below)
    assert core.identifier is None
    assert not [e for e in outs[0].events if e["event"] == "tile_identified"]


def test_hold_in_tile_false_keeps_the_old_behaviour():
    s, core, a, b, inside, below = _core()
    core.hold_in_tile = False
    u = np.zeros(2)
    for k, x in enumerate([inside] + [below, inside] * (UNHELD_PASSES + 1)):
        core.step(k * DT_NS, x, None if k == 0 else u)
    assert b not in core.builder.models and b in core.paused


# ---------------------------------------------------------------------------- a stalled exploration
@pytest.fixture(scope="module")
def explorable():
    """ci_small with true models everywhere and an exit margin no facet certifies: every exit is EXPLORABLE.
    The planner gets the shipped scenario (its ``reachability.exit_margin`` sets the stall speed)."""
    s = Scenario.load("config/ci_small.yaml", ["blind_regions=[]", "reachability.exit_margin=50.0"])
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics(), b.partition.tile_ids())
    return Scenario.load("config/ci_small.yaml", ["blind_regions=[]"]), b.build(0)


def _stall_run(s, a, speed: float, seconds: float, noise: float = 0.0):
    core = PlannerCore(s)
    start = a.locate(s.start)
    policy = core.step(0, s.start, a, True).policy
    facet, successor = policy.actions[start]
    assert any(x.label == EXPLORABLE and (x.facet, x.successor) == (facet, successor)
               for x in a.tiles[start].observed_actions)
    axis, sign = facet // 2, (1.0 if facet % 2 else -1.0)
    x0 = a.tiles[start].box.center
    rng = np.random.default_rng(0)
    outs = []
    for k in range(1, int(round(seconds / DT)) + 1):
        x = x0.copy()
        x[axis] += sign * speed * k * DT
        outs.append(core.step(k * DT_NS, x + noise * rng.standard_normal(x.size), a, False))
    return core, start, facet, outs


def test_an_explorable_action_that_stalls_is_given_up(explorable):
    """Before: the robot sat in tile 95 of family scenario 022 for 280 s, held by the fit's reach law at a
    rest point 6 cm short of the facet, until the time limit. Now, after EXPLORATION_STALL_S without
    approaching the facet by a tenth of the certified exit margin per second, the action is given up at
    once and the planner replans (here without it)."""
    s, a = explorable
    core, start, facet, outs = _stall_run(s, a, speed=0.0, seconds=EXPLORATION_STALL_S + 1.0)
    hits = [(k, e) for k, o in enumerate(outs) for e in o.events if e["event"] == "exploration_stalled"]
    assert len(hits) == 1
    k, event = hits[0]
    assert (k + 1) * DT == pytest.approx(DT + EXPLORATION_STALL_S)   # watched from the first step after the plan
    assert event["tile"] == start and event["facet"] == facet and event["approach_speed"] == pytest.approx(0.0)
    assert core.exploration_attempts[(start, facet)] == EXPLORATION_ATTEMPTS
    assert (start, facet) in core.failed_explorations
    replanned = outs[k]
    assert replanned.no_policy or (replanned.policy is not None and replanned.policy.actions[start][0] != facet)


def test_an_explorable_action_that_gains_ground_slowly_is_kept(explorable):
    s, a = explorable
    speed = 2 * EXPLORATION_STALL_FRACTION * float(s["reachability.exit_margin"])
    core, start, facet, outs = _stall_run(s, a, speed=speed, seconds=2 * EXPLORATION_STALL_S)
    assert not [e for o in outs for e in o.events if e["event"] == "exploration_stalled"]
    assert not core.failed_explorations


def test_the_stall_watch_averages_pose_noise(explorable):
    """With 1 cm of pose noise a slow approach (3x the stall speed) is kept and a robot at rest still stalls."""
    s, a = explorable
    speed = 3 * EXPLORATION_STALL_FRACTION * float(s["reachability.exit_margin"])
    core, *_ , outs = _stall_run(s, a, speed=speed, seconds=3 * EXPLORATION_STALL_S, noise=0.01)
    assert not core.failed_explorations
    core, start, facet, outs = _stall_run(s, a, speed=0.0, seconds=EXPLORATION_STALL_S + 1.0, noise=0.01)
    assert (start, facet) in core.failed_explorations


# ----------------------------------------------------------------------- reproducing one family member
def test_the_family_tool_flies_only_the_scenarios_asked_for_and_keeps_their_folders(tmp_path):
    """``--only`` flies the named members of the (fully generated, so identically numbered) family and
    ``--folders`` keeps each run's folder, for looking into one failure."""
    from pathlib import Path

    from blind_planner.tools import scenario_family as sf

    base = Path(__file__).resolve().parents[1] / "config" / "case_study.yaml"
    out = tmp_path / "fam"
    args = ["--base", str(base), "--count", "2", "--seed", "0", "--out", str(out), "--lambdas", "1",
            "--cells", "60", "--lp-cells", "16", "--set", "sim.max_sim_time=20"]
    assert sf.main([*args, "--only", "001", "--folders"]) == 0
    rows = sf.read_rows(out / "family.csv")
    assert [r["scenario_id"] for r in rows] == ["001"]
    folder = out / "runs" / "001_lam1"
    assert (folder / "metrics.json").is_file() and (folder / "trajectory.csv").is_file()
    assert sf.main([*args, "--only", "007"]) == 2
