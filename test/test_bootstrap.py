"""The first (prior-less) identification (identification.bootstrap; docs/ARCHITECTURE.md §4.3): its fit is
handed on as a prior instead of being given to a tile its samples left, the robot goes back where the drift
carried it away from the goal, and from seeded starts across the case-study workspace the first identified
tile holds its own samples (tools/start_identification)."""

from functools import partial

import numpy as np
import pytest

from blind_planner.cores.identification import IdentificationCore
from blind_planner.cores.sim import kinematic_substeps
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from blind_planner.models.identification import OnlineIdentifier
from blind_planner.models.ode import rk4
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.scenario.config import Scenario, ScenarioError
from blind_planner.tools import start_identification

CASE = "config/case_study.yaml"


def identify(overrides: list[str], steps: int = 120) -> tuple[Scenario, IdentificationCore, list[dict]]:
    """The identification core alone on the true dynamics (its excitation applied, as in IDENTIFY) until the
    first tile is identified; returns the scenario, the core and its events (each with the pose ``x``)."""
    s = Scenario.load(CASE, ["blind_regions=[]", *overrides])
    dyn, core = s.dynamics(), IdentificationCore(s)
    x, u_prev, events = s.start.astype(float).copy(), None, []
    for k in range(steps):
        out = core.step(k * s.period_ns, x.copy(), u_prev)
        events += [dict(e, x=x.copy()) for e in out.events]
        if any(e["event"] == "tile_identified" for e in out.events):
            break
        u = np.clip(out.excitation_u if out.excitation_u is not None else np.zeros(s.m), s.input_box.lo,
                    s.input_box.hi)
        x = rk4(partial(dyn.velocity, u=u), x, s.dt, kinematic_substeps(s.dt))
        u_prev = u
    return s, core, events


def only(events: list[dict], name: str) -> dict:
    hits = [e for e in events if e["event"] == name]
    assert len(hits) == 1, [e["event"] for e in events]
    return hits[0]


def test_start_tile_mode_gives_the_start_tile_samples_from_outside_it():
    # the earlier behaviour, kept as an option: the drift carries the robot out of the start tile
    s, core, events = identify(["identification.bootstrap=start_tile"])
    ident = only(events, "tile_identified")
    assert ident["tile"] == core.builder.partition.locate(s.start)
    assert ident["stayed_in_tile"] is False and ident["moved_m"] > 0.5
    assert not [e for e in events if e["event"] == "identification_bootstrap"]


def test_handover_identifies_the_tile_the_robot_is_in_with_the_bootstrap_fit_as_prior():
    s, core, events = identify(["identification.bootstrap=handover"])
    part = core.builder.partition
    boot = only(events, "identification_bootstrap")
    assert boot["from_tile"] == part.locate(s.start) and boot["tile"] != boot["from_tile"]
    assert boot["moved_m"] > 0.5 and boot["returned"] is False
    ident = only(events, "tile_identified")
    assert ident["tile"] == boot["tile"] and ident["stayed_in_tile"] is True
    assert ident["moved_m"] < 0.5 * float(np.max(part.box(ident["tile"]).size))
    assert part.box(ident["tile"]).contains(ident["x"])
    # the handed-over fit is close to the truth where the bootstrap ran, so the drift is cancelled at once
    truth = true_affine_linearisation(s.dynamics(), core.bootstrap_model.x_ref)
    assert np.linalg.norm(core.bootstrap_model.B - truth.B) < 0.1
    assert np.linalg.norm(core.bootstrap_model.c - truth.c) < 0.1


