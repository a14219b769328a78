"""Identification core: an identification left unfinished is paused and resumed on re-entry."""

import numpy as np

from blind_planner.cores.identification import IdentificationCore
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.scenario.config import Scenario

DT = 50_000_000


def test_leaving_a_tile_pauses_its_identification_and_reentering_resumes_it():
    s = Scenario.load("config/ci_small.yaml")
    core = IdentificationCore(s)
    part = core.builder.partition
    start_tile = part.locate(s.start)
    # The start tile is known (as after the first identification), so the next tile gets a prior.
    core.builder.add_identified(start_tile, true_affine_linearisation(s.dynamics(), part.box(start_tile).center))
    box = part.box(start_tile)
    below = np.array([s.start[0], box.lo[1] - 0.05])          # just across the lower facet
    tile_b = part.locate(below)
    assert tile_b != start_tile and not part.is_blind(tile_b)
    inside = np.array([s.start[0], box.lo[1] + 0.05])
    u = np.zeros(2)
    poses = [inside, below, below + [0.0, -0.01], below + [0.0, -0.02], inside, below + [0.0, -0.03]]
    outs = [core.step(k * DT, x, None if k == 0 else u) for k, x in enumerate(poses)]
    names = [[e["event"] for e in o.events] for o in outs]
    assert core.identifier is not None and core.identifier_tile == tile_b
    paused = [e for e in outs[4].events if e["event"] == "identification_paused"]
    assert paused == [{"event": "identification_paused", "tile": tile_b, "steps": 3}]   # steps 1, 2, 3 fed
    assert "identification_abandoned" not in sum(names, [])
    resumed = [e for e in outs[5].events if e["event"] == "identification_resumed"]
    assert resumed == [{"event": "identification_resumed", "tile": tile_b, "steps": 3}]
    assert core.identifier.n_steps == 3 and not core.paused     # its pose is added at the next step
    # the pair across the absence (step 3 -> step 5) is not a sample: only (1, 2) and (2, 3) are
    X, _, _ = core.identifier.samples()
    assert X.shape[0] == 2


def test_an_identified_tile_records_the_mean_input_of_its_fit():
    """Hovering against the drift with excited inputs about u0: the start tile's fit records its mean
    input as the tile's operating input (risk.theta_sampling: operating_point, docs/ARCHITECTURE.md §4.7)."""
    s = Scenario.load("config/ci_small.yaml")
    dyn = s.dynamics()
    core = IdentificationCore(s)
    start_tile = core.builder.partition.locate(s.start)
    rng = np.random.default_rng(1)
    u0 = -np.linalg.solve(dyn.g(np.asarray(s.start)), dyn.f(np.asarray(s.start)))   # hover input at the start
    x, u_prev = np.array(s.start, dtype=float), None
    for k in range(60):
        core.step(k * DT, x.copy(), u_prev)
        if start_tile in core.builder.models:
            break
        u_prev = u0 + rng.uniform(-0.5, 0.5, 2)
        x = x + DT * 1e-9 * (dyn.f(x) + dyn.g(x) @ u_prev)
    assert start_tile in core.builder.models, "the start tile was never identified"
    u_op = core.builder.operating_inputs[start_tile]
    assert np.linalg.norm(u_op - u0) < 0.5                          # the hover input, not zero
