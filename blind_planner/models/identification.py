"""Local affine identification in an observed tile (paper §III-A; docs/ARCHITECTURE.md §4.3).

The robot sends a piecewise-constant command ``u_k`` on ``[t_k, t_k + dt)`` and its pose is measured
at the ``t_k``. Samples ``(x, u, xdot)`` come from finite differences paired with the *midpoint*
state (:func:`finite_difference_samples`), and a least-squares fit gives the centred model
``xdot = A (x - x_ref) + B u + c`` (paper eq. approximateDynamics, centred as in
:mod:`blind_planner.models.affine`) with ``x_ref`` the tile centre, so ``c`` is the drift there.

Identification rule (:func:`identify_affine`). While exciting, the robot stays close to one point,
so the state spread is small and ``A`` is barely excited. The fit therefore minimises

    (1/N) sum_i ||A (x_i - x_ref) + B u_i + c - xdot_i||^2 + w_A ||A - A_0||_F^2

with ``A_0`` the prior's ``A`` (a neighbour's identified model) or zero without a prior, and ``B``,
``c`` unregularised. ``w_A`` (``prior_weight_A``, m^2) acts like adding ``w_A I`` to the sample
covariance of the positions: the data decide ``A`` along directions in which the positions spread
by more than ``sqrt(w_A)`` (default 0.05 m), the prior decides it elsewhere.

How many samples. Without the ridge (``w_A = 0``) each output has ``n + m + 1`` unknowns, so
``n + m + 1`` samples with affinely independent ``(x, u)`` determine the fit exactly. With the ridge
only ``(B, c)`` must come from the data: ``m + 1`` samples with affinely independent inputs suffice
in principle. We require one more sample than that (``m + 2``, resp. ``n + m + 2``) so that the
residual has a degree of freedom and can flag a non-affine tile, plus a bound on the condition
number of the column-scaled regressor.

Noisy poses (docs/ARCHITECTURE.md §4.3). A position noise ``sigma`` becomes a velocity noise of
``sqrt(2) sigma / dt`` in the finite differences, so with a few millimetres the residual rule above
is never met. :func:`identify_affine_positions` fits the same centred model on the positions with the
model integrated (white noise, so the residuals estimate ``sigma``), with the nearest identified
tile as a Gaussian prior on ``B`` and ``c``, and reports a confidence bound
(:class:`IdentificationError`) that the certificates use. :class:`OnlineIdentifier` switches to it
when the finite-difference residual shows noise (``noise_model="auto"``); without noise nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import lsq_linear

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel

#: Default ridge weight on A (m^2): data decide A along directions where positions spread > 5 cm.
DEFAULT_PRIOR_WEIGHT_A = 0.05**2

#: Default relative tolerance on the sampling period when pairing consecutive poses.
DEFAULT_DT_RTOL = 0.05

# Defaults of OnlineIdentifier (docs/ARCHITECTURE.md §4.3); the identification core passes min_samples,
# max_condition and the excitation amplitude from the scenario and uses these for the rest.
#: Largest condition number of the column-scaled regressor for a usable fit.
DEFAULT_MAX_CONDITION = 1e3
#: Largest residual RMS (m/s) for a usable fit: above it the tile is not affine enough to certify.
DEFAULT_MAX_RESIDUAL = 0.05
#: Probe on one new input axis per step 1..m (input units, m/s): a fifth of the case study's 5 m/s
#: bound, a clear signal for a column of B within one period that does not throw the robot far.
DEFAULT_PROBE_AMPLITUDE = 1.0
#: Amplitude (m/s) of the cyclic excitation after the probes.
DEFAULT_EXCITATION_AMPLITUDE = 0.5
#: Centring velocity ``gain * (x_ref - x)`` (1/s) and its speed cap (m/s): pulls the robot back toward
#: the tile centre within a few steps (0.33 s time constant) and leaves input authority for the probes.
DEFAULT_CENTERING_GAIN = 3.0
DEFAULT_MAX_CENTERING_SPEED = 1.0
#: Largest move per step of an excitation offset (probe or cycle), as a fraction of the tile's smallest
#: half side (:meth:`OnlineIdentifier.excitation_scale`): the offsets alternate in sign and the centring
#: pulls back, so a fifth of the half side per step keeps most of it in reserve for the drift-cancelling
#: error. Binds only in small tiles or at slow control rates (1 m tiles at 20 Hz: 1 m/s moves 5 cm).
EXCITATION_STEP_FRACTION = 0.2
#: Holding the robot in its tile (issue 11): with ``hold_margin`` set, an excitation offset (probe or
#: cycle) of an identification with a prior whose predicted next state (control model, one period) would
#: lie less than ``hold_margin`` inside the tile is postponed while the centring input alone moves the
#: robot deeper into the tile (:meth:`OnlineIdentifier.next_input`); the excitation sequence does not
#: advance meanwhile. At the edge of the control authority (the centring input saturated, a few cm/s
#: inward) the robot enters a tile at a corner and a 1 m/s probe carried it out at the next step, every
#: visit. At most this long in all per identifier (s): then the offsets are played whatever they predict.
DEFAULT_MAX_HOLD_S = 2.0
#: Weak ridge (per sample mean) of the control model's B and c toward the prior (or zero): fixes the
#: input directions not yet probed without overriding the data.
DEFAULT_CONTROL_PRIOR_WEIGHT = 1e-3
#: Tikhonov weight toward the anchor input in :func:`drift_cancelling_input`: only breaks ties when
#: ``B`` is rank deficient.
ANCHOR_WEIGHT = 1e-9

# Noise-aware identification (docs/ARCHITECTURE.md §4.3): the position fit, its readiness and its inputs.
#: Identification modes: ``auto`` switches to the position fit once the finite differences show noise;
#: ``none`` keeps the finite-difference rule only.
NOISE_MODELS = ("auto", "none")
#: Confidence factor of :class:`IdentificationError` (the bound is this many RMS errors).
DEFAULT_ERROR_CONFIDENCE = 2.0
#: Input deviation (m/s) from the identification's mean input at which readiness evaluates the bound.
#: Readiness mostly asks for the drift to be pinned down: at centimetres of noise the data shrink the
#: bound on B only slowly (it stays near the prior's, ~0.2 at 5 cm), so weighting it by the full
#: deviation of the vertex controls (~1-2 m/s) would hold every identification to its step limit;
#: the certificates use the full bound at every vertex control anyway (docs/ARCHITECTURE.md §4.4).
DEFAULT_REFERENCE_INPUT_DEVIATION = 0.5
#: Readiness of the position fit: its velocity error bound at that deviation (m/s).
DEFAULT_MAX_VELOCITY_ERROR = 0.15
#: Largest condition number of the column-scaled position regressor for a finite bound (its columns,
#: integrated inputs and time, are far more collinear than the finite-difference regressor's).
POSITION_FIT_MAX_CONDITION = 1e6
#: Fewest residual degrees of freedom from which a position fit estimates the noise itself.
MIN_NOISE_DOF = 3
#: Fewest pose pairs of a position fit (one second at 20 Hz).
DEFAULT_NOISY_MIN_SAMPLES = 20
#: After this many steps of one identifier the position fit is accepted with whatever bound it has
#: (the certificates include it, so this only ends the data collection).
DEFAULT_MAX_NOISY_STEPS = 200
#: Excitation of the position fit: the centring target moves to ``x_ref + excursion * d`` with ``d``
#: cycling through +e_1, +e_2, -e_1, -e_2, ... every ``excursion_steps`` steps. Slow, large moves
#: (0.5 m peak to peak, 0.4 s each) carry information about B in the positions; the step-by-step
#: cycle of the finite-difference rule moves the robot by millimetres, below the noise.
DEFAULT_EXCURSION = 0.25
DEFAULT_EXCURSION_STEPS = 8


# ---------------------------------------------------------------------------------------- samples
def finite_difference_samples(
    times, states, inputs, dt: float | None = None, rel_tol: float = DEFAULT_DT_RTOL
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples ``(X (K, n), U (K, m), Xdot (K, n))`` from a sampled trajectory, ``K <= N - 1``.

    ``times`` ``(N,)`` s, ``states`` ``(N, n)`` (a NaN row is a missing pose), ``inputs`` ``(N, m)``:
    ``inputs[k]`` is the command held on ``[times[k], times[k+1])``. Row ``k`` and ``k+1`` form a
    sample only if both poses are finite, ``u_k`` is finite and ``times[k+1] - times[k]`` is one
    control period ``dt`` within ``rel_tol * dt`` (default 5 %: lockstep simulation is exact, real
    time jitters; a dropped or blind pose leaves a gap of about ``2 dt`` and is skipped, because the
    command may have changed inside it). The sample is ``xdot = (x_{k+1} - x_k) / (t_{k+1} - t_k)``
    at the midpoint state ``(x_k + x_{k+1}) / 2`` with ``u_k``: for a piecewise-constant input the
    difference quotient is the velocity at the midpoint to second order in ``dt``.
    ``dt`` defaults to the median of the time differences.
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    Xs = np.asarray(states, dtype=float)
    Us = np.asarray(inputs, dtype=float)
    N = t.shape[0]
    if Xs.ndim != 2 or Xs.shape[0] != N:
        raise ShapeError(f"finite_difference_samples: states must have shape ({N}, n), got {Xs.shape}")
    if Us.ndim != 2 or Us.shape[0] != N:
        raise ShapeError(f"finite_difference_samples: inputs must have shape ({N}, m), got {Us.shape}")
    n, m = Xs.shape[1], Us.shape[1]
    if N < 2:
        return np.zeros((0, n)), np.zeros((0, m)), np.zeros((0, n))
    dts = np.diff(t)
    if np.any(~np.isfinite(dts)) or np.any(dts <= 0):
        raise ValueError("finite_difference_samples: times must be finite and strictly increasing")
    if dt is None:
        dt = float(np.median(dts))
    if not dt > 0:
        raise ValueError(f"finite_difference_samples: dt must be > 0, got {dt}")
    good = (
        (np.abs(dts - dt) <= rel_tol * dt)
        & np.all(np.isfinite(Xs[:-1]), axis=1)
        & np.all(np.isfinite(Xs[1:]), axis=1)
        & np.all(np.isfinite(Us[:-1]), axis=1)
    )
    k = np.flatnonzero(good)
    Xdot = (Xs[k + 1] - Xs[k]) / dts[k, None]
    Xmid = 0.5 * (Xs[k] + Xs[k + 1])
    return Xmid, Us[k].copy(), Xdot


# ---------------------------------------------------------------------------------------- fitting
@dataclass(frozen=True)
class IdentificationResult:
    """Outcome of one least-squares fit.

    ``model`` is centred at ``x_ref``; ``residual_rms`` is ``sqrt(mean_i ||r_i||^2)`` in m/s over
    the data (not the ridge rows); ``condition_number`` is that of the column-scaled regressor
    actually solved (ridge rows included); ``reason`` is empty when ``ok``.
    """

    model: AffineModel
    residual_rms: float
    condition_number: float
    n_samples: int
    ok: bool
    reason: str = ""
    residual_rms_per_output: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: ``"finite_difference"`` (:func:`identify_affine`) or ``"positions"`` (:func:`identify_affine_positions`,
    #: whose ``residual_rms`` is that of the position residuals, in m).
    method: str = "finite_difference"
    #: The confidence bound of a position fit (None for finite differences: no noise model).
    error: IdentificationError | None = None
    #: ``(m,)`` m/s, the mean input of the samples fitted (None without samples): the data pin the
    #: model's velocity ``B u + c`` down at this input far better than ``B`` and ``c`` apart
    #: (``risk.theta_sampling: operating_point``, docs/ARCHITECTURE.md §4.7 "Sampling Theta").
    operating_input: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {
            "model": self.model.to_dict(),
            "residual_rms": float(self.residual_rms),
            "condition_number": float(self.condition_number) if np.isfinite(self.condition_number) else None,
            "n_samples": int(self.n_samples),
            "ok": bool(self.ok),
            "reason": self.reason,
            "method": self.method,
            "error": None if self.error is None else self.error.to_dict(),
        }


@dataclass(frozen=True)
class IdentificationError:
    """Confidence bound on the error of a noise-aware fit (docs/ARCHITECTURE.md §4.3, §4.4).

    For every unit normal ``n`` and input ``u`` (fixed, not chosen after seeing the error), at
    ``confidence`` standard deviations (about 95 % for the default 2)

        |n^T ((B_true - B) (u - u_ref) + (c0_true - c0))| <= eps_B ||u - u_ref|| + eps_c,

    where ``c0 = c + B u_ref`` is the model's velocity at the tile centre under ``u_ref``, the mean
    input of the identification (the data pin that velocity down far better than ``B`` and ``c``
    apart). This is the form in which the vertex conditions use it: each row is one ``n`` at one
    vertex control, and the worst case over Frobenius balls of radii ``eps_B``, ``eps_c`` is exactly
    the right-hand side (:func:`blind_planner.reach.facet.robust_facet_reachability`). ``A`` stays the
    ridge's (the prior's, or zero) as in the finite-difference fit; its error is not part of the bound.
    ``noise_std`` (m) is the estimated position noise per axis.
    """

    eps_B: float
    eps_c: float
    u_ref: np.ndarray
    noise_std: float
    confidence: float = 2.0

    def velocity_bound(self, input_deviation: float) -> float:
        """``eps_c + eps_B * input_deviation`` (m/s): the bound for inputs that far from ``u_ref``."""
        return float(self.eps_c + self.eps_B * input_deviation)

    def radii(self) -> tuple[float, float]:
        """``(eps_B, eps_c')`` about the unshifted model ``B u + c``: ``eps_c' = eps_c + eps_B ||u_ref||``."""
        return float(self.eps_B), float(self.eps_c + self.eps_B * np.linalg.norm(self.u_ref))

    def to_dict(self) -> dict:
        return {"eps_B": float(self.eps_B), "eps_c": float(self.eps_c), "u_ref": np.asarray(self.u_ref).tolist(),
                "noise_std": float(self.noise_std), "confidence": float(self.confidence)}

    @classmethod
    def from_dict(cls, d: dict) -> IdentificationError:
        return cls(float(d["eps_B"]), float(d["eps_c"]), np.asarray(d["u_ref"], dtype=float),
                   float(d["noise_std"]), float(d.get("confidence", 2.0)))


def _check_samples(X, U, Xdot, x_ref) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    Xdot = np.asarray(Xdot, dtype=float)
    if X.ndim != 2:
        raise ShapeError(f"identify_affine: X must have shape (N, n), got {X.shape}")
    N, n = X.shape
    if U.ndim != 2 or U.shape[0] != N:
        raise ShapeError(f"identify_affine: U must have shape ({N}, m), got {U.shape}")
    if Xdot.shape != (N, n):
        raise ShapeError(f"identify_affine: Xdot must have shape ({N}, {n}), got {Xdot.shape}")
    x_ref = np.asarray(x_ref, dtype=float).reshape(-1)
    if x_ref.shape != (n,):
        raise ShapeError(f"identify_affine: x_ref must have shape ({n},), got {x_ref.shape}")
    for name, arr in (("X", X), ("U", U), ("Xdot", Xdot), ("x_ref", x_ref)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"identify_affine: {name} contains non-finite values")
    return X, U, Xdot, x_ref


def _ridge_solve(
    X: np.ndarray,
    U: np.ndarray,
    Xdot: np.ndarray,
    x_ref: np.ndarray,
    w_A: float,
    A0: np.ndarray,
    w_B: float = 0.0,
    B0: np.ndarray | None = None,
    w_c: float = 0.0,
    c0: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Ridge least squares for ``(A, B, c)``; weights are per sample-mean (multiplied by N here).

    Returns ``(A, B, c, condition number of the column-scaled stacked regressor)``.
    """
    N, n = X.shape
    m = U.shape[1]
    p = n + m + 1
    Phi = np.hstack([X - x_ref, U, np.ones((N, 1))])
    rows, rhs = [Phi], [Xdot]
    scale = max(N, 1)
    if w_A > 0:
        R = np.zeros((n, p))
        R[:, :n] = np.eye(n)
        rows.append(np.sqrt(scale * w_A) * R)
        rhs.append(np.sqrt(scale * w_A) * A0.T)
    if w_B > 0:
        R = np.zeros((m, p))
        R[:, n : n + m] = np.eye(m)
        rows.append(np.sqrt(scale * w_B) * R)
        rhs.append(np.sqrt(scale * w_B) * (np.zeros((n, m)) if B0 is None else B0).T)
    if w_c > 0:
        R = np.zeros((1, p))
        R[0, -1] = 1.0
        rows.append(np.sqrt(scale * w_c) * R)
        rhs.append(np.sqrt(scale * w_c) * (np.zeros(n) if c0 is None else c0)[None, :])
    M = np.vstack(rows)
    Y = np.vstack(rhs)
    col = np.linalg.norm(M, axis=0)
    col[col == 0] = 1.0
    Ms = M / col
    sv = np.linalg.svd(Ms, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv.size == p and sv[-1] > 0 else float("inf")
    theta_s, *_ = np.linalg.lstsq(Ms, Y, rcond=None)
    theta = theta_s / col[:, None]
    return theta[:n].T, theta[n : n + m].T, theta[-1], cond


def identify_affine(
    X,
    U,
    Xdot,
    x_ref,
    prior: AffineModel | None = None,
    prior_weight_A: float = DEFAULT_PRIOR_WEIGHT_A,
    *,
    min_samples: int | None = None,
    max_condition: float = 1e4,
    max_residual: float = np.inf,
) -> IdentificationResult:
    """Least-squares centred affine model from samples (paper §III-A; rule in the module docstring).

    ``X`` ``(N, n)`` m, ``U`` ``(N, m)``, ``Xdot`` ``(N, n)`` m/s, ``x_ref`` ``(n,)``. ``A`` is ridge-
    regularised toward ``prior.A`` (zero without a prior) with weight ``prior_weight_A`` (m^2);
    ``B`` and ``c`` are unregularised. ``ok`` requires ``N >= min_samples`` (default ``m + 2`` with
    the ridge, ``n + m + 2`` without), ``condition_number <= max_condition`` and
    ``residual_rms <= max_residual``.
    """
    X, U, Xdot, x_ref = _check_samples(X, U, Xdot, x_ref)
    N, n = X.shape
    m = U.shape[1]
    if prior is not None and (prior.n != n or prior.m != m):
        raise ShapeError(f"identify_affine: prior has (n, m) = ({prior.n}, {prior.m}), samples have ({n}, {m})")
    if prior_weight_A < 0:
        raise ValueError(f"identify_affine: prior_weight_A must be >= 0, got {prior_weight_A}")
    if min_samples is None:
        min_samples = m + 2 if prior_weight_A > 0 else n + m + 2
    A0 = prior.A if prior is not None else np.zeros((n, n))
    if N == 0:
        model = prior.recentered(x_ref) if prior is not None else AffineModel(A0, np.zeros((n, m)), np.zeros(n), x_ref)
        return IdentificationResult(model, float("nan"), float("inf"), 0, False, "no samples", np.full(n, np.nan))
    A, B, c, cond = _ridge_solve(X, U, Xdot, x_ref, prior_weight_A, A0)
    model = AffineModel(A, B, c, x_ref)
    r = model.velocity(X, U) - Xdot
    rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    rms_out = np.sqrt(np.mean(r * r, axis=0))
    reasons = _data_problems(N, min_samples, cond, max_condition)
    if not rms <= max_residual:
        reasons.append(f"residual {rms:.3g} m/s > {max_residual:.3g} m/s")
    return IdentificationResult(model, rms, cond, N, not reasons, "; ".join(reasons), rms_out,
                                operating_input=U.mean(axis=0))


def _data_problems(count: int, min_samples: int, cond: float, max_condition: float) -> list[str]:
    """Why a fit's data are not enough yet (both fits' first readiness rules): too few samples, or an
    ill-conditioned regressor."""
    reasons = []
    if count < min_samples:
        reasons.append(f"too few samples: {count} < {min_samples}")
    if not cond <= max_condition:
        reasons.append(f"ill-conditioned regressor: condition number {cond:.3g} > {max_condition:.3g}")
    return reasons


# ---------------------------------------------------------------------------------------- noise-aware fit
def pose_segments(times, states, inputs, dt: float | None = None, rel_tol: float = DEFAULT_DT_RTOL) -> list[np.ndarray]:
    """Index runs ``[k0, ..., k1]`` (at least two poses) in which each pose is one period after the previous
    one, every pose is finite and the inputs between them are finite (the pairing rule of
    :func:`finite_difference_samples`); a gap (blind, dropped, paused) starts a new run."""
    t = np.asarray(times, dtype=float).reshape(-1)
    Xs = np.asarray(states, dtype=float)
    Us = np.asarray(inputs, dtype=float)
    N = t.shape[0]
    if Xs.ndim != 2 or Xs.shape[0] != N or Us.ndim != 2 or Us.shape[0] != N:
        raise ShapeError(f"pose_segments: states/inputs must have {N} rows, got {Xs.shape} and {Us.shape}")
    if N < 2:
        return []
    dts = np.diff(t)
    if np.any(~np.isfinite(dts)) or np.any(dts <= 0):
        raise ValueError("pose_segments: times must be finite and strictly increasing")
    if dt is None:
        dt = float(np.median(dts))
    good = ((np.abs(dts - dt) <= rel_tol * dt) & np.all(np.isfinite(Xs[:-1]), axis=1)
            & np.all(np.isfinite(Xs[1:]), axis=1) & np.all(np.isfinite(Us[:-1]), axis=1))
    runs, start = [], None
    for k, g in enumerate(good):
        if g and start is None:
            start = k
        if not g and start is not None:
            runs.append(np.arange(start, k + 1))
            start = None
    if start is not None:
        runs.append(np.arange(start, N))
    return runs


def _position_design(times, states, inputs, runs, x_ref):
    """Rows of the integrated model (see :func:`identify_affine_positions`): ``(Phi, Y, elapsed, inputs used)``."""
    t = np.asarray(times, dtype=float)
    X = np.asarray(states, dtype=float)
    U = np.asarray(inputs, dtype=float)
    n, m, S = X.shape[1], U.shape[1], len(runs)
    blocks, ys, els, used = [], [], [], []
    for i, idx in enumerate(runs):
        h = np.diff(t[idx])[:, None]
        L = idx.size
        onehot = np.zeros((L, S))
        onehot[:, i] = 1.0
        sa = np.vstack([np.zeros((1, n)), np.cumsum(h * (X[idx[:-1]] - x_ref), axis=0)])
        su = np.vstack([np.zeros((1, m)), np.cumsum(h * U[idx[:-1]], axis=0)])
        st = np.concatenate([[0.0], np.cumsum(h[:, 0])])[:, None]
        blocks.append(np.hstack([onehot, sa, su, st]))
        ys.append(X[idx])
        els.append(st[:, 0])
        used.append(U[idx[:-1]])
    return np.vstack(blocks), np.vstack(ys), np.concatenate(els), np.vstack(used)


def identify_affine_positions(
    times,
    states,
    inputs,
    x_ref,
    prior: AffineModel | None = None,
    prior_radii: tuple[float, float] | None = None,
    prior_weight_A: float = DEFAULT_PRIOR_WEIGHT_A,
    *,
    dt: float | None = None,
    rel_tol: float = DEFAULT_DT_RTOL,
    noise_std: float | None = None,
    noise_std_hint: float | None = None,
    confidence: float = DEFAULT_ERROR_CONFIDENCE,
    min_samples: int = DEFAULT_NOISY_MIN_SAMPLES,
    max_condition: float = 1e6,
    max_velocity_error: float = np.inf,
    reference_input_deviation: float = DEFAULT_REFERENCE_INPUT_DEVIATION,
) -> IdentificationResult:
    """Noise-aware centred affine fit on the measured *positions* (paper §III-A; docs/ARCHITECTURE.md §4.3).

    Finite differences turn a position noise ``sigma`` into a velocity noise ``sqrt(2) sigma / dt``
    (1.4 m/s for 5 cm at 20 Hz) and their errors are correlated, so their residual cannot certify
    anything. Here the model is integrated instead: inside a run of poses one period apart
    (:func:`pose_segments`) starting at pose ``k0``,

        x_k = p_run + sum_{j=k0}^{k-1} h_j (A (x_j - x_ref) + B u_j + c) + noise_k,

    with ``h_j`` the period, ``p_run`` the run's (unknown) true first position and the noise white, so
    ordinary least squares on the positions is the right estimator and its residuals estimate the
    noise. (``x_j`` in the ``A`` term is the measured pose: its noise only enters through ``A``, which
    is small and ridge-regularised.) Per output, the unknowns are one ``p`` per run, the row of ``A``,
    of ``B`` and ``c``:

    * ``A``: ridge toward ``prior.A`` (zero without a prior) with weight ``w_A sum_k tau_k^2``
      (``tau_k`` the time since the run's start), i.e. as in :func:`identify_affine` the data decide
      ``A`` only along directions in which the positions spread by more than ``sqrt(w_A)``.
    * ``B``, ``c``: unregularised without ``prior_radii``; with ``prior_radii = (eps_B, eps_c)`` (the
      prior's error bound in the sense of :class:`IdentificationError`, unshifted: paper eq.
      dynamicsBounds plus the prior's own error), a Gaussian prior about ``prior`` whose
      ``confidence``-sigma row bound is that radius (per-entry standard deviation
      ``eps / confidence``), so an uninformative data set reproduces the prior's radius and the data
      can only shrink it.
    * noise: ``sigma_i`` per output from the residuals of the fit without the ``B``/``c`` prior,
      ``sqrt(RSS_i / (N - tr H))`` (``H`` the hat matrix, ridge included), or ``noise_std`` when given.
      With fewer than :data:`MIN_NOISE_DOF` residual degrees of freedom the prior is weighted with
      ``noise_std_hint`` (e.g. the noise estimated in an earlier tile) instead, and the bound is infinite
      until the data can estimate the noise themselves.
    * bound (:class:`IdentificationError`): under the posterior covariance ``Cov_i = sigma_i^2
      (M^T M + D_i)^-1`` of output ``i`` (``M``: data and ridge rows, ``D_i`` the prior's precision
      rows), ``eps_B = confidence max_i sqrt(lambda_max(Cov_i[B, B]))`` and ``eps_c = confidence max_i
      sqrt(Var_i(c + B u_ref))``: the standard deviation of row ``i`` of the velocity error at an input
      ``u`` is at most ``(eps_B ||u - u_ref|| + eps_c) / confidence``. With a prior this is a credible
      bound of a Gaussian stand-in for the ball, not a worst case over it: it covers the truth as
      claimed when the prior's error is spread like its stand-in (tested: >= 90 % of 50 trials with
      prior errors drawn inside their radii).

    ``ok`` requires at least ``min_samples`` pose pairs, a column-scaled condition number
    ``<= max_condition`` and ``eps_c + eps_B * reference_input_deviation <= max_velocity_error``.
    ``n_samples`` counts the pose pairs; ``residual_rms`` is the RMS position residual (m).
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    X = np.asarray(states, dtype=float)
    U = np.asarray(inputs, dtype=float)
    if X.ndim != 2 or U.ndim != 2 or X.shape[0] != t.size or U.shape[0] != t.size:
        raise ShapeError(f"identify_affine_positions: need states (N, n), inputs (N, m) with N = {t.size}, "
                         f"got {X.shape} and {U.shape}")
    n, m = X.shape[1], U.shape[1]
    x_ref = np.asarray(x_ref, dtype=float).reshape(-1)
    if x_ref.shape != (n,):
        raise ShapeError(f"identify_affine_positions: x_ref must have shape ({n},), got {x_ref.shape}")
    if prior is not None and (prior.n != n or prior.m != m):
        raise ShapeError(f"identify_affine_positions: prior has (n, m) = ({prior.n}, {prior.m}), data ({n}, {m})")
    if prior_weight_A < 0:
        raise ValueError(f"identify_affine_positions: prior_weight_A must be >= 0, got {prior_weight_A}")
    prior = prior.recentered(x_ref) if prior is not None else None
    A0 = prior.A if prior is not None else np.zeros((n, n))
    runs = pose_segments(t, X, U, dt, rel_tol)
    K = int(sum(r.size - 1 for r in runs))
    if K == 0:
        model = prior if prior is not None else AffineModel(A0, np.zeros((n, m)), np.zeros(n), x_ref)
        return IdentificationResult(model, float("nan"), float("inf"), 0, False, "no samples",
                                    np.full(n, np.nan), "positions", None)
    Phi, Y, elapsed, used = _position_design(t, X, U, runs, x_ref)
    S = len(runs)
    p = S + n + m + 1
    iA, iB, ic = slice(S, S + n), slice(S + n, S + n + m), S + n + m
    ridge = np.zeros((n, p))
    ridge[:, iA] = np.sqrt(prior_weight_A * float(np.sum(elapsed**2))) * np.eye(n)
    use_prior = prior is not None and prior_radii is not None
    if use_prior:
        eps_B0, eps_c0 = (max(float(r), 1e-12) for r in prior_radii)
        s_B = eps_B0 / confidence
        s_c = eps_c0 / confidence

    # Data-only fit (data and ridge rows), shared by the outputs; column-scaled for conditioning.
    M = np.vstack([Phi, ridge])
    col = np.linalg.norm(M, axis=0)
    col[col == 0] = 1.0
    Ms = M / col
    sv = np.linalg.svd(Ms, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv.size == p and sv[-1] > 0 else float("inf")
    rhs = np.vstack([Y, (ridge[:, iA] @ A0.T)])
    theta_d = (np.linalg.lstsq(Ms, rhs, rcond=None)[0] / col[:, None]).T          # (n, p)
    identifiable = cond <= max_condition
    G0 = np.linalg.pinv(Ms.T @ Ms) / np.outer(col, col)                          # (M^T M)^-1
    r0 = Y - Phi @ theta_d.T
    dof = Phi.shape[0] - float(np.sum(G0 * (Phi.T @ Phi)))                         # N - tr(hat)
    if noise_std is not None:
        sig = np.full(n, float(noise_std))
    elif dof >= MIN_NOISE_DOF:
        sig = np.sqrt(np.sum(r0 * r0, axis=0) / dof)
    else:
        sig = np.full(n, np.nan)
    # Posterior per output: data and ridge rows plus, with a prior, Gaussian rows on B and c weighted by
    # sigma_i / s (normal equations; p is small). Its covariance is sigma_i^2 (M^T M + D_i)^-1.
    NtN, NtY = M.T @ M, M.T @ rhs
    theta = theta_d.copy()
    covs = []
    for i in range(n):
        w_sigma = sig[i] if np.isfinite(sig[i]) else noise_std_hint
        D = np.zeros(p)
        t0 = np.zeros(p)
        if use_prior and w_sigma is not None and np.isfinite(w_sigma) and w_sigma > 0:
            D[iB] = (w_sigma / s_B) ** 2
            D[ic] = (w_sigma / s_c) ** 2
            t0[iB], t0[ic] = prior.B[i], prior.c[i]
        H = NtN + np.diag(D)
        sc = np.sqrt(np.diag(H))
        sc[sc == 0] = 1.0
        Hs = H / np.outer(sc, sc)
        if np.any(D > 0):
            theta[i] = np.linalg.lstsq(Hs, (NtY[:, i] + D * t0) / sc, rcond=None)[0] / sc
        covs.append(sig[i] ** 2 * np.linalg.pinv(Hs) / np.outer(sc, sc))
    r = Y - Phi @ theta.T
    rss = np.sum(r * r, axis=0)
    model = AffineModel(theta[:, iA], theta[:, iB], theta[:, ic], x_ref)
    u_ref = used.mean(axis=0)
    g = np.zeros(p)
    g[ic] = 1.0
    g[iB] = u_ref
    if (identifiable or use_prior) and np.all(np.isfinite(sig)):
        # Per velocity row i: std of e_i^T (dB du + dc0) <= sqrt(lmax(Cov_i[B, B])) ||du|| + sqrt(g^T Cov_i g).
        eps_B = confidence * max(float(np.sqrt(max(np.linalg.eigvalsh(C[iB, iB])[-1], 0.0))) for C in covs)
        eps_c = confidence * max(float(np.sqrt(max(g @ C @ g, 0.0))) for C in covs)
    else:   # too few samples to estimate the noise, or B and c not identifiable without a prior
        eps_B = eps_c = np.inf
    noise = float(np.sqrt(np.mean(sig**2)))
    error = IdentificationError(float(eps_B), float(eps_c), u_ref, noise, confidence)
    bound = error.velocity_bound(reference_input_deviation)
    reasons = _data_problems(K, min_samples, cond, max_condition)
    if not bound <= max_velocity_error:
        reasons.append(f"velocity error bound {bound:.3g} m/s > {max_velocity_error:.3g} m/s")
    rms_out = np.sqrt(rss / Phi.shape[0])
    rms = float(np.sqrt(np.sum(rss) / Phi.shape[0]))
    return IdentificationResult(model, rms, cond, K, not reasons, "; ".join(reasons), rms_out, "positions", error,
                                u_ref)


# ---------------------------------------------------------------------------------------- inputs
def _reflect_into(base: np.ndarray, delta: np.ndarray, box: Box) -> np.ndarray:
    """``base + delta``; a component that leaves the box is mirrored (``base - delta``), then clipped."""
    u = base + delta
    out = (u > box.hi) | (u < box.lo)
    u = np.where(out, base - delta, u)
    return np.clip(u, box.lo, box.hi)


def excitation_offsets(m: int, k: int, amplitude: float) -> np.ndarray:
    """``(k, m)`` deterministic offsets: ``+a e_1, -a e_1, ..., +a e_m, -a e_m``, then the 2^m sign corners
    ``a * (±1, ..., ±1)`` in vertex bit order (bit set = minus), repeated cyclically."""
    cycle = []
    for j in range(m):
        for s in (1.0, -1.0):
            e = np.zeros(m)
            e[j] = s * amplitude
            cycle.append(e)
    for j in range(2**m):
        cycle.append(amplitude * np.array([-1.0 if (j >> d) & 1 else 1.0 for d in range(m)]))
    cyc = np.array(cycle)
    return cyc[np.arange(k) % len(cyc)] if k > 0 else np.zeros((0, m))


@dataclass(frozen=True)
class ExcitationPlan:
    """Deterministic excitation around ``base_u`` inside ``input_box`` (see :func:`excitation_offsets`).

    An offset that would leave the box is mirrored to the other side of ``base_u`` (so a base input
    on a bound still excites), then the result is clipped to the box.
    """

    base_u: np.ndarray
    input_box: Box
    amplitude: float

    def input(self, i: int, base_u=None) -> np.ndarray:
        """The ``i``-th excitation input ``(m,)``, optionally around another base input."""
        base = np.asarray(self.base_u if base_u is None else base_u, dtype=float)
        delta = excitation_offsets(self.input_box.n, i + 1, self.amplitude)[-1]
        return _reflect_into(base, delta, self.input_box)

    def inputs(self, k: int) -> np.ndarray:
        """The first ``k`` inputs ``(k, m)``."""
        base = np.asarray(self.base_u, dtype=float)
        offsets = excitation_offsets(base.size, k, self.amplitude)
        return np.array([_reflect_into(base, d, self.input_box) for d in offsets]).reshape(k, base.size)


def excitation_inputs(base_u, input_box: Box, k: int, amplitude: float) -> np.ndarray:
    """``(k, m)`` deterministic excitation inputs around ``base_u`` within ``input_box``."""
    base_u = np.asarray(base_u, dtype=float).reshape(-1)
    if base_u.shape != (input_box.n,):
        raise ShapeError(f"excitation_inputs: base_u must have shape ({input_box.n},), got {base_u.shape}")
    return ExcitationPlan(base_u, input_box, float(amplitude)).inputs(int(k))


def drift_cancelling_input(
    model: AffineModel, x, input_box: Box, target_velocity=None, anchor=None, anchor_weight: float = ANCHOR_WEIGHT
) -> np.ndarray:
    """Input in ``input_box`` whose predicted ``xdot`` at ``x`` is closest to ``target_velocity`` (default 0).

    Bounded least squares ``min ||B u + A (x - x_ref) + c - v||^2`` (scipy ``lsq_linear``); a tiny
    Tikhonov term ``anchor_weight ||u - anchor||^2`` (anchor defaults to the box centre) makes the
    answer unique when ``B`` is rank deficient.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    if x.shape != (model.n,):
        raise ShapeError(f"drift_cancelling_input: x must have shape ({model.n},), got {x.shape}")
    if input_box.n != model.m:
        raise ShapeError(f"drift_cancelling_input: input_box has dimension {input_box.n}, model has m={model.m}")
    v = np.zeros(model.n) if target_velocity is None else np.asarray(target_velocity, dtype=float).reshape(-1)
    a = input_box.center if anchor is None else np.asarray(anchor, dtype=float).reshape(-1)
    s = np.sqrt(anchor_weight)
    M = np.vstack([model.B, s * np.eye(model.m)])
    rhs = np.concatenate([v - model.drift(x), s * a])
    res = lsq_linear(M, rhs, bounds=(input_box.lo, input_box.hi), method="bvls")
    return np.clip(res.x, input_box.lo, input_box.hi)


# ---------------------------------------------------------------------------------------- online
class OnlineIdentifier:
    """Gathers samples in one tile, proposes excitation inputs, and says when the fit is usable.

    Use per control step ``k`` (period ``dt``): ``u = ident.next_input(x_k)``; apply ``u``; then
    ``ident.add(t_k, x_k, u)`` (``x_k = None`` when no pose was measured). The node creates a new
    identifier per tile; all samples fed are used.

    Input policy (why: the case-study drift of ~4.5 m/s crosses half a 1 m tile in ~0.1 s):

    * A *control model* is refit every step from all samples, with ``A`` pulled to the prior's (or
      zero), ``B`` weakly pulled to the prior's (or zero) and, with a prior, ``c`` weakly pulled to
      the prior's drift at the tile centre. Without a prior, after one sample it predicts the drift
      at the probed input, after ``m + 1`` affinely independent inputs it is a full crude ``(B, c)``.
    * Every step's base input makes the control model's predicted velocity equal to a centring
      velocity ``centering_gain * (x_ref - x)`` (speed capped at ``max_centering_speed``), by bounded
      least squares (:func:`drift_cancelling_input`); unexplored input directions stay at the
      previous base input.
    * Step 0 applies the base input (the box centre without a prior) to observe the drift; steps
      ``1..m`` add a probe ``probe_amplitude * e_j`` (one new input axis each, so ``(B, c)`` becomes
      identifiable after ``m + 1`` samples while the known directions already cancel drift); later
      steps add the small cyclic excitation of :func:`excitation_offsets` (``excitation_amplitude``).

    Readiness: :func:`identify_affine` on all samples is ``ok`` with at least ``min_samples``
    (default ``2 (m + 1)``: the ``m + 1`` probe samples plus as many at the centring input), condition
    number ``<= max_condition`` and residual ``<= max_residual``.

    Noise (``noise_model="auto"``, docs/ARCHITECTURE.md §4.3): when the finite-difference fit has
    ``min_samples`` samples and a good condition number but a residual above ``max_residual``, the
    poses are noisy (a residual of 0.05 m/s is a position noise of about 1 mm at 20 Hz) and the
    identifier switches, for good, to the *position fit* (:func:`identify_affine_positions`, with the
    prior's radii ``prior_radii``): it gives the control model, its excitation becomes slow
    excursions of the centring target (``excursion`` m, held ``excursion_steps`` steps each) and
    readiness is its bound ``eps_c + eps_B * reference_input_deviation <= max_velocity_error`` with at
    least ``noisy_min_samples`` pose pairs; after ``max_noisy_steps`` steps the fit is accepted with
    whatever bound it has. ``noisy=True`` starts in that mode (noise already seen in another tile), with
    ``noise_std_hint`` (m) weighting the prior until the tile's own data estimate the noise.
    Without noise the finite-difference rule is ready first and nothing changes.

    Limit without a prior: ``(B, c)`` needs ``m + 1`` samples with affinely independent inputs, so
    during the first ``m + 1`` steps the effect of some input direction is still unknown, and its
    sign cannot be known (``B`` and ``B`` with that column negated explain the same data): no choice
    of probes is guaranteed to push against the drift. In the case study (|f| ~ 4.5 m/s per axis,
    ``dt = 0.05`` s) the last-probed axis drifts for about three steps, ~0.7 m, so from the centre
    of a 1 m tile the robot is outside the tile when the fit is ready, and from a boundary tile it
    can leave the workspace. With a neighbour's model as prior the drift is cancelled from step 0.
    The identification core therefore hands such a fit on as the prior of the tile the robot is in
    (:meth:`poses`, :meth:`stayed_in_tile`, :meth:`records_inside`; docs/ARCHITECTURE.md §4.3).
    """

    def __init__(
        self,
        tile: Box,
        input_box: Box,
        dt: float,
        prior: AffineModel | None = None,
        *,
        x_ref=None,
        prior_weight_A: float = DEFAULT_PRIOR_WEIGHT_A,
        min_samples: int | None = None,
        max_condition: float = DEFAULT_MAX_CONDITION,
        max_residual: float = DEFAULT_MAX_RESIDUAL,
        probe_amplitude: float = DEFAULT_PROBE_AMPLITUDE,
        excitation_amplitude: float = DEFAULT_EXCITATION_AMPLITUDE,
        centering_gain: float = DEFAULT_CENTERING_GAIN,
        max_centering_speed: float = DEFAULT_MAX_CENTERING_SPEED,
        control_prior_weight: float = DEFAULT_CONTROL_PRIOR_WEIGHT,
        dt_rel_tol: float = DEFAULT_DT_RTOL,
        noise_model: str = "auto",
        noisy: bool = False,
        noise_std_hint: float | None = None,
        prior_radii: tuple[float, float] | None = None,
        max_velocity_error: float = DEFAULT_MAX_VELOCITY_ERROR,
        reference_input_deviation: float = DEFAULT_REFERENCE_INPUT_DEVIATION,
        confidence: float = DEFAULT_ERROR_CONFIDENCE,
        noisy_min_samples: int = DEFAULT_NOISY_MIN_SAMPLES,
        max_noisy_steps: int = DEFAULT_MAX_NOISY_STEPS,
        excursion: float = DEFAULT_EXCURSION,
        excursion_steps: int = DEFAULT_EXCURSION_STEPS,
        hold_margin: float | None = None,
        max_hold_s: float = DEFAULT_MAX_HOLD_S,
    ):
        if not dt > 0:
            raise ValueError(f"OnlineIdentifier: dt must be > 0, got {dt}")
        if noise_model not in NOISE_MODELS:
            raise ValueError(f"OnlineIdentifier: noise_model must be one of {NOISE_MODELS}, got {noise_model!r}")
        self.tile = tile
        self.input_box = input_box
        self.dt = float(dt)
        self.n, self.m = tile.n, input_box.n
        if prior is not None and (prior.n != self.n or prior.m != self.m):
            raise ShapeError(f"OnlineIdentifier: prior has (n, m) = ({prior.n}, {prior.m}), "
                             f"expected ({self.n}, {self.m})")
        self.x_ref = tile.center if x_ref is None else np.asarray(x_ref, dtype=float).reshape(-1)
        self.prior = prior.recentered(self.x_ref) if prior is not None else None
        self.prior_weight_A = prior_weight_A
        self.min_samples = 2 * (self.m + 1) if min_samples is None else int(min_samples)
        if self.prior is None:
            # prior-less (the bootstrap): the ridge toward A = 0 is light, so A is nearly free and a row has
            # n + m + 1 parameters; the residual test that tells noise from a good fit needs a degree of
            # freedom beyond them (identify_affine's default count without the ridge; docs/ARCHITECTURE.md §4.3)
            self.min_samples = max(self.min_samples, self.n + self.m + 2)
        self.max_condition = max_condition
        self.max_residual = max_residual
        self.probe_amplitude = probe_amplitude
        self.excitation_amplitude = excitation_amplitude
        self.centering_gain = centering_gain
        self.max_centering_speed = max_centering_speed
        self.control_prior_weight = control_prior_weight
        self.dt_rel_tol = dt_rel_tol
        self.noise_model = noise_model
        self.noisy = bool(noisy) and noise_model == "auto"
        self.prior_radii = prior_radii
        self.noise_std_hint = noise_std_hint
        self.max_velocity_error = float(max_velocity_error)
        self.reference_input_deviation = float(reference_input_deviation)
        self.confidence = float(confidence)
        self.noisy_min_samples = int(noisy_min_samples)
        self.max_noisy_steps = int(max_noisy_steps)
        self.excursion = float(excursion)
        self.excursion_steps = max(1, int(excursion_steps))
        #: see DEFAULT_MAX_HOLD_S; None: offsets are never postponed
        self.hold_margin = None if hold_margin is None else float(hold_margin)
        self.max_hold_steps = int(np.ceil(float(max_hold_s) / self.dt - 1e-9))
        #: steps whose excitation offset was postponed (:meth:`next_input`); the sequence index leaves them out
        self.postponed_steps = 0
        self._noisy_since = 0          # step at which the position fit took over
        self._fit_cache: tuple | None = None
        self._t: list[float] = []
        self._x: list[np.ndarray] = []
        self._u: list[np.ndarray] = []
        self._base = self.input_box.center.copy()
        self._result: IdentificationResult | None = None
        self._result_len = -1

    # ------------------------------------------------------------------ data
    def add(self, t: float, x, u) -> None:
        """Record the pose measured at ``t`` (``None`` if missing) and the input applied from ``t`` on."""
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.m,):
            raise ShapeError(f"OnlineIdentifier.add: u must have shape ({self.m},), got {u.shape}")
        if x is None:
            xv = np.full(self.n, np.nan)
        else:
            xv = np.asarray(x, dtype=float).reshape(-1)
            if xv.shape != (self.n,):
                raise ShapeError(f"OnlineIdentifier.add: x must have shape ({self.n},), got {xv.shape}")
        if self._t and not t > self._t[-1]:
            raise ValueError(f"OnlineIdentifier.add: time {t} does not increase (last {self._t[-1]})")
        self._t.append(float(t))
        self._x.append(xv)
        self._u.append(u)

    @property
    def n_steps(self) -> int:
        """Number of control steps fed so far."""
        return len(self._t)

    def records_inside(self, box: Box) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The longest trailing run of ``(t, x, u)`` records fed so far whose poses are all measured and in
        ``box``: samples another identifier of that tile can start from (docs/ARCHITECTURE.md §4.3)."""
        out: list[tuple[float, np.ndarray, np.ndarray]] = []
        for t, x, u in zip(reversed(self._t), reversed(self._x), reversed(self._u)):
            if not (np.all(np.isfinite(x)) and box.contains(x)):
                break
            out.append((t, x.copy(), u.copy()))
        return out[::-1]

    def poses(self) -> np.ndarray:
        """``(K, n)`` the measured poses fed so far (missing ones left out)."""
        X = np.array(self._x, dtype=float).reshape(-1, self.n)
        return X[np.all(np.isfinite(X), axis=1)]

    def moved_m(self) -> float:
        """How far the robot got from the first pose while this identifier ran (largest distance, m)."""
        X = self.poses()
        return float(np.max(np.linalg.norm(X - X[0], axis=1))) if X.shape[0] else 0.0

    def stayed_in_tile(self) -> bool:
        """Every pose fed so far lies in the tile (closed box): the fit describes the tile's own samples."""
        X = self.poses()
        return bool(np.all((X >= self.tile.lo) & (X <= self.tile.hi)))

    def control_ready(self, pending: tuple[float, np.ndarray] | None = None) -> bool:
        """The control model's ``(B, c)`` is determined by the data: at least ``m + 1`` samples (``pending``
        completes the last) with affinely independent inputs, i.e. the drift can be cancelled in every
        direction (the bootstrap of a prior-less identification is over, docs/ARCHITECTURE.md §4.3)."""
        _, U, _ = self.samples(pending)
        if U.shape[0] < self.m + 1:
            return False
        return int(np.linalg.matrix_rank(np.hstack([U, np.ones((U.shape[0], 1))]))) == self.m + 1

    def control_model(self, x=None, t: float | None = None) -> AffineModel | None:
        """The model the inputs are computed with (the refit of every step; ``x`` measured at ``t`` completes
        the last sample): a prior for the next identification once :meth:`control_ready`."""
        pending = None
        if x is not None and self._t:
            pending = (self._t[-1] + self.dt if t is None else float(t), np.asarray(x, dtype=float).reshape(-1))
        return self._control_model(pending)

    def samples(self, pending: tuple[float, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current ``(X, U, Xdot)`` (see :func:`finite_difference_samples`).

        ``pending = (t, x)`` is a pose measured after the last :meth:`add` (no input recorded yet);
        it completes the last sample.
        """
        t, x, u = list(self._t), list(self._x), list(self._u)
        if pending is not None and t:
            t.append(pending[0])
            x.append(pending[1])
            u.append(np.full(self.m, np.nan))
        if len(t) < 2:
            return np.zeros((0, self.n)), np.zeros((0, self.m)), np.zeros((0, self.n))
        return finite_difference_samples(np.array(t), np.array(x), np.array(u), dt=self.dt, rel_tol=self.dt_rel_tol)

    # ------------------------------------------------------------------ fit
    def result(self) -> IdentificationResult:
        """The identification fit on every sample so far (cached until new data arrive).

        The finite-difference fit until noise is detected (class docstring), then the position fit.
        """
        if self._result is None or self._result_len != len(self._t):
            res = None
            if not self.noisy:
                X, U, Xdot = self.samples()
                res = identify_affine(
                    X, U, Xdot, self.x_ref, self.prior, self.prior_weight_A,
                    min_samples=self.min_samples, max_condition=self.max_condition, max_residual=self.max_residual,
                )
                if (self.noise_model == "auto" and not res.ok and res.n_samples >= self.min_samples
                        and res.condition_number <= self.max_condition and not res.residual_rms <= self.max_residual):
                    self.noisy = True
                    self._noisy_since = len(self._t)
            if self.noisy:
                res = self._position_fit()
                if (not res.ok and len(self._t) - self._noisy_since >= self.max_noisy_steps
                        and res.n_samples >= self.noisy_min_samples and np.isfinite(res.error.eps_c)):
                    # Step limit: accept the fit with the bound it has (the certificates include it).
                    res = replace(res, ok=True, reason="")
            self._result = res
            self._result_len = len(self._t)
        return self._result

    def _arrays(self, pending=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t, x, u = list(self._t), list(self._x), list(self._u)
        if pending is not None and t:
            t.append(pending[0])
            x.append(pending[1])
            u.append(np.full(self.m, np.nan))
        return (np.array(t, dtype=float), np.array(x, dtype=float).reshape(-1, self.n),
                np.array(u, dtype=float).reshape(-1, self.m))

    def _position_fit(self, pending=None) -> IdentificationResult:
        """:func:`identify_affine_positions` on the poses so far (plus ``pending``), cached by the poses used:
        the last input never enters the design, so the control model's fit with the pending pose is the
        next step's result."""
        t, x, u = self._arrays(pending)
        key = (t.size, t[-1] if t.size else None, x[-1].tobytes() if t.size else b"")
        if self._fit_cache is not None and self._fit_cache[0] == key:
            return self._fit_cache[1]
        res = identify_affine_positions(
            t, x, u, self.x_ref, self.prior, self.prior_radii if self.prior is not None else None,
            self.prior_weight_A, dt=self.dt, rel_tol=self.dt_rel_tol, confidence=self.confidence,
            noise_std_hint=self.noise_std_hint, min_samples=self.noisy_min_samples,
            max_condition=POSITION_FIT_MAX_CONDITION, max_velocity_error=self.max_velocity_error,
            reference_input_deviation=self.reference_input_deviation)
        self._fit_cache = (key, res)
        return res

    def ready(self) -> bool:
        """True when the fit has enough samples, a small condition number and a small residual."""
        return self.result().ok

    def _control_model(self, pending=None) -> AffineModel | None:
        if self.noisy:
            res = self._position_fit(pending)
            if res.n_samples == 0:
                return self.prior
            if self.prior is not None and self.noise_std_hint is None and not np.isfinite(res.error.noise_std):
                return self.prior     # too few samples to weigh the prior against: keep the neighbour's model
            return res.model
        X, U, Xdot = self.samples(pending)
        if X.shape[0] == 0:
            return self.prior
        w = self.control_prior_weight
        A0 = self.prior.A if self.prior is not None else np.zeros((self.n, self.n))
        if self.prior is not None:
            A, B, c, _ = _ridge_solve(X, U, Xdot, self.x_ref, self.prior_weight_A, A0,
                                      w, self.prior.B, w, self.prior.c)
        else:
            A, B, c, _ = _ridge_solve(X, U, Xdot, self.x_ref, self.prior_weight_A, A0, w, None)
        return AffineModel(A, B, c, self.x_ref)

    # ------------------------------------------------------------------ inputs
    def centering_velocity(self, x) -> np.ndarray:
        """Desired velocity ``(n,)`` toward the tile centre, speed capped at ``max_centering_speed``."""
        v = self.centering_gain * (self.x_ref - np.asarray(x, dtype=float))
        s = float(np.linalg.norm(v))
        if s > self.max_centering_speed:
            v *= self.max_centering_speed / s
        return v

    def base_input(self, x, t: float | None = None) -> np.ndarray:
        """Drift-cancelling (centring) input ``(m,)`` at pose ``x`` (measured at ``t``) under the control model."""
        return self._base_and_model(x, t)[0]

    def _base_and_model(self, x, t: float | None = None) -> tuple[np.ndarray, AffineModel | None]:
        """:meth:`base_input` and the control model it was computed with (None: none yet)."""
        if x is None:
            return self._base.copy(), None
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self.n,):
            raise ShapeError(f"OnlineIdentifier: x must have shape ({self.n},), got {x.shape}")
        pending = None
        if self._t:
            pending = (self._t[-1] + self.dt if t is None else float(t), x)
        model = self._control_model(pending)
        if model is None:
            return self._base.copy(), None
        return drift_cancelling_input(model, x, self.input_box, self.centering_velocity(x), anchor=self._base), model

    def excitation_scale(self, model: AffineModel | None, delta: np.ndarray) -> float:
        """Factor (<= 1) on an excitation offset ``delta`` so that under ``model`` it moves the robot by at most
        :data:`EXCITATION_STEP_FRACTION` of the tile's smallest half side per step (``dt ||B delta||_inf``):
        the samples stay in the tile whatever its size and the control period. 1 without a model; a
        prior-less model knows nothing of a column not yet probed (ridged to zero), so the bootstrap's
        probes, which are what learns those columns, are not scaled."""
        if model is None:
            return 1.0
        step = self.dt * float(np.max(np.abs(model.B @ delta)))
        cap = EXCITATION_STEP_FRACTION * 0.5 * float(np.min(self.tile.size))
        return 1.0 if step <= cap else cap / step

    def next_input(self, x, t: float | None = None) -> np.ndarray:
        """Input ``(m,)`` for the coming step, given the pose ``x`` just measured at ``t`` (or None).

        Call before :meth:`add` for the same step; ``t`` defaults to one period after the last
        :meth:`add`. The pose completes the previous step's sample for the control model. The probes and
        the cyclic excitation are scaled down where they would move the robot by more than a small part
        of the tile per step (:meth:`excitation_scale`), and, with ``hold_margin``, postponed (the centring
        input played, the sequence not advanced) where they would carry it out of the tile while the
        centring input gains ground (:meth:`_postpone`).
        """
        if self.noisy and x is not None and (self.prior is not None or len(self._t) > self.m):
            return self._excursion_input(x, t)
        self._base, model = self._base_and_model(x, t)
        k = len(self._t) - self.postponed_steps
        if k == 0:
            delta = np.zeros(self.m)
        elif k <= self.m:
            delta = np.zeros(self.m)
            delta[k - 1] = self.probe_amplitude
        else:
            delta = excitation_offsets(self.m, k - self.m, self.excitation_amplitude)[-1]
        u = _reflect_into(self._base, self.excitation_scale(model, delta) * delta, self.input_box)
        if k > 0 and self._postpone(model, x, u):
            self.postponed_steps += 1
            return self._base.copy()
        return u

    def depth(self, x) -> float:
        """How far ``x`` lies inside the tile (m): the distance to its nearest facet, negative outside."""
        x = np.asarray(x, dtype=float).reshape(-1)
        return float(min(np.min(x - self.tile.lo), np.min(self.tile.hi - x)))

    def _postpone(self, model: AffineModel | None, x, u: np.ndarray) -> bool:
        """Hold the excitation ``u`` back this step (see :data:`DEFAULT_MAX_HOLD_S`): an identification with a
        prior and ``hold_margin``, the offset's predicted next state less than ``hold_margin`` inside the
        tile, the centring input's predicted next state deeper than both it and the present pose (waiting
        gains ground), and the identifier's postponement budget not spent."""
        if (self.hold_margin is None or self.prior is None or model is None or x is None
                or self.postponed_steps >= self.max_hold_steps):
            return False
        x = np.asarray(x, dtype=float).reshape(-1)
        excited = self.depth(x + self.dt * model.velocity(x, u))
        if excited >= self.hold_margin:
            return False
        held = self.depth(x + self.dt * model.velocity(x, self._base))
        return held > excited and held > self.depth(x)

    def excursion_target(self, k: int | None = None) -> np.ndarray:
        """Centring target of the noise-aware excitation at step ``k`` (default: the coming step)."""
        k = len(self._t) if k is None else int(k)
        phase = ((k - self._noisy_since) // self.excursion_steps) % (2 * self.n)
        d = np.zeros(self.n)
        d[phase % self.n] = 1.0 if phase < self.n else -1.0
        return self.x_ref + self.excursion * d

    def _excursion_input(self, x, t) -> np.ndarray:
        """Noise-aware input: the centring law toward :meth:`excursion_target` under the position fit."""
        x = np.asarray(x, dtype=float).reshape(-1)
        pending = (self._t[-1] + self.dt if t is None else float(t), x) if self._t else None
        model = self._control_model(pending)
        if model is None:
            return self._base.copy()
        v = self.centering_gain * (self.excursion_target() - x)
        s = float(np.linalg.norm(v))
        if s > self.max_centering_speed:
            v *= self.max_centering_speed / s
        self._base = drift_cancelling_input(model, x, self.input_box, v, anchor=self._base)
        return self._base.copy()