def test_return_drives_back_when_the_drift_carried_the_robot_away_from_the_goal():
    # the goal lies up and to the right: the drift (-x1, -x2) carries the robot away from it
    s, core, events = identify(["identification.bootstrap=return", "start=[6.0, 1.5]", "target=[6.5, 6.5]"])
    boot = only(events, "identification_bootstrap")
    start_tile = core.builder.partition.locate(s.start)
    assert boot["returned"] is True and boot["tile"] == start_tile == boot["from_tile"]
    ident = only(events, "tile_identified")
    assert ident["tile"] == start_tile and ident["stayed_in_tile"] is True
    # with the goal downhill (the case study's own target) the same start is handed over where it is
    _, _, downhill = identify(["identification.bootstrap=return", "start=[6.0, 1.5]"])
    assert only(downhill, "identification_bootstrap")["returned"] is False


def test_return_gives_up_where_the_way_back_is_too_slow():
    # near the left edge of the authority against the drift: the way back runs at ~0.16 m/s, below
    # RETURN_MIN_SPEED, so the bootstrap hands over where the robot is rather than wait for seconds
    s, core, events = identify(["identification.bootstrap=return", "start=[-5.93, 1.16]", "target=[-5.5, 6.5]"])
    boot = only(events, "identification_bootstrap")
    assert boot["returned"] is False and boot["tile"] != core.builder.partition.locate(s.start)
    ident = only(events, "tile_identified")
    assert ident["stayed_in_tile"] is True and ident["tile"] == boot["tile"]


def test_seeded_starts_across_the_workspace_mostly_stay_in_their_tile():
    """The issue's measure on a small seeded sample (the full figure: docs/ARCHITECTURE.md §4.3)."""
    rows, summary = start_identification.run(CASE, 12, 3, 0.75, [])
    assert summary["station_keeping"]["count"] >= 8
    assert summary["station_keeping"]["fraction"] >= 0.95
    assert all("stayed_in_tile" in r and "moved_m" in r for r in rows if r["identified"])
    _, before = start_identification.run(CASE, 12, 3, 0.75, ["identification.bootstrap=start_tile"])
    assert before["station_keeping"]["fraction"] < summary["station_keeping"]["fraction"]


@pytest.mark.parametrize("key, good", [("identification.bootstrap", ("handover", "return", "start_tile")),
                                       ("control.final_approach", ("tile_invariant", "least_squares")),
                                       ("control.unidentified_tiles", ("identify", "cross_certified"))])
def test_the_new_keys_are_validated(key, good):
    for value in good:
        assert Scenario.load(CASE, [f"{key}={value}"])[key] == value
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        Scenario.load(CASE, [f"{key}=sideways"])


# ------------------------------------------------------------------------------------------ OnlineIdentifier
def test_control_ready_needs_m_plus_1_affinely_independent_inputs():
    tile = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    ident = OnlineIdentifier(tile, Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0])), 0.05)
    x = np.array([0.5, 0.5])
    for k, u in enumerate([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)]):      # collinear inputs: not enough
        ident.add(0.05 * k, x + 0.01 * k, np.array(u))
    assert not ident.control_ready((0.15, x + 0.03))
    ident.add(0.15, x + 0.03, np.array([0.0, 1.0]))
    assert ident.control_ready((0.2, x + 0.04))
    assert ident.stayed_in_tile() and ident.moved_m() == pytest.approx(np.linalg.norm([0.03, 0.03]))


@pytest.mark.parametrize("side", [1.0, 0.1])
def test_excitation_is_scaled_to_the_tile(side):
    ib = Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
    tile = Box(np.zeros(2), np.full(2, side))
    prior = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), tile.center)
    ident = OnlineIdentifier(tile, ib, 0.05, prior)
    x = tile.center
    ident.add(0.0, x, ident.next_input(x, 0.0))
    u = ident.next_input(x, 0.05)                    # step 1: the probe on input 1 (1 m/s by default)
    base = ident.base_input(x, 0.05)
    step = 0.05 * float(np.max(np.abs(u - base)))
    assert step <= 0.2 * 0.5 * side + 1e-12            # at most a fifth of the half side per step
    if side == 1.0:
        assert np.max(np.abs(u - base)) == pytest.approx(1.0)   # unchanged where it fits
