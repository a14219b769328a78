"""Exit-facet probabilities of a blind tile by Monte Carlo over Theta (paper §IV-A, docs/ARCHITECTURE.md §9.6).

Two estimators, both returning :class:`ExitProbabilities`:

* :func:`paper_exit_probabilities` — the paper's ``p_k = Vol(Theta_reach^k(u)) / Vol(Theta)``: the
  fraction of models, uniform over Theta, for which the vertex conditions of facet ``k`` hold with
  the fixed vertex inputs (paper eq. thetaReach^k). They certify the *state-feedback* law.
* :func:`rollout_exit_probabilities` — beyond the paper: play the open-loop schedule actually
  executed (open_loop.py) under every sampled model and count the facet crossed first (docs/ARCHITECTURE.md §9.6:
  a blind tile is crossed open loop, which the paper's sets do not describe).

Sampling: Theta is a product of Frobenius balls; each ball (dimension d) is sampled uniformly as
``centre + eps * U^(1/d) * g / ||g||`` with ``g`` standard normal and ``U`` uniform on [0, 1]; with a
``radius_law`` (docs/ARCHITECTURE.md §4.7 "Sampling Theta") every ball of a sample is at
``centre + q eps g / ||g||`` instead, one ``q`` per sample drawn from the law; with an operating-point
law (``ModelSet.operating_law``) those draws are pinned at the reference's operating input and corrected.
All randomness comes from ``np.random.default_rng(seed)``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

import numpy as np

from blind_planner.blind.schedule import (
    CONTAINS_TOL,
    MAX_SCHEDULE_TIME_S,
    Leg,
    OpenLoopSchedule,
    build_schedule,
    expm_small,
    robust_legs,
)
from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box, facet_axis_side, incidence
from blind_planner.models.affine import ModelSet
from blind_planner.models.ode import rk4

#: Two-sided 95 % normal quantile.
Z95 = 1.959963984540054
#: Integration steps per control period in the rollouts (exact flow, or RK4 with a remainder field);
#: a crossing between two steps goes to the facet reached first by linear interpolation.
ROLLOUT_SUBSTEPS = 4
#: Default rollout time cap after ``t_start``: TIME_CAP_FACTOR times the remaining schedule, at least
#: MIN_TIME_CAP_S; a sample still inside then is ``stuck`` (a slow exit counts as no exit).
TIME_CAP_FACTOR = 3.0
MIN_TIME_CAP_S = 1.0


@dataclass(frozen=True)
class ExitProbabilities:
    """Per-facet exit probabilities of one blind tile and action.

    ``p`` ``(2n,)``: the probabilities to use (paper: renormalised; rollout: raw fractions);
    ``raw`` ``(2n,)``: sample fractions before any renormalisation; ``ci_halfwidth`` ``(2n,)``: 95 %
    Wilson half-width of ``p``; ``stuck``: fraction of rollout samples that exit no facet before the
    time cap (0 for the paper's estimator, whose uncertified mass is ``1 - sum(raw)``);
    ``renormalised``: whether ``p = raw / sum(raw)``; ``exit_times``: sorted times (s, from the
    rollout's start) at which the samples that leave the tile within the time cap cross their first
    facet, any facet (None for the paper's estimator, which plays no schedule). They give the blind
    action's time cost (docs/ARCHITECTURE.md §4.7, §9.8): :attr:`mean_exit_time` and
    :meth:`exit_time_quantile`, both conditional on leaving (the stuck mass stays in the tile, a
    self-loop of the transition system that charges the time again).
    """

    p: np.ndarray
    ci_halfwidth: np.ndarray
    raw: np.ndarray
    n_samples: int
    stuck: float = 0.0
    method: str = "paper"
    renormalised: bool = False
    exit_times: np.ndarray | None = None

    @property
    def mean_exit_time(self) -> float:
        """Mean first-exit time (s) of the samples that leave within the time cap; NaN if none does."""
        if self.exit_times is None or not len(self.exit_times):
            return float("nan")
        return float(np.mean(self.exit_times))

    def exit_time_quantile(self, q: float) -> float:
        """Upper ``q``-quantile (s) of the first-exit times of the samples that leave: the smallest
        sampled time with at least a fraction ``q`` of them at or below it (an order statistic,
        ``numpy.quantile(..., method="inverted_cdf")``); NaN if no sample leaves."""
        if not 0.0 < float(q) <= 1.0:
            raise ValueError(f"exit_time_quantile: q must be in (0, 1], got {q}")
        if self.exit_times is None or not len(self.exit_times):
            return float("nan")
        return float(np.quantile(self.exit_times, float(q), method="inverted_cdf"))

    @property
    def uncertified(self) -> float:
        """Probability mass the estimator could not attribute to a facet (``1 - sum(raw)``)."""
        return float(1.0 - np.sum(self.raw))

    def to_dict(self) -> dict:
        return {"p": self.p.tolist(), "ci_halfwidth": self.ci_halfwidth.tolist(), "raw": self.raw.tolist(),
                "n_samples": int(self.n_samples), "stuck": float(self.stuck), "method": self.method,
                "renormalised": bool(self.renormalised),
                "exit_times": None if self.exit_times is None else np.asarray(self.exit_times).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> ExitProbabilities:
        return cls(np.array(d["p"], dtype=float), np.array(d["ci_halfwidth"], dtype=float),
                   np.array(d["raw"], dtype=float), int(d["n_samples"]), float(d.get("stuck", 0.0)),
                   d.get("method", "paper"), bool(d.get("renormalised", False)),
                   None if d.get("exit_times") is None else np.array(d["exit_times"], dtype=float))


def wilson_halfwidth(counts, n: int, z: float = Z95) -> np.ndarray:
    """Half-width of the Wilson score interval for ``counts`` successes out of ``n``."""
    counts = np.asarray(counts, dtype=float)
    if n <= 0:
        raise ValueError(f"wilson_halfwidth: n must be > 0, got {n}")
    phat = counts / n
    denom = 1.0 + z * z / n
    return z / denom * np.sqrt(phat * (1.0 - phat) / n + z * z / (4.0 * n * n))


def _unit_directions(rng: np.random.Generator, n_samples: int, d: int) -> np.ndarray:
    """``(n_samples, d)`` directions uniform on the unit sphere (normalised standard normals)."""
    g = rng.standard_normal((n_samples, d))
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def _ball(rng: np.random.Generator, n_samples: int, center: np.ndarray, eps: float) -> np.ndarray:
    """``n_samples`` points uniform in the Frobenius ball of radius ``eps`` about ``center``."""
    shape = center.shape
    d = int(np.prod(shape))
    if eps == 0.0:
        return np.broadcast_to(center, (n_samples, *shape)).copy()
    g = _unit_directions(rng, n_samples, d)
    r = eps * rng.random(n_samples) ** (1.0 / d)
    return center[None] + (g * r[:, None]).reshape(n_samples, *shape)


def _shell(rng: np.random.Generator, center: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """One point per entry of ``radii`` ``(N,)``, uniform in direction at that Frobenius distance from ``center``."""
    n_samples, shape = radii.shape[0], center.shape
    g = _unit_directions(rng, n_samples, int(np.prod(shape)))
    return center[None] + (g * radii[:, None]).reshape(n_samples, *shape)


def sample_model_set(theta: ModelSet, n_samples: int, seed=0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples of Theta: ``A`` ``(N, n, n)``, ``B`` ``(N, n, m)``, ``c`` ``(N, n)`` (about
    ``theta.center.x_ref``). Uniform over the set, or with ``theta.radius_law`` at a fraction ``q`` of
    every radius (``q`` from the law, one per sample; directions uniform); with ``theta.operating_law``
    those draws are then pinned and corrected (:func:`_operating_point_samples`). ``seed`` is an int or a
    ``np.random.Generator``. A, B, c are drawn in that order (after the fractions)."""
    if n_samples <= 0:
        raise ValueError(f"n_samples: must be > 0, got {n_samples}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if theta.operating_law is not None:
        return _operating_point_samples(theta, *_law_samples(theta, n_samples, rng))
    return _law_samples(theta, n_samples, rng)


def _law_samples(theta: ModelSet, n_samples: int, rng: np.random.Generator):
    """Uniform over Theta, or on the shells of ``theta.radius_law``."""
    c0 = theta.center
    if theta.radius_law:
        law = np.asarray(theta.radius_law, dtype=float)
        if law.ndim != 1 or np.any(~np.isfinite(law)) or np.any(law < 0) or np.any(law > 1):
            raise ValueError(f"radius_law: fractions in [0, 1] expected, got {theta.radius_law!r}")
        q = law[rng.integers(0, law.size, n_samples)]
        return (_shell(rng, c0.A, q * float(theta.eps_A)), _shell(rng, c0.B, q * float(theta.eps_B)),
                _shell(rng, c0.c, q * float(theta.eps_c)))
    A = _ball(rng, n_samples, c0.A, float(theta.eps_A))
    B = _ball(rng, n_samples, c0.B, float(theta.eps_B))
    c = _ball(rng, n_samples, c0.c, float(theta.eps_c))
    return A, B, c


def _clip_to_ball(dev: np.ndarray, eps: float) -> np.ndarray:
    """``dev`` ``(N, ...)`` scaled per sample onto the Frobenius ball of radius ``eps`` where it lies outside."""
    N = dev.shape[0]
    norm = np.linalg.norm(dev.reshape(N, -1), axis=1)
    scale = np.where(norm > eps, float(eps) / np.maximum(norm, np.finfo(float).tiny), 1.0)
    return dev * scale.reshape((N,) + (1,) * (dev.ndim - 1))


def _operating_point_samples(theta: ModelSet, A: np.ndarray, B: np.ndarray, c: np.ndarray):
    """The ``operating_point`` law (docs/ARCHITECTURE.md §4.7 "Sampling Theta") from draws ``A, B, c`` of
    the radius law: ``c`` follows ``B`` so that the velocity at the operating input ``u_op`` keeps only
    its own error (``dc = dc_drawn - dB u_op``), then every sample gets the cross-tile correction
    (``A + E``, ``c + E (x_b - x_i)``); the deviations are scaled back into Theta's balls where they
    leave them (Theta holds the truth; the law only weighs models inside it)."""
    law, c0 = theta.operating_law, theta.center
    dB = B - c0.B
    dc = c - c0.c - np.einsum("sij,j->si", dB, np.asarray(law.operating_input, dtype=float)) + law.correction_c
    dA = A - c0.A + law.correction_A
    return (c0.A + _clip_to_ball(dA, float(theta.eps_A)), B, c0.c + _clip_to_ball(dc, float(theta.eps_c)))


def reach_membership(box: Box, vertex_inputs, A, B, c, x_ref) -> np.ndarray:
    """``(N, 2n)`` boolean: sample ``s`` is in Theta_reach^k(u) (paper eq. thetaReach^k).

    Facet ``k``: ``n_i^T (A w_j + B u_j + c) <= 0`` for every vertex ``j`` and ``i in W_j \\ {k}``,
    and ``n_k^T (A w_j + B u_j + c) > 0`` for every ``j`` (``w_j = v_j - x_ref``, centred form).
    The sets are disjoint for different ``k`` (a vertex on facets k and k' would need both signs).
    """
    A, B, c = np.asarray(A, float), np.asarray(B, float), np.asarray(c, float)
    n = box.n
    U = np.asarray(vertex_inputs, dtype=float)
    if U.shape != (2**n, B.shape[-1]):
        raise ShapeError(f"vertex_inputs: expected ({2**n}, {B.shape[-1]}), got {U.shape}")
    W = box.vertices - np.asarray(x_ref, dtype=float)
    vel = np.einsum("sij,vj->svi", A, W) + np.einsum("sij,vj->svi", B, U) + c[:, None, :]
    P = vel @ box.normals.T  # (N, nv, 2n): n_i^T vel_j
    inc = incidence(n)
    bad_row = np.any((P > 0) & inc[None], axis=1)  # (N, 2n): some vertex violates facet i's side row
    exit_ok = np.all(P > 0, axis=1)  # (N, 2n): every vertex moves out through facet k
    n_bad = bad_row.sum(axis=1, keepdims=True)
    side_ok = (n_bad - bad_row) == 0  # every row other than facet k's own holds
    return side_ok & exit_ok


def paper_exit_probabilities(
    box: Box, vertex_inputs, theta: ModelSet, n_samples: int = 10_000, seed=0, renormalise: bool = True
) -> ExitProbabilities:
    """The paper's volume-ratio probabilities ``p_k`` by Monte Carlo over Theta (§IV-A).

    Renormalisation as in the paper ("if sum_k p_k < 1, the transition probabilities are normalized
    so that they sum to one"): ``p = raw / sum(raw)`` when ``0 < sum(raw) < 1``; ``p = raw`` when no
    sample is certified for any facet (sum 0). docs/ARCHITECTURE.md §9.6: unintended ``raw`` are nearly 0 by
    construction, so this hands all the uncertified mass to the intended facet; kept as the
    comparison baseline. ``ci_halfwidth`` is the Wilson half-width of ``raw`` scaled by the same
    factor (the sum is treated as fixed). Always uniform over Theta (a volume ratio), whatever its
    ``radius_law``.
    """
    A, B, c = sample_model_set(replace(theta, radius_law=()), n_samples, seed)
    member = reach_membership(box, vertex_inputs, A, B, c, theta.center.x_ref)
    counts = member.sum(axis=0)
    raw = counts / n_samples
    ci = wilson_halfwidth(counts, n_samples)
    total = float(raw.sum())
    if renormalise and 0.0 < total < 1.0:
        return ExitProbabilities(raw / total, ci / total, raw, n_samples, 0.0, "paper", True)
    return ExitProbabilities(raw.copy(), ci, raw, n_samples, 0.0, "paper", False)


# --------------------------------------------------------------------------------------------------
# Rollout of the executed open-loop schedule (beyond the paper)
# --------------------------------------------------------------------------------------------------


def _remainder_field(rng: np.random.Generator, n_samples: int, n: int, size: np.ndarray, magnitude: float):
    """A smooth random velocity perturbation per sample with ``||d(x)|| <= magnitude``:
    ``d_s(x) = magnitude * a_s * sin(omega_s . x + phi_s)``, ``a_s`` a unit vector, ``omega_s`` of
    scale ``2 pi / tile size`` (one oscillation per tile), ``phi_s`` uniform."""
    a = rng.standard_normal((n_samples, n))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    omega = rng.standard_normal((n_samples, n)) * (2.0 * np.pi / size)[None, :] / np.sqrt(n)
    phi = rng.uniform(0.0, 2.0 * np.pi, n_samples)

    def d(x, idx):
        return magnitude * a[idx] * np.sin(np.einsum("si,si->s", omega[idx], x) + phi[idx])[:, None]

    return d


def _velocity(A, B, c, x_ref, x, u, remainder, idx) -> np.ndarray:
    """Sampled affine velocity plus the optional remainder field, ``(k, n)``."""
    return np.einsum("sij,sj->si", A, x - x_ref) + B @ u + c + remainder(x, idx)


def rollout_first_exit(
    box: Box,
    schedule: OpenLoopSchedule,
    A,
    B,
    c,
    x_ref,
    entry_state,
    t_start: float | None = None,
    time_cap: float | None = None,
    substeps: int = ROLLOUT_SUBSTEPS,
    remainder=None,
    tail: str = "hold",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First facet of ``box`` crossed by each sampled model under ``schedule`` (vectorised).

    Every sample starts at ``entry_state`` at ``t_start`` (default ``schedule.t0``) and receives
    ``schedule.input_at(t)``; after the schedule's end the last input is held (``tail="hold"``) or
    zero (``"zero"``). Integration uses ``substeps`` equal steps per control period: exact (batched
    matrix exponential, the input being constant on each step) when ``remainder`` is None, else RK4
    with the extra velocity ``remainder(x, idx)`` (states ``(k, n)`` of the samples ``idx`` ->
    ``(k, n)``). A crossing between two steps is
    attributed to the facet reached first by linear interpolation. Returns ``labels`` ``(N,)`` (facet
    index, -1 when no facet is crossed within ``time_cap`` s after ``t_start``; default
    ``max(3 x remaining schedule, 1 s)``), exit times ``(N,)`` (NaN if stuck) and exit points ``(N, n)``.
    """
    A, B, c = np.asarray(A, float), np.asarray(B, float), np.asarray(c, float)
    N, n = c.shape
    m = B.shape[-1]
    x_ref = np.asarray(x_ref, dtype=float)
    if tail not in ("hold", "zero"):
        raise ValueError(f"tail: expected 'hold' or 'zero', got {tail!r}")
    x0 = np.asarray(entry_state, dtype=float).reshape(-1)
    if x0.shape != (n,):
        raise ShapeError(f"entry_state: expected shape ({n},), got {x0.shape}")
    if not box.contains(x0, tol=CONTAINS_TOL):
        raise ValueError(f"entry_state {x0.tolist()} is not in the tile {box.bounds()}")
    t_start = schedule.t0 if t_start is None else float(t_start)
    if time_cap is None:
        time_cap = max(TIME_CAP_FACTOR * (schedule.end_time - t_start), MIN_TIME_CAP_S)
    t_end = t_start + float(time_cap)
    dt = schedule.dt
    h_nom = dt / max(1, int(substeps))
    b0 = c - np.einsum("sij,j->si", A, x_ref)  # intercept at the origin per sample

    cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def exact_step(h):
        key = round(h, 12)
        if key not in cache:
            cache[key] = _step_maps(A, B, b0, h)
        return cache[key]

    def input_at(t):
        return _schedule_input(schedule, t, tail, m)

    labels = np.full(N, -1, dtype=int)
    times = np.full(N, np.nan)
    points = np.full((N, n), np.nan)
    normals, offsets = box.normals, box.offsets
    # Compact arrays of the samples still inside (re-sliced only when some leave).
    idx = np.arange(N)
    x = np.broadcast_to(x0, (N, n)).copy()
    g_prev = np.minimum(x @ normals.T - offsets, 0.0)
    A_a, B_a, c_a = A, B, c
    steps: dict[float, tuple] = {}

    def step_arrays(h):
        key = round(h, 12)
        if key not in steps:
            steps[key] = tuple(arr[idx] for arr in exact_step(h))
        return steps[key]

    t = t_start
    while t < t_end - 1e-12 and idx.size:
        k = int(np.floor((t - schedule.t0) / dt + 1e-9))
        t_next = min(schedule.t0 + (k + 1) * dt, t_end)  # the input is constant until the next period
        u = input_at(t)
        span = t_next - t
        nsub, h = _substeps(span, h_nom)
        for _ in range(nsub):
            if not idx.size:
                break
            if remainder is None:
                Phi, Gam, gam = step_arrays(h)
                xn = np.einsum("sij,sj->si", Phi, x) + Gam @ u + gam
            else:
                xn = rk4(partial(_velocity, A_a, B_a, c_a, x_ref, u=u, remainder=remainder, idx=idx), x, h)
            g_new = xn @ normals.T - offsets
            out = np.any(g_new > 0, axis=1)
            if np.any(out):
                _record_exits(out, idx, x, xn, g_prev, g_new, t, h, labels, times, points)
                keep = ~out
                idx, x, g_prev = idx[keep], xn[keep], g_new[keep]
                A_a, B_a, c_a = A[idx], B[idx], c[idx]
                steps.clear()
            else:
                x, g_prev = xn, g_new
            t += h
        t = t_next
    return labels, times, points



def rollout_first_exit_entries(
    box: Box,
    schedules: list[OpenLoopSchedule],
    samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    x_ref,
    entry_states,
    substeps: int = ROLLOUT_SUBSTEPS,
    tail: str = "hold",
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`rollout_first_exit` of several (schedule, entry state, model samples) at once.

    Entry ``e`` plays ``schedules[e]`` from ``entry_states[e]`` (at the schedule's ``t0``, default
    time cap) under its own samples ``samples[e] = (A, B, c)``; all schedules must share ``t0`` and
    ``dt``. One time loop advances every sample: the result per entry is the one
    :func:`rollout_first_exit` returns for it alone, bit for bit (same step matrices, computed per
    entry as there; same arithmetic per sample; tested). Exact flow only (no remainder field).
    Returns ``[(labels, times, points)]`` per entry.
    """
    if tail not in ("hold", "zero"):
        raise ValueError(f"tail: expected 'hold' or 'zero', got {tail!r}")
    E = len(schedules)
    if not (E == len(samples) == len(entry_states)) or E == 0:
        raise ValueError("rollout_first_exit_entries: need one schedule, sample set and entry state per entry")
    t0, dt = schedules[0].t0, schedules[0].dt
    if any(sc.t0 != t0 or sc.dt != dt for sc in schedules):
        raise ValueError("rollout_first_exit_entries: every schedule must share t0 and dt")
    x_ref = np.asarray(x_ref, dtype=float)
    sizes = [int(np.asarray(smp[2]).shape[0]) for smp in samples]
    n = int(np.asarray(samples[0][2]).shape[1])
    m = int(np.asarray(samples[0][1]).shape[-1])
    starts = np.concatenate(([0], np.cumsum(sizes)))
    N = int(starts[-1])
    x0 = np.empty((N, n))
    t_end = np.empty(E)
    for e, (sc, xe) in enumerate(zip(schedules, entry_states)):
        xe = np.asarray(xe, dtype=float).reshape(-1)
        if xe.shape != (n,):
            raise ShapeError(f"entry_states[{e}]: expected shape ({n},), got {xe.shape}")
        if not box.contains(xe, tol=CONTAINS_TOL):
            raise ValueError(f"entry_state {xe.tolist()} is not in the tile {box.bounds()}")
        x0[starts[e]:starts[e + 1]] = xe
        t_end[e] = t0 + float(max(TIME_CAP_FACTOR * (sc.end_time - t0), MIN_TIME_CAP_S))
    group = np.repeat(np.arange(E), sizes)
    h_nom = dt / max(1, int(substeps))
    cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def exact_step(h):
        key = round(h, 12)
        if key not in cache:   # per entry, as rollout_first_exit scales each entry's batch on its own
            parts = []
            for (A, B, c) in samples:
                A, B, c = np.asarray(A, float), np.asarray(B, float), np.asarray(c, float)
                parts.append(_step_maps(A, B, c - np.einsum("sij,j->si", A, x_ref), h))
            cache[key] = tuple(np.concatenate([pt[i] for pt in parts]) for i in range(3))
        return cache[key]

    def input_at(e, t):
        return _schedule_input(schedules[e], t, tail, m)

    labels = np.full(N, -1, dtype=int)
    times = np.full(N, np.nan)
    points = np.full((N, n), np.nan)
    normals, offsets = box.normals, box.offsets
    idx = np.arange(N)                       # samples still inside, in entry order
    x = x0.copy()
    g_prev = np.minimum(x @ normals.T - offsets, 0.0)
    steps: dict[float, tuple] = {}

    def blocks():
        """Slices of the compact arrays per entry (idx stays sorted, so each entry is contiguous)."""
        cut = np.searchsorted(group[idx], np.arange(E + 1))
        return [(e, slice(int(cut[e]), int(cut[e + 1]))) for e in range(E) if cut[e + 1] > cut[e]]

    blk = blocks()
    live = np.ones(N, dtype=bool)   # of the compact arrays: still inside (exited samples are dropped lazily)

    def compact():
        nonlocal idx, x, g_prev, live, blk
        idx, x, g_prev = idx[live], x[live], g_prev[live]
        live = np.ones(idx.size, dtype=bool)
        steps.clear()
        blk = blocks()

    t = t0
    while idx.size:
        live &= t < t_end[group[idx]] - 1e-12   # time cap reached: stuck
        k = int(np.floor((t - t0) / dt + 1e-9))
        grid_next = t0 + (k + 1) * dt
        t_next_e = np.minimum(grid_next, t_end)
        spans = {float(t_next_e[e]) for e, _ in blk}
        if 2 * int(np.count_nonzero(live)) < live.size or (len(spans) > 1 and not np.all(live)):
            compact()
            if not idx.size:
                break
            spans = {float(t_next_e[e]) for e, _ in blk}
        u_of = {e: input_at(e, t) for e, _ in blk}   # constant over the control period
        if len(spans) > 1:   # some entry's time cap ends inside this period: advance it on its own
            parts = []
            for tn in sorted(spans):
                sel = np.isin(group[idx], [e for e, _ in blk if float(t_next_e[e]) == tn])
                parts.append(_advance_period(idx[sel], x[sel], g_prev[sel], group, t, tn, h_nom, exact_step,
                                             u_of, normals, offsets, labels, times, points))
            idx = np.concatenate([pt[0] for pt in parts])
            order = np.argsort(idx, kind="stable")
            idx = idx[order]
            x = np.concatenate([pt[1] for pt in parts])[order]
            g_prev = np.concatenate([pt[2] for pt in parts])[order]
            live = np.ones(idx.size, dtype=bool)
            steps.clear()
            blk = blocks()
        else:
            t_next = spans.pop()
            u_blocks = [(sl, u_of[e]) for e, sl in blk]
            span = t_next - t
            nsub, h = _substeps(span, h_nom)
            for _ in range(nsub):
                key = round(h, 12)
                if key not in steps:
                    steps[key] = tuple(arr[idx] for arr in exact_step(h))
                Phi, Gam, gam = steps[key]
                xn = np.einsum("sij,sj->si", Phi, x)
                for sl, u in u_blocks:
                    xn[sl] += Gam[sl] @ u
                xn += gam
                g_new = xn @ normals.T - offsets
                out = np.any(g_new > 0, axis=1) & live
                if np.any(out):
                    _record_exits(out, idx, x, xn, g_prev, g_new, t, h, labels, times, points)
                    live &= ~out
                x, g_prev = xn, g_new
                t += h
                n_live = int(np.count_nonzero(live))
                if n_live == 0:
                    idx = idx[:0]
                    break
                if 2 * n_live < live.size:   # compact once half the rows are dead weight
                    compact()
                    u_blocks = [(sl, u_of[e]) for e, sl in blk]
        t = grid_next   # rollout_first_exit sets t = min(grid, t_end): an entry ended here leaves next pass
    return [(labels[starts[e]:starts[e + 1]], times[starts[e]:starts[e + 1]], points[starts[e]:starts[e + 1]])
            for e in range(E)]


def _substeps(span: float, h_nom: float) -> tuple[int, float]:
    """``(count, size)`` of the equal substeps, none longer than ``h_nom`` (to 1e-9), over one period's ``span``."""
    nsub = max(1, int(np.ceil(span / h_nom - 1e-9)))
    return nsub, span / nsub


def _step_maps(A: np.ndarray, B: np.ndarray, b0: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation over ``h`` of ``xdot = A x + B u + b0`` per sample (``A`` ``(N, n, n)``,
    ``B`` ``(N, n, m)``, ``b0`` ``(N, n)``, input held): ``x' = Phi x + Gam u + gam``."""
    N, n, m = B.shape
    M = np.zeros((N, n + m + 1, n + m + 1))
    M[:, :n, :n] = A
    M[:, :n, n:n + m] = B
    M[:, :n, -1] = b0
    E = expm_small(M * h)
    return E[:, :n, :n], E[:, :n, n:n + m], E[:, :n, -1]


def _schedule_input(schedule: OpenLoopSchedule, t: float, tail: str, m: int) -> np.ndarray:
    """The schedule's input at ``t``; past its end the last input (``tail="hold"``) or zero."""
    u = schedule.input_at(t)
    if u is None:
        return schedule.inputs[-1] if tail == "hold" else np.zeros(m)
    return u


def _record_exits(out, idx, x, xn, g_prev, g_new, t, h, labels, times, points) -> None:
    """First facet crossed by the samples ``out`` between two states (linear interpolation)."""
    gp, gn = g_prev[out], g_new[out]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(gn > 0, gp / (gp - gn), np.inf)
    f = np.argmin(frac, axis=1)
    fr = np.clip(frac[np.arange(f.size), f], 0.0, 1.0)
    o = idx[out]
    labels[o] = f
    times[o] = t + fr * h
    points[o] = x[out] + fr[:, None] * (xn[out] - x[out])


def _advance_period(idx, x, g_prev, group, t, t_next, h_nom, exact_step, u_of, normals, offsets,
                    labels, times, points):
    """One control period ``[t, t_next)`` for the samples ``idx`` (sorted), entry by entry."""
    span = t_next - t
    nsub, h = _substeps(span, h_nom)
    for _ in range(nsub):
        if not idx.size:
            break
        Phi, Gam, gam = (arr[idx] for arr in exact_step(h))
        xn = np.einsum("sij,sj->si", Phi, x)
        g = group[idx]
        for e in np.unique(g):
            sl = g == e
            xn[sl] += Gam[sl] @ u_of[int(e)]
        xn += gam
        g_new = xn @ normals.T - offsets
        out = np.any(g_new > 0, axis=1)
        if np.any(out):
            _record_exits(out, idx, x, xn, g_prev, g_new, t, h, labels, times, points)
            keep = ~out
            idx, x, g_prev = idx[keep], xn[keep], g_new[keep]
        else:
            x, g_prev = xn, g_new
        t += h
    return idx, x, g_prev

def rollout_exit_probabilities(
    box: Box,
    schedule_or_vertex_inputs,
    theta: ModelSet,
    entry_state=None,
    n_samples: int = 10_000,
    seed=0,
    t_start: float | None = None,
    time_cap: float | None = None,
    substeps: int = ROLLOUT_SUBSTEPS,
    remainder: float = 0.0,
    tail: str = "hold",
    exit_facet: int | None = None,
    model=None,
    dt: float = 0.05,
    max_time: float = MAX_SCHEDULE_TIME_S,
) -> ExitProbabilities:
    """Exit probabilities of ``box`` under the open-loop schedule actually executed (docs/ARCHITECTURE.md §9.6).

    ``schedule_or_vertex_inputs``: an :class:`OpenLoopSchedule` (``entry_state`` defaults to its
    nominal state at ``t_start``), or vertex inputs ``(2^n, m)``, from which a one-tile schedule is
    built with ``exit_facet``, ``model`` (default ``theta.center``), ``dt`` and ``max_time``
    (``entry_state`` then required). Models are sampled uniformly from Theta (seeded); with
    ``remainder > 0`` (m/s) each sample also gets a bounded smooth random velocity field
    ``||d(x)|| <= remainder`` to stand for the within-tile nonlinearity (docs/ARCHITECTURE.md §9.3). ``p = raw`` are
    the fractions of samples leaving through each facet first (not renormalised); ``stuck`` is the
    fraction leaving none within the time cap, so ``sum(p) + stuck = 1``.
    """
    if isinstance(schedule_or_vertex_inputs, OpenLoopSchedule):
        schedule = schedule_or_vertex_inputs
        if entry_state is None:
            t_s = schedule.t0 if t_start is None else t_start
            k = schedule.step_index(t_s)
            if abs(schedule.t0 + k * schedule.dt - t_s) > 1e-9:
                raise ValueError("entry_state: needed when t_start is not on the schedule's control grid")
            entry_state = schedule.nominal_states[k]
    else:
        if exit_facet is None or entry_state is None:
            raise ValueError("rollout_exit_probabilities: vertex inputs need exit_facet and entry_state")
        leg = Leg(box, exit_facet, theta.center if model is None else model, schedule_or_vertex_inputs)
        schedule = build_schedule(entry_state, [leg], dt, max_time)
    rng = np.random.default_rng(seed)
    A, B, c = sample_model_set(theta, n_samples, rng)
    field_fn = _remainder_field(rng, n_samples, box.n, box.size, float(remainder)) if remainder > 0 else None
    labels, times, _ = rollout_first_exit(box, schedule, A, B, c, theta.center.x_ref, entry_state, t_start,
                                          time_cap, substeps, field_fn, tail)
    counts = np.array([np.sum(labels == k) for k in range(2 * box.n)])
    raw = counts / n_samples
    stuck = float(np.mean(labels < 0))
    t_s = schedule.t0 if t_start is None else float(t_start)
    return ExitProbabilities(raw.copy(), wilson_halfwidth(counts, n_samples), raw, n_samples, stuck, "rollout", False,
                             np.sort(times[labels >= 0] - t_s))


def default_entry_states(box: Box, exit_facet: int, inset: float = 1e-9) -> np.ndarray:
    """``(2n-1, n)`` centres of every facet but the exit facet, moved ``inset`` (relative) inside:
    where a nominal path coming from a neighbouring tile enters."""
    pts = [box.facet_center(k) for k in range(2 * box.n) if k != exit_facet]
    return np.array([p + inset * (box.center - p) for p in pts])


#: Entry points of an entry-conditioned rollout (:func:`facet_entry_states`): the facet centre and the
#: points this fraction of the way from it to the facet's corners (the middle of the facet, where the
#: reach law of an observed tile or a blind leg aiming at a facet's middle crosses it).
ENTRY_SPREAD = 0.5


def facet_entry_states(box: Box, entry_facet: int, spread: float = ENTRY_SPREAD, inset: float = 1e-9) -> np.ndarray:
    """``(1 + 2^(n-1), n)`` entry states on facet ``entry_facet``: its centre and the points ``spread``
    of the way from the centre to each of its corners (only the centre when ``spread`` is 0), moved
    ``inset`` (relative) inside, as :func:`default_entry_states` (docs/ARCHITECTURE.md §4.7
    "Entry-conditioned outcomes")."""
    if not 0 <= int(entry_facet) < 2 * box.n:
        raise ValueError(f"entry_facet: expected a facet index in [0, {2 * box.n}), got {entry_facet}")
    if not 0.0 <= float(spread) <= 1.0:
        raise ValueError(f"spread: expected a fraction in [0, 1], got {spread}")
    centre = box.facet_center(int(entry_facet))
    pts = [centre]
    if spread > 0:
        pts += [centre + float(spread) * (v - centre) for v in box.vertices[box.facet_vertex_indices(int(entry_facet))]]
    return np.array([p + inset * (box.center - p) for p in pts])


#: Points per free axis of the ``facet`` entry grid (:func:`facet_grid_entry_states`; ``risk.entry_states``).
ENTRY_GRID = 5
#: ``risk.entry_states`` -> how the entry states of an entry facet are placed.
ENTRY_STATE_RULES = ("central", "facet")


def facet_grid_entry_states(box: Box, entry_facet: int, points: int | None = None, inset: float = 1e-9) -> np.ndarray:
    """``(points^(n-1), n)`` entry states covering facet ``entry_facet``: the midpoints of ``points``
    equal strata along each of its free axes (offsets ``(2 i + 1) / points - 1`` of the half-width),
    moved ``inset`` (relative) inside; ``points`` defaults to :data:`ENTRY_GRID` (read at call time).
    Equal weights make the pooled rollout the midpoint rule for an entry point uniform over the facet
    (``risk.entry_states: facet``, docs/ARCHITECTURE.md §4.7 "Entry-conditioned outcomes")."""
    points = ENTRY_GRID if points is None else points
    if not 0 <= int(entry_facet) < 2 * box.n:
        raise ValueError(f"entry_facet: expected a facet index in [0, {2 * box.n}), got {entry_facet}")
    if int(points) < 1:
        raise ValueError(f"points: expected at least 1 point per axis, got {points}")
    axis, _ = facet_axis_side(int(entry_facet))
    free = [a for a in range(box.n) if a != axis]
    offsets = (2.0 * np.arange(int(points)) + 1.0) / int(points) - 1.0
    grid = (np.stack(np.meshgrid(*([offsets] * len(free)), indexing="ij"), axis=-1).reshape(-1, len(free))
            if free else np.zeros((1, 0)))
    pts = np.repeat(box.facet_center(int(entry_facet))[None], len(grid), axis=0)
    pts[:, free] += grid * (box.size[free] / 2.0)[None, :]
    return pts + inset * (box.center[None, :] - pts)


def entry_states_of(box: Box, entry_facet: int, rule: str = "central", spread: float = ENTRY_SPREAD) -> np.ndarray:
    """The entry states of ``entry_facet`` under ``risk.entry_states`` ``rule``: ``central``
    (:func:`facet_entry_states`, the facet centre and the points ``spread`` of the way to its corners)
    or ``facet`` (:func:`facet_grid_entry_states`, the whole facet; ``spread`` does not apply)."""
    if rule == "central":
        return facet_entry_states(box, entry_facet, spread)
    if rule == "facet":
        return facet_grid_entry_states(box, entry_facet)
    raise ValueError(f"entry_states: expected one of {ENTRY_STATE_RULES}, got {rule!r}")


def tile_entry_rollout_probabilities(
    box: Box,
    exit_facet: int,
    entry_facet: int,
    solution,
    theta: ModelSet,
    dt: float,
    n_samples: int = 10_000,
    seed=0,
    spread: float = ENTRY_SPREAD,
    **kwargs,
) -> ExitProbabilities:
    """Rollout probabilities and exit times of one blind action entered through ``entry_facet``
    (beyond the paper, docs/ARCHITECTURE.md §4.7 "Entry-conditioned outcomes"): as
    :func:`tile_rollout_probabilities` with the entry states :func:`facet_entry_states` of that facet,
    each playing the schedule built from it (``kwargs``: robust, input_box, max_time, substeps,
    entry_rule: ``facet`` for :func:`facet_grid_entry_states` instead)."""
    return tile_entries_rollout_probabilities(box, exit_facet, [entry_facet], solution, theta, dt, n_samples,
                                              [seed], spread, **kwargs)[int(entry_facet)]


def tile_entries_rollout_probabilities(
    box: Box,
    exit_facet: int,
    entry_facets,
    solution,
    theta: ModelSet,
    dt: float,
    n_samples: int = 10_000,
    seeds=None,
    spread: float = ENTRY_SPREAD,
    robust: bool = False,
    input_box: Box | None = None,
    max_time: float = MAX_SCHEDULE_TIME_S,
    substeps: int = ROLLOUT_SUBSTEPS,
    entry_rule: str = "central",
) -> dict[int, ExitProbabilities]:
    """:func:`tile_entry_rollout_probabilities` for each of ``entry_facets`` (seed ``seeds[i]``, default
    the facet index), every entry's samples rolled out in one time loop (:func:`rollout_first_exit_entries`,
    the same counts as one call per entry facet). Per facet: ``n_samples`` split evenly over its entry
    states (:func:`entry_states_of` with ``entry_rule``, ``risk.entry_states``; seeded per state, as
    :func:`tile_rollout_probabilities` does) and pooled."""
    if not getattr(solution, "admissible", False) or solution.model is None:
        raise ValueError("tile_entries_rollout_probabilities: the solution is inadmissible (no model / inputs)")
    facets = [int(j) for j in entry_facets]
    if int(exit_facet) in facets:
        raise ValueError(f"entry_facets {facets}: the exit facet {exit_facet} cannot be an entry")
    seeds = facets if seeds is None else list(seeds)
    leg = Leg(box, exit_facet, solution.model, solution.vertex_inputs, input_box=input_box)
    legs = robust_legs([leg], input_box) if robust else [leg]
    groups, schedules, samples, entries = [], [], [], []
    for j, seed in zip(facets, seeds):
        pts = entry_states_of(box, j, entry_rule, spread)
        per = max(1, n_samples // len(pts))
        sub = np.random.default_rng(seed).integers(0, 2**63 - 1, size=len(pts))
        groups.append((j, len(schedules), len(pts), per))
        for x0, sd in zip(pts, sub):
            schedules.append(build_schedule(x0, legs, dt, max_time))
            samples.append(sample_model_set(theta, per, np.random.default_rng(int(sd))))
            entries.append(x0)
    results = rollout_first_exit_entries(box, schedules, samples, theta.center.x_ref, entries, substeps)
    method = "rollout_robust" if robust else "rollout"
    return {j: _pooled(box.n, results[first:first + count], schedules[first:first + count], per, method)
            for j, first, count, per in groups}


def _pooled(n: int, results, schedules, per: int, method: str) -> ExitProbabilities:
    """Counts of batched rollouts (:func:`rollout_first_exit_entries`, ``per`` samples per entry) pooled over
    their entries: first-exit facets, stuck mass and first-exit times measured from each schedule's t0."""
    counts = np.zeros(2 * n)
    n_stuck, total, exit_times = 0.0, 0, []
    for (labels, times, _), schedule in zip(results, schedules):
        counts += np.rint(np.array([np.sum(labels == k) for k in range(2 * n)]) / per * per)
        n_stuck += float(np.mean(labels < 0)) * per   # as the per-entry path accumulates it
        total += per
        exit_times.append(times[labels >= 0] - schedule.t0)
    raw = counts / total
    return ExitProbabilities(raw.copy(), wilson_halfwidth(counts, total), raw, total, float(n_stuck / total),
                             method, False, np.sort(np.concatenate(exit_times)))


def tile_rollout_probabilities(
    box: Box,
    exit_facet: int,
    solution,
    theta: ModelSet,
    dt: float,
    n_samples: int = 10_000,
    seed=0,
    robust: bool = False,
    input_box: Box | None = None,
    entry_states=None,
    remainder: float = 0.0,
    max_time: float = MAX_SCHEDULE_TIME_S,
    substeps: int = ROLLOUT_SUBSTEPS,
    batched: bool = True,
) -> ExitProbabilities:
    """Rollout probabilities of one blind action, pooled over entry states (docs/ARCHITECTURE.md §9.6).

    ``solution``: a :class:`~blind_planner.blind.nominal_model.NominalSolution` (its model and vertex
    inputs; ``robust`` re-chooses the inputs with :func:`open_loop.robust_vertex_inputs`, in
    ``input_box`` if given). ``entry_states`` ``(E, n)`` default to
    :func:`default_entry_states` (a blind tile's action does not know where its path will enter);
    the samples are split evenly over them (seeded per entry) and the counts pooled, so ``p`` is the
    average over entries; ``exit_times`` pools the first-exit times from every entry the same way (the
    blind action's time cost, docs/ARCHITECTURE.md §4.7). ``batched`` (default) rolls every entry's
    samples out in one time loop (:func:`rollout_first_exit_entries`, same counts as one rollout per entry; not with a
    ``remainder`` field). Raises ValueError for an inadmissible solution.
    """
    if not getattr(solution, "admissible", False) or solution.model is None:
        raise ValueError("tile_rollout_probabilities: the solution is inadmissible (no model / inputs)")
    entries = default_entry_states(box, exit_facet) if entry_states is None else np.atleast_2d(entry_states)
    leg = Leg(box, exit_facet, solution.model, solution.vertex_inputs, input_box=input_box)
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, 2**63 - 1, size=len(entries))
    per = max(1, n_samples // len(entries))
    # The robust inputs depend on the leg only: chosen once, not once per entry (same schedules).
    legs = robust_legs([leg], input_box) if robust else [leg]
    schedules = [build_schedule(entry, legs, dt, max_time) for entry in entries]
    if batched and remainder <= 0:
        samples = [sample_model_set(theta, per, np.random.default_rng(int(s))) for s in seeds]
        results = rollout_first_exit_entries(box, schedules, samples, theta.center.x_ref, entries, substeps)
        return _pooled(box.n, results, schedules, per, "rollout_robust" if robust else "rollout")
    counts = np.zeros(2 * box.n)
    n_stuck, total = 0.0, 0
    exit_times = []   # per entry: first-exit times from the entry (the schedule's t0) of the samples that leave
    for entry, s, schedule in zip(entries, seeds, schedules):
        r = rollout_exit_probabilities(box, schedule, theta, entry, per, int(s), substeps=substeps,
                                       remainder=remainder)
        counts += np.rint(r.raw * per)
        n_stuck += r.stuck * per
        total += per
        exit_times.append(r.exit_times)
    raw = counts / total
    return ExitProbabilities(raw.copy(), wilson_halfwidth(counts, total), raw, total, float(n_stuck / total),
                             "rollout_robust" if robust else "rollout", False, np.sort(np.concatenate(exit_times)))
