"""Open-loop input schedules across blind tiles (paper eq. openLoopcontroller, §IV; docs/ARCHITECTURE.md §9.1, §9.6).

Inside a blind tile no pose arrives, so the reach controller cannot run as state feedback. The
paper precomputes the closed loop of the *nominal* model under the piecewise-affine vertex law
(paper eqs. controller/controllerParameter) from the known entry state and plays the resulting
input trajectory open loop. This module does that for a whole sequence of blind tiles (legs):

* The controller sends piecewise-constant commands at the control rate, so the schedule is the
  *sampled* closed loop: ``u_k = law(x_nom(t_k))`` held over ``[t_k, t_k + dt)``. The nominal states
  are exactly what that piecewise-constant schedule produces under the nominal models (not the
  continuous law of paper eq. openLoopcontroller, whose closed form also ignores simplex switching,
  docs/ARCHITECTURE.md §9.1).
* Between samples the affine dynamics with a constant input are integrated exactly (matrix
  exponential of the augmented matrix), on ``substeps`` sub-intervals per period to detect facet
  crossings, each crossing time refined with Brent's method. The model switches to the next leg's
  at the crossing of the intended exit facet, inside the control period if need be.
* The schedule stops at the end of the control period in which the nominal state crosses the last
  leg's exit facet (it then lies in the first observed tile, extrapolated with the last leg's model),
  or at ``max_time``; crossing any other facet stops it with ``completed=False``.

Beyond the paper (docs/ARCHITECTURE.md §9.6): :func:`robust_vertex_inputs` re-chooses the vertex inputs so that the
nominal path is pulled onto the exit facet's centre line (exponentially, rate ``gain``) and leaves
as fast as the input bounds allow; ``build_schedule(..., robust=True)`` uses them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq, linprog

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box, facet_axis_side, interpolate_vertex_values
from blind_planner.models.affine import AffineModel

#: A state is outside a facet when ``n^T x - offset`` exceeds this (m).
_OUTSIDE_TOL = 1e-10
#: Tolerance (m) for an entry state or a hand-over point to count as inside a leg's box: the
#: controller's entry state is clipped into the box and crossing points carry Brent's error.
CONTAINS_TOL = 1e-6
#: Brent's tolerances on a facet-crossing time (s, relative).
_CROSSING_XTOL_S, _CROSSING_RTOL = 1e-13, 1e-14

#: Longest open-loop schedule (s): what the controller plays (cores.blind_route) and what the
#: blind-tile rollouts replay (blind.exit_probability), so the two see the same schedule. A blind
#: stretch longer than this is continued by RECOVER from the schedule's end state.
MAX_SCHEDULE_TIME_S = 60.0
#: Sub-intervals per control period on which :func:`build_schedule` looks for facet crossings (a
#: double crossing inside one is missed; 2.5 ms at 20 Hz).
SCHEDULE_SUBSTEPS = 20

#: Robust vertex inputs (:func:`robust_vertex_inputs`, docs/ARCHITECTURE.md §4.7): the centring gain is
#: searched in [0, ROBUST_MAX_GAIN] 1/s (at most a 0.5 s time constant toward the centre line) by
#: ROBUST_GAIN_BISECTIONS bisection steps (resolution 2^-12 of the range), keeping every vertex's exit
#: speed at least ROBUST_SPEED_FRACTION of the best at gain 0 (centring must not make the crossing
#: much slower) and at least ROBUST_MIN_SPEED m/s (below it the paper's inputs are kept).
ROBUST_MAX_GAIN = 2.0
ROBUST_SPEED_FRACTION = 0.7
ROBUST_MIN_SPEED = 0.1
ROBUST_GAIN_BISECTIONS = 12


@dataclass(frozen=True)
class Leg:
    """One blind tile of the nominal route: its box, intended exit facet, nominal model and vertex
    inputs ``(2^n, m)``. ``tile_id`` is any JSON-friendly identifier (defaults to the leg index);
    ``input_box`` (the input set U) is only used by robust schedules; ``fixed``: the inputs are the
    ones to play, already chosen (and certified) by the abstraction builder, so robust schedules keep
    them (docs/ARCHITECTURE.md §4.7 "Certify what is played")."""

    box: Box
    exit_facet: int
    model: AffineModel
    vertex_inputs: np.ndarray
    tile_id: object = None
    input_box: Box | None = None
    fixed: bool = False

    def __post_init__(self) -> None:
        U = np.asarray(self.vertex_inputs, dtype=float)
        if U.shape != (2**self.box.n, self.model.m):
            raise ShapeError(f"Leg.vertex_inputs: expected ({2**self.box.n}, {self.model.m}), got {U.shape}")
        if self.model.n != self.box.n:
            raise ShapeError(f"Leg.model: state dimension {self.model.n} does not match the box (R^{self.box.n})")
        if not 0 <= int(self.exit_facet) < 2 * self.box.n:
            raise ValueError(f"Leg.exit_facet: must be in [0, {2 * self.box.n}), got {self.exit_facet}")
        object.__setattr__(self, "vertex_inputs", U)
        object.__setattr__(self, "exit_facet", int(self.exit_facet))

    def law(self, x) -> np.ndarray:
        """The piecewise-affine reach law (Kuhn triangulation) at ``x`` (clamped onto the box)."""
        return interpolate_vertex_values(self.box, self.vertex_inputs, x)


@dataclass
class OpenLoopSchedule:
    """A time-indexed input schedule at the control rate.

    ``inputs`` ``(K, m)``: ``inputs[k]`` is held over ``[t0 + k dt, t0 + (k+1) dt)``;
    ``nominal_states`` ``(K+1, n)``: nominal state at ``t0 + k dt``; ``tile_sequence``: ids of the
    legs entered, in order; ``switch_times``: time at which the nominal state crosses each entered
    leg's exit facet (the last one is the return to observation when ``completed``);
    ``leg_index`` ``(K,)``: leg whose law produced ``inputs[k]``. Times in seconds.
    """

    t0: float
    dt: float
    inputs: np.ndarray
    nominal_states: np.ndarray
    tile_sequence: list
    switch_times: list
    completed: bool = True
    message: str = ""
    leg_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    def __post_init__(self) -> None:
        self.inputs = np.asarray(self.inputs, dtype=float).reshape(len(self.inputs), -1)
        self.nominal_states = np.asarray(self.nominal_states, dtype=float)
        if self.nominal_states.shape[0] != self.inputs.shape[0] + 1:
            raise ShapeError(f"OpenLoopSchedule: nominal_states must have K+1 = {self.inputs.shape[0] + 1} rows, "
                             f"got {self.nominal_states.shape}")
        if self.dt <= 0:
            raise ValueError(f"OpenLoopSchedule.dt: must be > 0, got {self.dt}")
        self.leg_index = np.asarray(self.leg_index, dtype=int)
        self.switch_times = [float(t) for t in self.switch_times]

    @property
    def n_steps(self) -> int:
        return int(self.inputs.shape[0])

    @property
    def end_time(self) -> float:
        """End of the last control period (s)."""
        return self.t0 + self.n_steps * self.dt

    @property
    def exit_time(self) -> float:
        """Nominal time of return to observation (s), NaN if the schedule is not completed."""
        return self.switch_times[-1] if self.completed and self.switch_times else float("nan")

    def step_index(self, t: float) -> int:
        """Control period containing ``t`` (``floor((t - t0)/dt)`` with a 1e-9 s tolerance)."""
        return int(np.floor((t - self.t0) / self.dt + 1e-9))

    def input_at(self, t: float, hold: bool = False) -> np.ndarray | None:
        """Input to send at time ``t``; ``None`` once the schedule has run out (``t >= end_time``)
        unless ``hold`` (then the last input). Raises ValueError before ``t0``."""
        k = self.step_index(t)
        if k < 0:
            raise ValueError(f"input_at: t = {t} s is before the schedule start t0 = {self.t0} s")
        if k >= self.n_steps:
            return self.inputs[-1].copy() if (hold and self.n_steps) else None
        return self.inputs[k].copy()

    def to_dict(self) -> dict:
        return {
            "t0": float(self.t0),
            "dt": float(self.dt),
            "inputs": self.inputs.tolist(),
            "nominal_states": self.nominal_states.tolist(),
            "tile_sequence": list(self.tile_sequence),
            "switch_times": list(self.switch_times),
            "completed": bool(self.completed),
            "message": self.message,
            "leg_index": self.leg_index.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> OpenLoopSchedule:
        m = len(d["inputs"][0]) if d["inputs"] else 0
        return cls(float(d["t0"]), float(d["dt"]), np.array(d["inputs"], dtype=float).reshape(-1, m),
                   np.array(d["nominal_states"], dtype=float), list(d["tile_sequence"]),
                   [float(t) for t in d["switch_times"]], bool(d.get("completed", True)), d.get("message", ""),
                   np.array(d.get("leg_index", []), dtype=int))


def expm_small(M: np.ndarray) -> np.ndarray:
    """Matrix exponential of ``M`` ``(..., k, k)`` (batched) by scaling and squaring with a degree-12
    Taylor polynomial (truncation error below 1e-17 relative after scaling to norm <= 1/4); much
    faster than ``scipy.linalg.expm`` for many tiny matrices."""
    M = np.asarray(M, dtype=float)
    norm = float(np.max(np.sum(np.abs(M), axis=-2))) if M.size else 0.0  # max 1-norm over the batch
    s = max(0, int(np.ceil(np.log2(norm / 0.25)))) if norm > 0.25 else 0
    X = M / (2.0**s)
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    E = eye.copy()
    term = eye.copy()
    for i in range(1, 13):
        term = term @ X / i
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def _augmented(model: AffineModel, u: np.ndarray) -> np.ndarray:
    """``(n+1, n+1)`` matrix M with ``d/dt [x; 1] = M [x; 1]`` for ``xdot = A (x - x_ref) + B u + c``."""
    n = model.n
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = model.A
    M[:n, n] = model.B @ u + model.c - model.A @ model.x_ref
    return M


def flow(model: AffineModel, x0, u, duration: float) -> np.ndarray:
    """Exact state after ``duration`` s of ``model`` with constant input ``u`` (no facet checks)."""
    M = _augmented(model, np.asarray(u, dtype=float)) * float(duration)
    return (expm_small(M) @ np.append(np.asarray(x0, dtype=float), 1.0))[:-1]


def propagate_constant_input(model: AffineModel, box: Box, x0, u, duration: float, substeps: int):
    """Exact flow of ``model`` with constant ``u`` for ``duration`` s, stopped at the first facet crossing.

    Returns ``(x_end, tau, facet)``: ``facet`` is None when ``box`` is not left within ``duration``
    (``x_end`` is then the state at ``duration``), else the crossed facet, ``tau`` the crossing time
    (Brent, 1e-13 s) and ``x_end`` the crossing point. Crossings are searched on ``substeps``
    equal sub-intervals (a double crossing within one sub-interval is not seen).
    """
    x0 = np.asarray(x0, dtype=float)
    M = _augmented(model, np.asarray(u, dtype=float))
    nsub = max(1, int(substeps))
    h = duration / nsub
    E = expm_small(M * h)
    z = np.append(x0, 1.0)
    normals, offsets = box.normals, box.offsets
    for i in range(nsub):
        z_next = E @ z
        g = normals @ z_next[:-1] - offsets
        if np.any(g > _OUTSIDE_TOL):
            best_tau, best_f = np.inf, None
            for f in np.flatnonzero(g > _OUTSIDE_TOL):

                def gf(s, f=f, z=z):
                    return float(normals[f] @ (expm_small(M * s) @ z)[:-1] - offsets[f])

                g0 = gf(0.0)
                s = 0.0 if g0 >= 0 else brentq(gf, 0.0, h, xtol=_CROSSING_XTOL_S, rtol=_CROSSING_RTOL)
                if s < best_tau:
                    best_tau, best_f = s, int(f)
            x_cross = (expm_small(M * best_tau) @ z)[:-1]
            return x_cross, i * h + best_tau, best_f
        z = z_next
    return z[:-1], duration, None


def build_schedule(
    entry_state,
    legs: list[Leg],
    dt: float,
    max_time: float,
    t0: float = 0.0,
    substeps: int = SCHEDULE_SUBSTEPS,
    robust: bool = False,
    input_box: Box | None = None,
    robust_options: dict | None = None,
) -> OpenLoopSchedule:
    """Sampled nominal closed loop through ``legs`` as one schedule at the control rate (§IV).

    ``entry_state`` ``(n,)`` must lie in ``legs[0].box`` (1e-6 m tolerance); consecutive legs must
    share the crossed facet. ``dt``: control period (s); ``max_time``: longest schedule (s);
    ``substeps`` (>= 20 recommended) sub-intervals per period for crossing detection. ``robust``:
    replace every leg's vertex inputs by :func:`robust_vertex_inputs` (input set: ``input_box``, else
    each leg's ``input_box``, else the bounding box of the leg's own vertex inputs, a sound but
    smaller subset of U; ``robust_options`` are passed on). The result says ``completed=False``
    with a message when the nominal path leaves a tile through a facet other than the intended one
    (the schedule then ends with that period) or when ``max_time`` ends it.
    """
    if not legs:
        raise ValueError("build_schedule: legs must not be empty")
    if dt <= 0 or max_time <= 0:
        raise ValueError(f"build_schedule: dt and max_time must be > 0, got dt={dt}, max_time={max_time}")
    x = np.asarray(entry_state, dtype=float).reshape(-1)
    if x.shape != (legs[0].box.n,):
        raise ShapeError(f"entry_state: expected shape ({legs[0].box.n},), got {x.shape}")
    if not legs[0].box.contains(x, tol=CONTAINS_TOL):
        raise ValueError(f"entry_state {x.tolist()} is not in the first leg's box {legs[0].box.bounds()}")
    if robust:
        legs = robust_legs(legs, input_box, **(robust_options or {}))
    ids = [leg.tile_id if leg.tile_id is not None else i for i, leg in enumerate(legs)]
    inputs, states, leg_idx = [], [x.copy()], []
    tiles, switches = [ids[0]], []
    t = float(t0)
    leg_i = 0
    completed, message = False, ""
    n_max = int(np.ceil(max_time / dt - 1e-9))
    done = False
    for _ in range(n_max):
        leg = legs[leg_i]
        u = leg.law(x)
        inputs.append(u)
        leg_idx.append(leg_i)
        remaining = dt
        while remaining > 1e-15:
            leg = legs[leg_i]
            nsub = max(1, int(np.ceil(substeps * remaining / dt - 1e-9)))
            x_new, tau, facet = propagate_constant_input(leg.model, leg.box, x, u, remaining, nsub)
            if facet is None:
                x = x_new
                break
            t_cross = t + (dt - remaining) + tau
            if facet != leg.exit_facet:
                axis, side = facet_axis_side(facet)
                message = (f"nominal path left leg {leg_i} (tile {ids[leg_i]}) through facet {facet} "
                           f"(axis {axis}, {'upper' if side else 'lower'}) at t = {t_cross:.4f} s, "
                           f"not the intended facet {leg.exit_facet}")
                x = flow(leg.model, x_new, u, remaining - tau)  # keep states on the control grid
                done = True
                break
            switches.append(t_cross)
            remaining -= tau
            if leg_i == len(legs) - 1:
                # Back in observation: finish the held control period with the last model.
                x = flow(leg.model, x_new, u, remaining)
                completed, done = True, True
                message = f"returned to observation at t = {t_cross:.4f} s"
                break
            nxt = legs[leg_i + 1]
            if not nxt.box.contains(x_new, tol=CONTAINS_TOL):
                raise ValueError(f"legs: leg {leg_i + 1} (tile {ids[leg_i + 1]}) does not contain the exit point "
                                 f"{x_new.tolist()} of leg {leg_i} through facet {facet}")
            leg_i += 1
            tiles.append(ids[leg_i])
            x = x_new
        t += dt
        states.append(x.copy())
        if done:
            break
    if not done:
        message = f"max_time {max_time} s reached in leg {leg_i} (tile {ids[leg_i]})"
    m = legs[0].model.m
    return OpenLoopSchedule(float(t0), float(dt), np.array(inputs).reshape(-1, m), np.array(states), tiles,
                            switches, completed, message, np.array(leg_idx, dtype=int))


# --------------------------------------------------------------------------------------------------
# Robust schedules (beyond the paper, docs/ARCHITECTURE.md §9.6)
# --------------------------------------------------------------------------------------------------


def _input_bounds(input_box) -> list[tuple[float, float]]:
    """``[(lo_i, hi_i)]`` from a Box or an ``(m, 2)`` array of bounds."""
    if isinstance(input_box, Box):
        return list(zip(input_box.lo.tolist(), input_box.hi.tolist()))
    b = np.asarray(input_box, dtype=float)
    return [(float(a), float(c)) for a, c in b]


#: Feasibility tolerance (relative to the row scale) of the closed-form centring LPs: a basic
#: solution is feasible when it violates no input bound by more than this.
_CENTRING_TOL = 1e-9


def _centring_lp(box: Box, exit_facet: int, model: AffineModel, input_box, gain: float):
    """Per vertex: max exit speed s.t. lateral velocity ``= -gain (v_j - centre)`` on every lateral
    axis, ``u in U``. Returns ``(U (2^n, m), speeds (2^n,))``; speeds are ``-inf`` where infeasible.

    All vertices at once by enumerating basic solutions (:class:`_CentringLPs`); the one LP per
    vertex with HiGHS is kept as :func:`_centring_lp_reference` (they agree to rounding wherever the
    optimum is unique; tested)."""
    return _CentringLPs(box, exit_facet, model, input_box).solve(gain)


class _CentringLPs:
    """The centring LPs of every vertex of one (tile, exit facet, model, input box), for any gain.

    ``max n_e^T B u  s.t.  B_lat u = -gain (v_lat - centre_lat) - drift_lat,  lo <= u <= hi``: a bounded
    LP attains its optimum at a basic solution, where ``q = n - 1`` coordinates solve the equalities
    and the others sit at a bound. Each candidate is affine in the gain (``a + gain b``), so they are
    formed once and every gain of the bisection costs a few array operations."""

    def __init__(self, box: Box, exit_facet: int, model: AffineModel, input_box):
        axis, _ = facet_axis_side(exit_facet)
        self.n_e = box.normals[exit_facet]
        lateral = [d for d in range(box.n) if d != axis]
        self.model = model
        self.drift = model.drift(box.vertices)   # (nv, n)
        bounds = np.array(_input_bounds(input_box), dtype=float)
        lo, hi = bounds[:, 0], bounds[:, 1]
        self.lo, self.hi = lo, hi
        self.scale = 1.0 + np.maximum(np.abs(lo), np.abs(hi))
        self.cost = self.n_e @ model.B
        E = model.B[lateral]                                      # (q, m)
        f0 = -self.drift[:, lateral]                              # (nv, q): f = f0 + gain f1
        f1 = -(box.vertices[:, lateral] - box.center[lateral])
        q, m = E.shape
        nv = box.vertices.shape[0]
        a_list, b_list = [], []
        for free in itertools.combinations(range(m), q):
            free = list(free)
            fixed = [i for i in range(m) if i not in free]
            Ef = E[:, free]
            if q and abs(np.linalg.det(Ef)) <= 1e-12 * max(1.0, float(np.prod(np.linalg.norm(Ef, axis=1)))):
                continue
            for corner in itertools.product((0, 1), repeat=len(fixed)):
                a = np.zeros((nv, m))
                b = np.zeros((nv, m))
                if fixed:
                    a[:, fixed] = np.where(np.array(corner, dtype=bool), hi[fixed], lo[fixed])
                if q:
                    rhs = f0 - a[:, fixed] @ E[:, fixed].T if fixed else f0
                    a[:, free] = np.linalg.solve(Ef, rhs.T).T
                    b[:, free] = np.linalg.solve(Ef, f1.T).T
                a_list.append(a)
                b_list.append(b)
        self.a = np.array(a_list).reshape(-1, nv, m)   # (C, nv, m)
        self.b = np.array(b_list).reshape(-1, nv, m)

    def solve(self, gain: float):
        nv, m = self.drift.shape[0], self.lo.size
        if not self.a.shape[0]:
            return np.zeros((nv, m)), np.full(nv, -np.inf)
        u = self.a + float(gain) * self.b                                        # (C, nv, m)
        tol = _CENTRING_TOL * self.scale
        feas = np.all((u >= self.lo - tol) & (u <= self.hi + tol), axis=-1)      # (C, nv)
        u = np.clip(u, self.lo, self.hi)
        val = np.where(feas, u @ self.cost, -np.inf)
        best = np.argmax(val, axis=0)                                            # first maximum
        cols = np.arange(nv)
        ok = np.isfinite(val[best, cols])
        U = np.where(ok[:, None], u[best, cols], 0.0)
        speeds = np.where(ok, (self.drift + U @ self.model.B.T) @ self.n_e, -np.inf)
        return U, speeds


def _centring_lp_reference(box: Box, exit_facet: int, model: AffineModel, input_box, gain: float):
    """:func:`_centring_lp` with one HiGHS LP per vertex (the implementation before the batch)."""
    axis, side = facet_axis_side(exit_facet)
    n_e = box.normals[exit_facet]
    lateral = [d for d in range(box.n) if d != axis]
    centre = box.center
    nv = 2**box.n
    U = np.zeros((nv, model.m))
    speeds = np.full(nv, -np.inf)
    bounds = _input_bounds(input_box)
    for j, v in enumerate(box.vertices):
        drift = model.drift(v)
        cost = -(n_e @ model.B)
        A_eq = model.B[lateral] if lateral else None
        b_eq = (-gain * (v[lateral] - centre[lateral]) - drift[lateral]) if lateral else None
        res = linprog(cost, A_eq=A_eq, b_eq=b_eq, bounds=bounds, method="highs")
        if res.status == 0:
            U[j] = res.x
            speeds[j] = float(n_e @ (drift + model.B @ res.x))
    return U, speeds


def robust_vertex_inputs(
    box: Box,
    exit_facet: int,
    model: AffineModel,
    input_box,
    max_gain: float = ROBUST_MAX_GAIN,
    speed_fraction: float = ROBUST_SPEED_FRACTION,
    min_speed: float = ROBUST_MIN_SPEED,
    reference: bool = False,
) -> tuple[np.ndarray, float] | tuple[None, float]:
    """Vertex inputs whose nominal closed loop centres on the exit facet's middle (docs/ARCHITECTURE.md §9.6).

    At vertex ``j`` the input maximises the exit speed ``n_e^T vel_j`` subject to the lateral
    velocity ``vel_{j,d} = -gain (v_{j,d} - centre_d)`` on every axis ``d`` other than the exit axis.
    Because the Kuhn interpolation is affine per simplex and the model is affine, the nominal
    closed loop then has *exactly* ``xdot_d = -gain (x_d - centre_d)`` everywhere in the tile: the
    path converges to the centre line and leaves through the middle of the exit facet, with exit
    speed at least ``min_j`` of the vertex speeds. These inputs satisfy the vertex conditions
    (paper eqs. reachOriginal1-4) for the nominal model with side margin ``gain * half-width``.
    ``gain`` (1/s) is the largest in ``[0, max_gain]`` (bisection) that keeps every vertex speed
    ``>= max(min_speed, speed_fraction * best speed at gain 0)``. Returns ``(U, gain)``, or
    ``(None, nan)`` when even gain 0 is infeasible (the drift cannot be held laterally at some
    vertex); callers then keep the paper's inputs. ``input_box``: a Box or ``(m, 2)`` bounds.
    The LPs of all vertices are solved together for each gain (:class:`_CentringLPs`);
    ``reference=True`` solves them one by one with HiGHS instead (the benchmark's baseline).
    """
    if reference:   # one HiGHS LP per vertex and gain (the implementation before the batch; benchmarks)
        def solve(g):
            return _centring_lp_reference(box, exit_facet, model, input_box, g)
    else:
        solve = _CentringLPs(box, exit_facet, model, input_box).solve
    U0, s0 = solve(0.0)
    if not np.all(np.isfinite(s0)) or np.min(s0) < min_speed:
        return None, float("nan")
    need = max(min_speed, speed_fraction * float(np.min(s0)))

    def ok(g):
        U, s = solve(g)
        return (U, s) if np.all(np.isfinite(s)) and np.min(s) >= need else None

    hit = ok(max_gain)
    if hit is not None:
        return hit[0], float(max_gain)
    lo, hi, best = 0.0, float(max_gain), (U0, 0.0)
    for _ in range(ROBUST_GAIN_BISECTIONS):
        mid = 0.5 * (lo + hi)
        r = ok(mid)
        if r is not None:
            lo, best = mid, (r[0], mid)
        else:
            hi = mid
    return best[0], float(best[1])


def robust_legs(legs: list[Leg], input_box: Box | None = None, **options) -> list[Leg]:
    """Legs with :func:`robust_vertex_inputs` where they exist (else the leg's own inputs); a
    ``fixed`` leg keeps its inputs.

    Input set per leg: ``input_box``, else ``leg.input_box``, else the bounding box of the leg's
    vertex inputs (a subset of any box U containing them, so the inputs stay admissible)."""
    out = []
    for leg in legs:
        if leg.fixed:
            out.append(leg)
            continue
        bounds = input_box if input_box is not None else leg.input_box
        if bounds is None:
            bounds = np.stack([leg.vertex_inputs.min(axis=0), leg.vertex_inputs.max(axis=0)], axis=1)
        U, _ = robust_vertex_inputs(leg.box, leg.exit_facet, leg.model, bounds, **options)
        out.append(leg if U is None else Leg(leg.box, leg.exit_facet, leg.model, U, leg.tile_id, leg.input_box))
    return out
