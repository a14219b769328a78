"""Nominal model and vertex inputs of a blind tile by certified-volume maximisation (paper §IV-A).

For a blind tile (a :class:`~blind_planner.geometry.boxes.Box`), an intended exit facet ``e`` and the
model set Theta (a :class:`~blind_planner.models.affine.ModelSet`, product of Frobenius balls about
``(A*, B*, c*)``), choose shifts ``C_A, C_B, C_c``, shrink factors ``rho = (rho_A, rho_B, rho_c)``
and vertex inputs ``u_j`` so that every model of

    Theta_reach = {||A - (A*+C_A)|| <= rho_A eps_A, ||B - (B*+C_B)|| <= rho_B eps_B,
                   ||c - (c*+C_c)|| <= rho_c eps_c}                    (paper eq. thetaReach)

satisfies the facet-reachability vertex conditions (paper eqs. reachOriginal1-4), with the volume
``sum_k d_k log rho_k`` maximal (paper eq. bigOptimization) and ``Theta_reach ⊂ Theta`` (paper eq.
constraintsRadius). For every vertex ``j`` with ``w_j = v_j - x_ref`` and nominal velocity
``vel_j = (A*+C_A) w_j + (B*+C_B) u_j + (c*+C_c)``, ``rad_j = rho_A eps_A ||w_j|| + rho_B eps_B ||u_j||
+ rho_c eps_c``:

    side rows  i in W_j \\ {e}:  n_i^T vel_j + ||n_i|| rad_j <= -side_margin
    exit row:                    n_e^T vel_j - ||n_e|| rad_j >=  exit_margin

Departures from the paper's text (docs/ARCHITECTURE.md §9.1, §9.5):

* The exit row uses ``||n_e||`` and ``c*`` (the paper prints ``||n_i||`` and ``c_0``).
* Centred form: models are ``xdot = A (x - x_ref) + B u + c`` (models.py), so the conditions use
  ``v_j - x_ref`` where the paper writes ``v_j``, and the worst case of ``(A - Â) w_j`` is
  ``eps ||w_j||`` with ``w_j`` the offset from the tile centre (docs/ARCHITECTURE.md §9.2).
* The strict ``>`` becomes ``>= exit_margin``; side rows get ``side_margin`` (m/s).
* A phase-one LP (centre model, ``rho = 0``) detects infeasibility first; an infeasible action is
  marked inadmissible instead of letting the solver chase ``log rho -> -inf``.
* A component with ``eps = 0`` is a single point: its shift is 0, its ``rho`` is reported as 1 and
  it does not enter the objective.

Solvers: ``method="slsqp"`` (SciPy SLSQP on the full non-convex problem, as in the paper, from
several starts) and ``method="alternating"`` (exploits the structure, cvxpy/CLARABEL): the only
bilinear terms are ``C_B u_j`` and ``rho_B ||u_j||``, so

* step C — with ``u`` fixed, the problem in ``(C, rho)`` is a concave maximisation (sum of logs)
  with second-order-cone constraints;
* step U — with ``(C_B, rho_B)`` fixed, it is convex in ``(C_A, C_c, rho_A, rho_c, u)`` (not an LP:
  ``||u_j||`` enters); ``rho_B`` is searched over a few trial values;
* joint step — where the two blocks stall (they do: ``C_B`` and ``u`` must move together), one convex
  step on all variables with the bilinear terms linearised in a trust region, followed by step C
  for the proposed inputs.

Every accepted point is verified in numpy against the exact constraints, so the objective never
decreases and a returned solution is feasible for the caller's margins.

``method="alternating"`` solves these sub-problems on cvxpy Parameter problems compiled once per
shape for the whole process (:class:`_CompiledSolver`, :mod:`blind_planner.blind.compiled_conic`);
``method="alternating_reference"`` is the same method with a new cvxpy Problem per facet
(:class:`_AlternatingSolver`, the implementation before; kept for comparison). They return the same
admissibility and, wherever the reference converges, log-volumes within 1e-6; the vertex inputs of
the optimum are not unique (docs/ARCHITECTURE.md §4.7).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linprog, minimize

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box, facet_axis_side, incidence
from blind_planner.models.affine import AffineModel, ModelSet

#: Methods accepted by :func:`select_nominal_model`.
METHODS = ("alternating", "alternating_reference", "slsqp")

#: Internal tightening (m/s) of every row inside the solvers, so that solver tolerances never
#: make a returned solution violate the caller's margins.
_SOLVER_TIGHTEN = 1e-7
#: Tolerance (m/s) of the final numpy verification of a returned solution.
_VERIFY_TOL = 1e-9
#: Phase-one slack (m/s) above which rho > 0 is considered feasible.
_PHASE_ONE_TOL = 1e-9
#: Cap (m/s) on the phase-one slack variable, so that the LP stays bounded when no row binds.
_PHASE_ONE_SLACK_CAP = 1e3
#: An objective (sum d_k log rho_k) at least this close to 0 means the whole of Theta is certified.
_FULL_VOLUME_TOL = 1e-9

# Solver heuristics of the alternating method (they decide which local optimum is returned):
#: default rounds of step C / step U;
_ALTERNATING_MAX_ROUNDS = 20
#: joint trust-region steps get this many convex solves per round, in total over all rounds;
_JOINT_BUDGET_PER_ROUND = 4
#: the joint steps stop when the trust-region scale (1 at the start) falls below this;
_TRUST_MIN = 1e-3
#: trust-region half-widths at scale 1: inputs by this fraction of the input box's largest span,
#: C_B by this fraction of eps_B, rho_B by this absolute amount;
_TRUST_U_FRACTION, _TRUST_CB_FRACTION, _TRUST_RHO_B = 0.1, 0.25, 0.25
#: step U's trial values of rho_B: these fractions of the way up to the ball's cap, and one below.
_RHO_B_UP_FRACTIONS = (0.1, 0.4, 1.0)
_RHO_B_DOWN_FACTOR = 0.8

# SLSQP (the paper's method):
#: default iterations per start;
_SLSQP_MAX_ITER = 300
#: starts after the first: inputs perturbed by this standard deviation in units of the input span,
#: rho drawn uniformly from this range;
_SLSQP_START_SPREAD = 0.25
_SLSQP_RHO_START = (0.05, 0.5)
#: SLSQP's own stopping tolerance on the objective.
_SLSQP_FTOL = 1e-10


@dataclass(frozen=True)
class ReachRows:
    """The robust vertex conditions written uniformly as ``h_r^T vel_j + ||h_r|| rad_j <= -margin_r``.

    ``vertex`` ``(R,)`` vertex index of each row; ``h`` ``(R, n)`` (``n_i`` for side rows, ``-n_e``
    for the exit row); ``margin`` ``(R,)`` in m/s; ``is_exit`` ``(R,)``.
    """

    vertex: np.ndarray
    h: np.ndarray
    margin: np.ndarray
    is_exit: np.ndarray

    @property
    def h_norm(self) -> np.ndarray:
        return np.linalg.norm(self.h, axis=1)


def _check_facet(box: Box, exit_facet: int) -> int:
    k = int(exit_facet)
    if not 0 <= k < 2 * box.n:
        raise ValueError(f"exit_facet: must be in [0, {2 * box.n}) for a box in R^{box.n}, got {exit_facet}")
    return k


def reach_rows(box: Box, exit_facet: int, side_margin: float = 0.0, exit_margin: float = 0.0) -> ReachRows:
    """Rows of the vertex conditions (paper eqs. reachOriginal1-4) for exit facet ``exit_facet``.

    Vertex ``j`` gets one side row per facet in ``W_j \\ {e}`` and one exit row. For a vertex off the
    exit facet, the row of the opposite facet (normal ``-n_e``) duplicates the exit row with the
    side margin; both are kept, as in the paper.
    """
    k = _check_facet(box, exit_facet)
    inc = incidence(box.n)
    normals = box.normals
    vertex, h, margin, is_exit = [], [], [], []
    for j in range(2**box.n):
        for i in np.flatnonzero(inc[j]):
            if i == k:
                continue
            vertex.append(j)
            h.append(normals[i])
            margin.append(side_margin)
            is_exit.append(False)
        vertex.append(j)
        h.append(-normals[k])
        margin.append(exit_margin)
        is_exit.append(True)
    return ReachRows(np.array(vertex), np.array(h), np.array(margin, dtype=float), np.array(is_exit))


def vertex_velocities(box: Box, model: AffineModel, vertex_inputs) -> np.ndarray:
    """``(2^n, n)`` model velocities ``A (v_j - x_ref) + B u_j + c`` at the box vertices."""
    U = _check_inputs(box, model.m, vertex_inputs)
    return model.velocity(box.vertices, U)


def _check_inputs(box: Box, m: int, vertex_inputs) -> np.ndarray:
    U = np.asarray(vertex_inputs, dtype=float)
    if U.shape != (2**box.n, m):
        raise ShapeError(f"vertex_inputs: expected shape ({2**box.n}, {m}), got {U.shape}")
    return U


def certified_slack(
    box: Box,
    exit_facet: int,
    model: AffineModel,
    vertex_inputs,
    radii=(0.0, 0.0, 0.0),
    side_margin: float = 0.0,
    exit_margin: float = 0.0,
) -> np.ndarray:
    """``(R,)`` slack of every robust row (>= 0: satisfied) for the ball of ``radii`` about ``model``.

    ``radii = (r_A, r_B, r_c) = rho * eps``. The worst case of ``h^T vel`` over the ball is the
    nominal value plus ``||h|| (r_A ||w_j|| + r_B ||u_j|| + r_c)`` (Cauchy-Schwarz, Frobenius norms).
    Rows are those of :func:`reach_rows`.
    """
    rows = reach_rows(box, exit_facet, side_margin, exit_margin)
    U = _check_inputs(box, model.m, vertex_inputs)
    vel = model.velocity(box.vertices, U)
    w_norm = np.linalg.norm(box.vertices - model.x_ref, axis=1)
    u_norm = np.linalg.norm(U, axis=1)
    rA, rB, rc = (float(r) for r in radii)
    rad = rA * w_norm + rB * u_norm + rc
    j = rows.vertex
    lhs = np.einsum("ri,ri->r", rows.h, vel[j]) + rows.h_norm * rad[j]
    return -rows.margin - lhs


def phase_one(
    box: Box,
    exit_facet: int,
    center: AffineModel,
    input_box: Box,
    side_margin: float = 0.0,
    exit_margin: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Phase one (docs/ARCHITECTURE.md §9.5): max-slack vertex inputs for the centre model at ``rho = 0``.

    Per vertex, the LP ``max s  s.t.  h_r^T (A* w_j + B* u_j + c*) + s <= -margin_r,  u_j in U``
    (the vertices decouple; all are solved as one block LP with HiGHS). Returns ``u`` ``(2^n, m)``
    and the optimal slack ``s`` ``(2^n,)`` in m/s (capped at 1e3). The action can be certified with
    ``rho > 0`` from the centre model iff every ``s_j > 0``.
    """
    rows = reach_rows(box, exit_facet, side_margin, exit_margin)
    nv, m = 2**box.n, center.m
    if input_box.n != m:
        raise ShapeError(f"input_box: expected a box in R^{m} (model has m = {m}), got R^{input_box.n}")
    W = box.vertices - center.x_ref
    base = W @ center.A.T + center.c  # (nv, n) drift at the vertices
    nvar = nv * (m + 1)  # [u_0 .. u_{nv-1}, s_0 .. s_{nv-1}]
    R = rows.vertex.size
    A_ub = np.zeros((R, nvar))
    b_ub = np.empty(R)
    for r in range(R):
        j = rows.vertex[r]
        A_ub[r, j * m:(j + 1) * m] = rows.h[r] @ center.B
        A_ub[r, nv * m + j] = 1.0
        b_ub[r] = -rows.margin[r] - rows.h[r] @ base[j]
    cost = np.zeros(nvar)
    cost[nv * m:] = -1.0
    bounds = [(float(input_box.lo[i]), float(input_box.hi[i])) for _ in range(nv) for i in range(m)]
    bounds += [(None, _PHASE_ONE_SLACK_CAP)] * nv
    res = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
    if res.status != 0:  # cannot happen for a non-empty input box (s is free below); keep it explicit
        raise RuntimeError(f"phase_one: HiGHS failed: {res.message}")
    return res.x[:nv * m].reshape(nv, m), res.x[nv * m:]


@dataclass(frozen=True)
class NominalSolution:
    """Result of :func:`select_nominal_model`.

    ``model``: the nominal model ``(A*+C_A, B*+C_B, c*+C_c)`` about ``x_ref`` (None if inadmissible);
    ``vertex_inputs`` ``(2^n, m)`` (None if inadmissible); ``rho`` ``(3,)``;
    ``log_volume_ratio = log Vol(Theta_reach)/Vol(Theta) = sum_{eps_k > 0} d_k log rho_k``
    (``-inf`` if inadmissible); ``certified``: Theta_reach as a ModelSet (centre ``model``, radii
    ``rho * eps``); ``phase_one_slack``: min over vertices of the phase-one slack (m/s).
    """

    admissible: bool
    model: AffineModel | None
    vertex_inputs: np.ndarray | None
    rho: np.ndarray
    log_volume_ratio: float
    method: str
    solve_time_s: float
    message: str
    exit_facet: int = -1
    certified: ModelSet | None = None
    phase_one_slack: float = float("nan")
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-friendly dict (``-inf`` log volume is written as None)."""
        lv = self.log_volume_ratio
        return {
            "admissible": self.admissible,
            "model": None if self.model is None else self.model.to_dict(),
            "vertex_inputs": None if self.vertex_inputs is None else np.asarray(self.vertex_inputs).tolist(),
            "rho": np.asarray(self.rho).tolist(),
            "log_volume_ratio": None if not np.isfinite(lv) else float(lv),
            "method": self.method,
            "solve_time_s": float(self.solve_time_s),
            "message": self.message,
            "exit_facet": int(self.exit_facet),
            "certified": None if self.certified is None else self.certified.to_dict(),
            "phase_one_slack": float(self.phase_one_slack),
        }

    @classmethod
    def from_dict(cls, d: dict) -> NominalSolution:
        lv = d["log_volume_ratio"]
        return cls(
            admissible=bool(d["admissible"]),
            model=None if d["model"] is None else AffineModel.from_dict(d["model"]),
            vertex_inputs=None if d["vertex_inputs"] is None else np.array(d["vertex_inputs"], dtype=float),
            rho=np.array(d["rho"], dtype=float),
            log_volume_ratio=float("-inf") if lv is None else float(lv),
            method=d["method"],
            solve_time_s=float(d["solve_time_s"]),
            message=d["message"],
            exit_facet=int(d.get("exit_facet", -1)),
            certified=None if d.get("certified") is None else ModelSet.from_dict(d["certified"]),
            phase_one_slack=float(d.get("phase_one_slack", float("nan"))),
        )


class _Problem:
    """Precomputed data of one instance of paper eq. bigOptimization (centred form)."""

    def __init__(self, box: Box, exit_facet: int, theta: ModelSet, input_box: Box,
                 side_margin: float, exit_margin: float):
        c = theta.center
        self.box, self.theta, self.input_box = box, theta, input_box
        self.n, self.m, self.nv = c.n, c.m, 2**box.n
        if box.n != c.n:
            raise ShapeError(f"box: expected a box in R^{c.n} (Theta has n = {c.n}), got R^{box.n}")
        if input_box.n != c.m:
            raise ShapeError(f"input_box: expected a box in R^{c.m} (Theta has m = {c.m}), got R^{input_box.n}")
        self.exit_facet = exit_facet
        self.rows = reach_rows(box, exit_facet, side_margin, exit_margin)
        self.margin = self.rows.margin + _SOLVER_TIGHTEN
        self.W = box.vertices - c.x_ref  # (nv, n)
        self.w_norm = np.linalg.norm(self.W, axis=1)
        self.eps = np.array([theta.eps_A, theta.eps_B, theta.eps_c], dtype=float)
        if np.any(self.eps < 0) or not np.all(np.isfinite(self.eps)):
            raise ValueError(f"theta: radii must be finite and >= 0, got {self.eps}")
        self.dims = np.array([self.n * self.n, self.n * self.m, self.n], dtype=float)
        self.active = self.eps > 0
        j = self.rows.vertex
        self.J = j
        self.H = self.rows.h
        self.hn = self.rows.h_norm
        # Row coefficients of vec(C_A) (row-major) and of C_c.
        self.KA = np.einsum("rp,rq->rpq", self.H, self.W[j]).reshape(-1, self.n * self.n)
        self.base = self.W[j] @ c.A.T + c.c  # (R, n): A* w_j + c*
        self.u_lo, self.u_hi = input_box.lo, input_box.hi
        corners = np.maximum(np.abs(self.u_lo), np.abs(self.u_hi))
        self.u_norm_max = float(np.linalg.norm(corners))

    def objective(self, rho) -> float:
        rho = np.asarray(rho, dtype=float)
        act = self.active
        if np.any(rho[act] <= 0):
            return float("-inf")
        return float(np.sum(self.dims[act] * np.log(rho[act])))

    def row_lhs(self, CA, CB, Cc, rho, U) -> np.ndarray:
        """``(R,)`` left-hand sides with exact norms (compare with ``-margin``)."""
        c = self.theta.center
        Ahat, Bhat, chat = c.A + CA, c.B + CB, c.c + Cc
        vel = self.W @ Ahat.T + U @ Bhat.T + chat
        rad = rho[0] * self.eps[0] * self.w_norm + rho[1] * self.eps[1] * np.linalg.norm(U, axis=1) \
            + rho[2] * self.eps[2]
        j = self.J
        return np.einsum("ri,ri->r", self.H, vel[j]) + self.hn * rad[j]

    def violation(self, CA, CB, Cc, rho, U) -> float:
        """Largest violation (>= 0) of the caller's constraints by a candidate solution."""
        v = [np.max(self.row_lhs(CA, CB, Cc, rho, U) + self.rows.margin)]
        for C, k in ((CA, 0), (CB, 1), (Cc, 2)):
            v.append(np.linalg.norm(C) + rho[k] * self.eps[k] - self.eps[k])
        v.append(np.max(rho - 1.0))
        v.append(np.max(-rho))
        v.append(np.max(self.u_lo - U))
        v.append(np.max(U - self.u_hi))
        return float(max(0.0, *v))

    def repair(self, CA, CB, Cc, rho) -> np.ndarray:
        """Shrink ``rho`` onto ``||C_k|| + rho_k eps_k <= eps_k`` (absorbs solver tolerance; shrinking
        rho only adds slack to the vertex rows, so the repair is sound)."""
        rho = np.clip(np.asarray(rho, dtype=float), 0.0, 1.0)
        for k, C in enumerate((CA, CB, Cc)):
            if self.active[k]:
                rho[k] = min(rho[k], 1.0 - np.linalg.norm(C) / self.eps[k])
            else:
                rho[k] = 1.0
        return rho

    def start_rho(self, U) -> np.ndarray:
        """Largest common rho feasible with C = 0 for inputs ``U`` (a sound start), at least 0."""
        lhs0 = self.row_lhs(np.zeros((self.n, self.n)), np.zeros((self.n, self.m)), np.zeros(self.n),
                            np.zeros(3), U)
        slack = -self.margin - lhs0
        per_unit = self.row_lhs(np.zeros((self.n, self.n)), np.zeros((self.n, self.m)), np.zeros(self.n),
                                np.ones(3), U) - lhs0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(per_unit > 0, slack / per_unit, np.inf)
        t_star = float(min(1.0, np.min(t)))
        rho = np.full(3, max(0.0, t_star))
        rho[~self.active] = 1.0
        return rho


# --------------------------------------------------------------------------------------------------
# Method 2: alternating convex steps (cvxpy / CLARABEL)
# --------------------------------------------------------------------------------------------------


class _AlternatingSolver:
    """Convex sub-problems of the alternating method, each built once with cvxpy Parameters."""

    def __init__(self, p: _Problem):
        import cvxpy as cp

        self.cp, self.p = cp, p
        self.n_solves = 0
        n, m, nv = p.n, p.m, p.nv
        act = p.active
        R = p.J.size
        self._build_step_c(cp, p, n, m, nv, act, R)
        self._build_step_u(cp, p, n, m, nv, act, R)
        self.prob_j = None  # built on first use (only when the blocks stall)

    def _build_step_c(self, cp, p, n, m, nv, act, R):
        """Step C: inputs fixed; variables C_A, C_B, C_c, rho (concave objective, SOC constraints)."""
        self.u_const = cp.Parameter(R)  # h_r^T B* u_j
        self.KB = cp.Parameter((R, n * m))  # vec(h_r u_j^T)
        self.u_norm_r = cp.Parameter(R, nonneg=True)  # ||u_j|| of row r
        self.vars_c = {}
        lhs = np.einsum("ri,ri->r", p.H, p.base) + self.u_const
        cons, obj = [], 0
        rho = []
        for k, (size, coef) in enumerate(((n * n, p.KA), (n * m, None), (n, p.H))):
            if not act[k]:
                rho.append(1.0)
                continue
            x = cp.Variable(size)
            r = cp.Variable(nonneg=True)
            self.vars_c[k] = (x, r)
            lhs = lhs + ((coef @ x) if coef is not None else (self.KB @ x))
            cons += [cp.norm(x, 2) + r * p.eps[k] <= p.eps[k], r <= 1]
            obj = obj + p.dims[k] * cp.log(r)
            rho.append(r)
        rad = 0
        if act[0]:
            rad = rad + rho[0] * p.eps[0] * p.w_norm[p.J]
        if act[1]:
            rad = rad + p.eps[1] * cp.multiply(self.u_norm_r, rho[1])
        if act[2]:
            rad = rad + rho[2] * p.eps[2] * np.ones(R)
        cons.append(lhs + cp.multiply(p.hn, rad) <= -p.margin)
        self.prob_c = cp.Problem(cp.Maximize(obj), cons)

    def _build_step_u(self, cp, p, n, m, nv, act, R):
        """Step U: C_B, rho_B fixed; variables C_A, C_c, rho_A, rho_c and the inputs u (convex)."""
        self.G = cp.Parameter((R, m))  # h_r^T (B* + C_B)
        self.rB_eps = cp.Parameter(nonneg=True)  # rho_B eps_B
        self.Uvar = cp.Variable((nv, m))
        self.vars_u = {}
        Ur = self.Uvar[p.J, :]
        lhs = np.einsum("ri,ri->r", p.H, p.base) + cp.sum(cp.multiply(self.G, Ur), axis=1)
        cons = [self.Uvar >= np.broadcast_to(p.u_lo, (nv, m)), self.Uvar <= np.broadcast_to(p.u_hi, (nv, m))]
        obj = 0
        rad = self.rB_eps * cp.norm(Ur, 2, axis=1)
        for k, (size, coef) in ((0, (n * n, p.KA)), (2, (n, p.H))):
            if not act[k]:
                continue
            x = cp.Variable(size)
            r = cp.Variable(nonneg=True)
            self.vars_u[k] = (x, r)
            lhs = lhs + coef @ x
            cons += [cp.norm(x, 2) + r * p.eps[k] <= p.eps[k], r <= 1]
            obj = obj + p.dims[k] * cp.log(r)
            rad = rad + (r * p.eps[k] * p.w_norm[p.J] if k == 0 else r * p.eps[k] * np.ones(R))
        cons.append(lhs + cp.multiply(p.hn, rad) <= -p.margin)
        self.prob_u = cp.Problem(cp.Maximize(obj), cons)

    def _build_step_joint(self, cp, p, n, m, nv, act, R):
        """Joint step: all variables, bilinear terms linearised about the current point (``C_B^k u``,
        ``C_B u^k`` and ``rho_B ||u||`` -> ``rho_B^k ||u|| + (rho_B - rho_B^k) ||u^k||``) inside a
        trust region; the true constraints are re-verified before a step is accepted."""
        self.jG = cp.Parameter((R, m))  # h_r^T (B* + C_B^k)
        self.jKB = cp.Parameter((R, n * m))  # vec(h_r u_j^k^T)
        self.jconst = cp.Parameter(R)  # -h_r^T C_B^k u_j^k
        self.jUnorm = cp.Parameter(R, nonneg=True)  # ||u_j^k||
        self.jrB = cp.Parameter(nonneg=True)  # rho_B^k eps_B
        self.jU0 = cp.Parameter((nv, m))
        self.jb0 = cp.Parameter(n * m)
        self.jrho0 = cp.Parameter()
        self.jdu = cp.Parameter(nonneg=True)
        self.jdb = cp.Parameter(nonneg=True)
        self.jdr = cp.Parameter(nonneg=True)
        self.jU = cp.Variable((nv, m))
        Ur = self.jU[p.J, :]
        lhs = np.einsum("ri,ri->r", p.H, p.base) + cp.sum(cp.multiply(self.jG, Ur), axis=1) + self.jconst
        rad = self.jrB * cp.norm(Ur, 2, axis=1)
        cons = [self.jU >= np.broadcast_to(p.u_lo, (nv, m)), self.jU <= np.broadcast_to(p.u_hi, (nv, m)),
                cp.abs(self.jU - self.jU0) <= self.jdu]
        obj = 0
        self.vars_j = {}
        for k, (size, coef) in enumerate(((n * n, p.KA), (n * m, None), (n, p.H))):
            if not act[k]:
                continue
            x = cp.Variable(size)
            r = cp.Variable(nonneg=True)
            self.vars_j[k] = (x, r)
            cons += [cp.norm(x, 2) + r * p.eps[k] <= p.eps[k], r <= 1]
            obj = obj + p.dims[k] * cp.log(r)
            if k == 0:
                lhs = lhs + coef @ x
                rad = rad + r * p.eps[0] * p.w_norm[p.J]
            elif k == 1:
                lhs = lhs + self.jKB @ x
                rad = rad + p.eps[1] * cp.multiply(self.jUnorm, r - self.jrho0)
                cons += [cp.norm(x - self.jb0, 2) <= self.jdb, cp.abs(r - self.jrho0) <= self.jdr]
            else:
                lhs = lhs + coef @ x
                rad = rad + r * p.eps[2] * np.ones(R)
        cons.append(lhs + cp.multiply(p.hn, rad) <= -p.margin)
        self.prob_j = cp.Problem(cp.Maximize(obj), cons)

    def step_joint(self, CB, rho, U, du: float, db: float, dr: float):
        """Linearised joint step from ``(C_B, rho, U)``; returns ``(C_A, C_B, C_c, rho, U)`` or None."""
        p = self.p
        if self.prob_j is None:
            self._build_step_joint(self.cp, p, p.n, p.m, p.nv, p.active, p.J.size)
        j = p.J
        self.jG.value = p.H @ (p.theta.center.B + CB)
        self.jKB.value = np.einsum("rp,rq->rpq", p.H, U[j]).reshape(-1, p.n * p.m)
        self.jconst.value = -np.einsum("rm,rm->r", p.H @ CB, U[j])
        self.jUnorm.value = np.linalg.norm(U[j], axis=1)
        self.jrB.value = float(rho[1] * p.eps[1])
        self.jU0.value = U
        self.jb0.value = CB.ravel()
        self.jrho0.value = float(rho[1])
        self.jdu.value, self.jdb.value, self.jdr.value = du, db, dr
        if not self._solve(self.prob_j):
            return None
        CA, CB_new, Cc, rho_new = self._centres_and_radii(self.vars_j)
        U_new = np.clip(np.asarray(self.jU.value), p.u_lo, p.u_hi)
        return CA, CB_new, Cc, rho_new, U_new

    def _solve(self, prob) -> bool:
        cp = self.cp
        self.n_solves += 1
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                prob.solve(solver=cp.CLARABEL)
        except cp.error.SolverError:
            return False
        return prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)

    def step_c(self, U):
        """Best ``(C_A, C_B, C_c, rho)`` for fixed inputs ``U``, or None."""
        p = self.p
        j = p.J
        self.u_const.value = np.einsum("rm,rm->r", p.H @ p.theta.center.B, U[j])
        self.KB.value = np.einsum("rp,rq->rpq", p.H, U[j]).reshape(-1, p.n * p.m)
        self.u_norm_r.value = np.linalg.norm(U[j], axis=1)
        if not self._solve(self.prob_c):
            return None
        return self._centres_and_radii(self.vars_c)

    def _centres_and_radii(self, variables: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(C_A, C_B, C_c, rho)`` from a solved problem's ``{block: (centre, radius)}`` variables;
        blocks not optimised keep centre 0 and radius 1."""
        p = self.p
        out = [np.zeros((p.n, p.n)), np.zeros((p.n, p.m)), np.zeros(p.n)]
        rho = np.ones(3)
        shapes = [(p.n, p.n), (p.n, p.m), (p.n,)]
        for k, (x, r) in variables.items():
            out[k] = np.asarray(x.value).reshape(shapes[k])
            rho[k] = float(np.clip(r.value, 0.0, 1.0))
        return out[0], out[1], out[2], rho

    def step_u(self, CB, rho_B):
        """Best ``(C_A, C_c, rho, U)`` for fixed ``C_B`` and ``rho_B``, or None."""
        p = self.p
        self.G.value = p.H @ (p.theta.center.B + CB)
        self.rB_eps.value = float(rho_B * p.eps[1])
        if not self._solve(self.prob_u):
            return None
        CA, Cc = np.zeros((p.n, p.n)), np.zeros(p.n)
        rho = np.array([1.0, rho_B if p.active[1] else 1.0, 1.0])
        if 0 in self.vars_u:
            x, r = self.vars_u[0]
            CA, rho[0] = np.asarray(x.value).reshape(p.n, p.n), float(np.clip(r.value, 0, 1))
        if 2 in self.vars_u:
            x, r = self.vars_u[2]
            Cc, rho[2] = np.asarray(x.value).reshape(p.n), float(np.clip(r.value, 0, 1))
        U = np.clip(np.asarray(self.Uvar.value), p.u_lo, p.u_hi)
        return CA, Cc, rho, U


def _rho_b_candidates(rho_B: float, cap: float) -> list[float]:
    """Trial values of rho_B for the search inside step U: the current value, steps toward the
    ball's cap (more volume in B) and a few below it (trading B volume for A / c volume)."""
    up = [rho_B + (cap - rho_B) * f for f in _RHO_B_UP_FRACTIONS]
    down = [rho_B * _RHO_B_DOWN_FACTOR]
    return sorted({float(v) for v in up + down if 0.0 < v <= cap} | {float(rho_B)}, reverse=True)


def _solve_alternating(p: _Problem, U0: np.ndarray, max_iter: int, tol: float, solver=None):
    """Alternate step C (u fixed) and step U (C_B fixed, with a 1-D search over rho_B); when they
    stall, linearised joint steps. Every accepted point is verified, so the objective never decreases.
    ``solver``: the sub-problems (default :class:`_AlternatingSolver`, the reference).
    Returns ``(best, objective history per round, number of convex solves)``."""
    solver = _AlternatingSolver(p) if solver is None else solver
    best, history = None, []

    def _accept(CA, CB, Cc, rho, U):
        nonlocal best
        rho = p.repair(CA, CB, Cc, rho)
        if p.violation(CA, CB, Cc, rho, U) > _VERIFY_TOL:
            return False
        obj = p.objective(rho)
        if best is None or obj > best[0]:
            best = (obj, CA, CB, Cc, rho, U)
            return True
        return False

    U = U0
    trust = 1.0  # scale of the joint step's trust region
    budget = _JOINT_BUDGET_PER_ROUND * max_iter  # convex solves in joint steps, over all rounds
    for _ in range(max_iter):
        prev = best[0] if best is not None else float("-inf")
        res = solver.step_c(U)
        if res is not None:
            _accept(*res, U)
        if best is None:
            break
        history.append(best[0])
        if best[0] >= -tol:  # log rho <= 0: the whole of Theta is certified, nothing to gain
            break
        _, CA, CB, Cc, rho, U = best
        if p.active[1]:
            cap = 1.0 - np.linalg.norm(CB) / p.eps[1]
            trials = _rho_b_candidates(float(rho[1]), float(cap))
        else:
            trials = [1.0]
        for rho_B in trials:
            res_u = solver.step_u(CB, rho_B)
            if res_u is not None:
                CA_u, Cc_u, rho_u, U_u = res_u
                _accept(CA_u, CB, Cc_u, rho_u, U_u)
        if p.active[1] and best[0] <= prev + tol:
            # The blocks stall where C_B and u must move together: linearised joint steps in a trust
            # region (grown on success, halved on failure), every accepted point verified exactly.
            span = float(np.max(p.u_hi - p.u_lo))
            while trust > _TRUST_MIN and budget > 0:
                budget -= 1
                before = best[0]
                _, CA, CB, Cc, rho, U = best
                res_j = solver.step_joint(CB, rho, U, _TRUST_U_FRACTION * span * trust,
                                          _TRUST_CB_FRACTION * p.eps[1] * trust, _TRUST_RHO_B * trust)
                if res_j is not None:
                    # The linearisation error is second order: re-optimise (C, rho) exactly for the
                    # proposed inputs (step C) rather than reject a slightly infeasible step.
                    _accept(*res_j)
                    res_c = solver.step_c(res_j[4])
                    if res_c is not None:
                        _accept(*res_c, res_j[4])
                if best[0] > before + tol:
                    trust = min(1.0, 2.0 * trust)
                else:
                    trust *= 0.5
        U = best[5]
        if best[0] <= prev + tol:
            break
    return best, history, solver.n_solves


def _polish_exit_speed(p: _Problem, CA, CB, Cc, rho, U) -> np.ndarray:
    """Lexicographic second stage: with the model and Theta_reach fixed (volume unchanged), choose
    the inputs that maximise the certified minimum exit speed (shortens the worst-case time bound
    and the time spent blind). Returns the new inputs, or ``U`` if the solve fails or is not better."""
    import cvxpy as cp

    c = p.theta.center
    Ahat, Bhat, chat = c.A + CA, c.B + CB, c.c + Cc
    Uv = cp.Variable((p.nv, p.m))
    t = cp.Variable()
    Ur = Uv[p.J, :]
    G = p.H @ Bhat
    base = np.einsum("ri,ri->r", p.H, p.W[p.J] @ Ahat.T + chat)
    rad = rho[1] * p.eps[1] * cp.norm(Ur, 2, axis=1) + rho[0] * p.eps[0] * p.w_norm[p.J] + rho[2] * p.eps[2]
    lhs = base + cp.sum(cp.multiply(G, Ur), axis=1) + cp.multiply(p.hn, rad)
    ex = p.rows.is_exit
    cons = [lhs[~ex] <= -p.margin[~ex], lhs[ex] <= -t, Uv >= np.broadcast_to(p.u_lo, Uv.shape),
            Uv <= np.broadcast_to(p.u_hi, Uv.shape)]
    prob = cp.Problem(cp.Maximize(t), cons)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        return U
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or Uv.value is None:
        return U
    U_new = np.clip(np.asarray(Uv.value), p.u_lo, p.u_hi)
    if p.violation(CA, CB, Cc, rho, U_new) > _VERIFY_TOL:
        return U

    def speed(Ux):
        return float(np.min(-(p.row_lhs(CA, CB, Cc, rho, Ux)[ex])))

    return U_new if speed(U_new) > speed(U) else U


# --------------------------------------------------------------------------------------------------
# Method 2 (default): the same alternating method on sub-problems compiled once per shape
# --------------------------------------------------------------------------------------------------

#: Compiled sub-problems, one set per shape key (see :func:`_compiled_key`), shared by every blind
#: facet of that shape in the process.
_COMPILED: dict[tuple, dict] = {}


def _compiled_key(p: _Problem) -> tuple:
    """What fixes the structure of the sub-problems: dimensions, the row pattern of the exit facet
    (vertex of each row, exit rows, row normals) and which radii are positive."""
    return (p.n, p.m, tuple(p.J.tolist()), tuple(p.rows.is_exit.tolist()), tuple(p.H.ravel().tolist()),
            tuple(p.active.tolist()))


def _facet_parameters(cp, n: int, R: int, act) -> dict:
    """Parameters every sub-problem shares: the data of one blind facet (tile, facet, Theta, margins)."""
    P = {"hb": cp.Parameter(R), "margin": cp.Parameter(R), "KA": cp.Parameter((R, n * n)),
         "wA": cp.Parameter(R, nonneg=True), "ec": cp.Parameter(R, nonneg=True)}
    for k in range(3):
        if act[k]:
            P[f"eps{k}"] = cp.Parameter(nonneg=True)
    return P


def _ball(cp, P, k: int, x, r):
    return [cp.norm(x, 2) + r * P[f"eps{k}"] <= P[f"eps{k}"], r <= 1]


def _ball_variables(cp, P, p: _Problem, k: int, size: int, V: dict, cons: list):
    """Block ``k``'s offset ``x`` (``size``) and radius ``r`` in Theta's ball, kept in ``V[k]``; appends
    the ball's constraints to ``cons`` and returns ``(x, r, log-volume term)`` (the objective's part)."""
    x = cp.Variable(size)
    r = cp.Variable(nonneg=True)
    V[k] = (x, r)
    cons += _ball(cp, P, k, x, r)
    return x, r, p.dims[k] * cp.log(r)


def _compile_step_c(cp, p: _Problem) -> dict:
    """Step C (inputs fixed) as in :meth:`_AlternatingSolver._build_step_c`, facet data as Parameters."""
    n, m, R, act = p.n, p.m, p.J.size, p.active
    P = _facet_parameters(cp, n, R, act)
    P["u_const"] = cp.Parameter(R)
    P["KB"] = cp.Parameter((R, n * m))
    P["uB"] = cp.Parameter(R, nonneg=True)   # eps_B ||u_j|| of row r
    V = {}
    lhs = P["hb"] + P["u_const"]
    cons, obj, rho = [], 0, []
    for k, (size, coef) in enumerate(((n * n, P["KA"]), (n * m, P["KB"]), (n, p.H))):
        if not act[k]:
            rho.append(None)
            continue
        x, r, log_volume = _ball_variables(cp, P, p, k, size, V, cons)
        lhs = lhs + coef @ x
        obj = obj + log_volume
        rho.append(r)
    rad = 0
    if act[0]:
        rad = rad + cp.multiply(P["wA"], rho[0])
    if act[1]:
        rad = rad + cp.multiply(P["uB"], rho[1])
    if act[2]:
        rad = rad + cp.multiply(P["ec"], rho[2])
    cons.append(lhs + cp.multiply(p.hn, rad) <= -P["margin"])
    return {"params": P, "vars": V, "problem": cp.Problem(cp.Maximize(obj), cons)}


def _compile_step_u(cp, p: _Problem) -> dict:
    """Step U (C_B, rho_B fixed) as in :meth:`_AlternatingSolver._build_step_u`."""
    n, m, nv, R, act = p.n, p.m, p.nv, p.J.size, p.active
    P = _facet_parameters(cp, n, R, act)
    P["G"] = cp.Parameter((R, m))
    P["rB_eps"] = cp.Parameter(nonneg=True)
    P["lo"], P["hi"] = cp.Parameter((nv, m)), cp.Parameter((nv, m))
    U = cp.Variable((nv, m))
    V = {"U": U}
    Ur = U[p.J, :]
    lhs = P["hb"] + cp.sum(cp.multiply(P["G"], Ur), axis=1)
    cons = [U >= P["lo"], U <= P["hi"]]
    obj = 0
    rad = P["rB_eps"] * cp.norm(Ur, 2, axis=1)
    for k, (size, coef) in ((0, (n * n, P["KA"])), (2, (n, p.H))):
        if not act[k]:
            continue
        x, r, log_volume = _ball_variables(cp, P, p, k, size, V, cons)
        lhs = lhs + coef @ x
        obj = obj + log_volume
        rad = rad + cp.multiply(P["wA"] if k == 0 else P["ec"], r)
    cons.append(lhs + cp.multiply(p.hn, rad) <= -P["margin"])
    return {"params": P, "vars": V, "problem": cp.Problem(cp.Maximize(obj), cons)}


def _compile_step_joint(cp, p: _Problem) -> dict:
    """Joint step as in :meth:`_AlternatingSolver._build_step_joint`, made DPP: the linearised
    ``rho_B ||u||`` term ``||u^k|| (rho_B - rho_B^k)`` is written ``uB rho_B - uB rho_B^k`` with both
    coefficients as Parameters (a Parameter times ``rho_B - rho_B^k`` is not DPP)."""
    n, m, nv, R, act = p.n, p.m, p.nv, p.J.size, p.active
    P = _facet_parameters(cp, n, R, act)
    P["G"] = cp.Parameter((R, m))          # h_r^T (B* + C_B^k)
    P["KB"] = cp.Parameter((R, n * m))     # vec(h_r u_j^k^T)
    P["const"] = cp.Parameter(R)           # -h_r^T C_B^k u_j^k
    P["uB"] = cp.Parameter(R, nonneg=True)  # eps_B ||u_j^k||
    P["uB_rho0"] = cp.Parameter(R)          # eps_B ||u_j^k|| rho_B^k
    P["rB_eps"] = cp.Parameter(nonneg=True)  # rho_B^k eps_B
    P["U0"] = cp.Parameter((nv, m))
    P["b0"] = cp.Parameter(n * m)
    P["rho0"] = cp.Parameter()
    P["du"], P["db"], P["dr"] = (cp.Parameter(nonneg=True) for _ in range(3))
    P["lo"], P["hi"] = cp.Parameter((nv, m)), cp.Parameter((nv, m))
    U = cp.Variable((nv, m))
    V = {"U": U}
    Ur = U[p.J, :]
    lhs = P["hb"] + cp.sum(cp.multiply(P["G"], Ur), axis=1) + P["const"]
    rad = P["rB_eps"] * cp.norm(Ur, 2, axis=1)
    cons = [U >= P["lo"], U <= P["hi"], cp.abs(U - P["U0"]) <= P["du"]]
    obj = 0
    for k, (size, coef) in enumerate(((n * n, P["KA"]), (n * m, P["KB"]), (n, p.H))):
        if not act[k]:
            continue
        x, r, log_volume = _ball_variables(cp, P, p, k, size, V, cons)
        obj = obj + log_volume
        lhs = lhs + coef @ x
        if k == 0:
            rad = rad + cp.multiply(P["wA"], r)
        elif k == 1:
            rad = rad + cp.multiply(P["uB"], r) - P["uB_rho0"]
            cons += [cp.norm(x - P["b0"], 2) <= P["db"], cp.abs(r - P["rho0"]) <= P["dr"]]
        else:
            rad = rad + cp.multiply(P["ec"], r)
    cons.append(lhs + cp.multiply(p.hn, rad) <= -P["margin"])
    return {"params": P, "vars": V, "problem": cp.Problem(cp.Maximize(obj), cons)}


def _compile_polish(cp, p: _Problem) -> dict:
    """The exit-speed polish of :func:`_polish_exit_speed` with the model and radii as Parameters."""
    m, nv, R = p.m, p.nv, p.J.size
    P = {"base": cp.Parameter(R), "G": cp.Parameter((R, m)), "rB_eps": cp.Parameter(nonneg=True),
         "rad0": cp.Parameter(R), "margin": cp.Parameter(R), "lo": cp.Parameter((nv, m)),
         "hi": cp.Parameter((nv, m))}
    U = cp.Variable((nv, m))
    t = cp.Variable()
    Ur = U[p.J, :]
    rad = P["rB_eps"] * cp.norm(Ur, 2, axis=1) + P["rad0"]
    lhs = P["base"] + cp.sum(cp.multiply(P["G"], Ur), axis=1) + cp.multiply(p.hn, rad)
    ex = p.rows.is_exit
    cons = [lhs[~ex] <= -P["margin"][~ex], lhs[ex] <= -t, U >= P["lo"], U <= P["hi"]]
    return {"params": P, "vars": {"U": U, "t": t}, "problem": cp.Problem(cp.Maximize(t), cons)}


_COMPILERS = {"c": _compile_step_c, "u": _compile_step_u, "j": _compile_step_joint, "polish": _compile_polish}


def _compiled(p: _Problem, kind: str) -> dict:
    """The compiled sub-problem ``kind`` for the shape of ``p`` (built and compiled on first use)."""
    from blind_planner.blind.compiled_conic import CompiledConic

    key = (kind, *_compiled_key(p))
    entry = _COMPILED.get(key)
    if entry is None:
        import cvxpy as cp

        entry = _COMPILERS[kind](cp, p)
        used = {par.id for par in entry["problem"].parameters()}
        entry["params"] = {name: par for name, par in entry["params"].items() if par.id in used}
        variables = [v for v in entry["problem"].variables()]
        entry["conic"] = CompiledConic(entry["problem"], variables)
        _COMPILED[key] = entry
    return entry


class _CompiledSolver:
    """The sub-problems of :class:`_AlternatingSolver` (same formulation, same step interface), taken
    from the process-wide compiled set for this shape and solved through Clarabel directly; results
    of repeated identical calls within one facet solve are reused."""

    def __init__(self, p: _Problem):
        from blind_planner.blind.compiled_conic import ClarabelSession

        self.p = p
        self.n_solves = 0
        self.n_reused = 0
        self.session = ClarabelSession()   # one Clarabel solver per sub-problem, as cvxpy keeps per Problem
        self._memo: dict[tuple, object] = {}
        j = p.J
        eps = p.eps
        # The facet's constant data, written into each sub-problem before it is solved.
        self._facet = {"hb": np.einsum("ri,ri->r", p.H, p.base), "margin": p.margin, "KA": p.KA,
                       "wA": p.eps[0] * p.w_norm[j], "ec": p.eps[2] * np.ones(j.size),
                       "lo": np.broadcast_to(p.u_lo, (p.nv, p.m)), "hi": np.broadcast_to(p.u_hi, (p.nv, p.m))}
        for k in range(3):
            self._facet[f"eps{k}"] = eps[k]

    def _prepare(self, kind: str, values: dict):
        entry = _compiled(self.p, kind)
        cc, params = entry["conic"], entry["params"]
        for name, par in params.items():
            if name in values:
                cc.set(par, values[name])
            else:
                cc.set(par, self._facet[name])
        return entry, cc

    def _solve(self, cc) -> bool:
        self.n_solves += 1
        return cc.solve(self.session)

    def _recall(self, key):
        hit = self._memo.get(key, _MISSING)
        if hit is not _MISSING:
            self.n_reused += 1
        return hit

    def step_c(self, U):
        """Best ``(C_A, C_B, C_c, rho)`` for fixed inputs ``U``, or None."""
        key = ("c", np.asarray(U, dtype=float).tobytes())
        hit = self._recall(key)
        if hit is not _MISSING:
            return hit
        p = self.p
        j = p.J
        vals = {"u_const": np.einsum("rm,rm->r", p.H @ p.theta.center.B, U[j]),
                "KB": np.einsum("rp,rq->rpq", p.H, U[j]).reshape(-1, p.n * p.m),
                "uB": p.eps[1] * np.linalg.norm(U[j], axis=1)}
        entry, cc = self._prepare("c", vals)
        out = None
        if self._solve(cc):
            C = [np.zeros((p.n, p.n)), np.zeros((p.n, p.m)), np.zeros(p.n)]
            rho = np.ones(3)
            shapes = [(p.n, p.n), (p.n, p.m), (p.n,)]
            for k, (x, r) in entry["vars"].items():
                C[k] = np.asarray(cc.value(x)).reshape(shapes[k])
                rho[k] = float(np.clip(cc.value(r), 0.0, 1.0))
            out = (C[0], C[1], C[2], rho)
        self._memo[key] = out
        return out

    def step_u(self, CB, rho_B):
        """Best ``(C_A, C_c, rho, U)`` for fixed ``C_B`` and ``rho_B``, or None."""
        key = ("u", np.asarray(CB, dtype=float).tobytes(), float(rho_B))
        hit = self._recall(key)
        if hit is not _MISSING:
            return hit
        p = self.p
        vals = {"G": p.H @ (p.theta.center.B + CB), "rB_eps": float(rho_B * p.eps[1])}
        entry, cc = self._prepare("u", vals)
        out = None
        if self._solve(cc):
            V = entry["vars"]
            CA, Cc = np.zeros((p.n, p.n)), np.zeros(p.n)
            rho = np.array([1.0, rho_B if p.active[1] else 1.0, 1.0])
            if 0 in V:
                x, r = V[0]
                CA, rho[0] = np.asarray(cc.value(x)).reshape(p.n, p.n), float(np.clip(cc.value(r), 0, 1))
            if 2 in V:
                x, r = V[2]
                Cc, rho[2] = np.asarray(cc.value(x)).reshape(p.n), float(np.clip(cc.value(r), 0, 1))
            out = (CA, Cc, rho, np.clip(np.asarray(cc.value(V["U"])), p.u_lo, p.u_hi))
        self._memo[key] = out
        return out

    def step_joint(self, CB, rho, U, du: float, db: float, dr: float):
        """Linearised joint step from ``(C_B, rho, U)``; returns ``(C_A, C_B, C_c, rho, U)`` or None."""
        p = self.p
        j = p.J
        u_norm = np.linalg.norm(U[j], axis=1)
        vals = {"G": p.H @ (p.theta.center.B + CB),
                "KB": np.einsum("rp,rq->rpq", p.H, U[j]).reshape(-1, p.n * p.m),
                "const": -np.einsum("rm,rm->r", p.H @ CB, U[j]),
                "uB": p.eps[1] * u_norm, "uB_rho0": p.eps[1] * u_norm * float(rho[1]),
                "rB_eps": float(rho[1] * p.eps[1]), "U0": U, "b0": CB.ravel(), "rho0": float(rho[1]),
                "du": du, "db": db, "dr": dr}
        entry, cc = self._prepare("j", vals)
        if not self._solve(cc):
            return None
        C = [np.zeros((p.n, p.n)), np.zeros((p.n, p.m)), np.zeros(p.n)]
        rho_new = np.ones(3)
        shapes = [(p.n, p.n), (p.n, p.m), (p.n,)]
        V = entry["vars"]
        for k in range(3):
            if k in V:
                x, r = V[k]
                C[k] = np.asarray(cc.value(x)).reshape(shapes[k])
                rho_new[k] = float(np.clip(cc.value(r), 0.0, 1.0))
        U_new = np.clip(np.asarray(cc.value(V["U"])), p.u_lo, p.u_hi)
        return C[0], C[1], C[2], rho_new, U_new

    def polish(self, CA, CB, Cc, rho, U) -> np.ndarray:
        """:func:`_polish_exit_speed` on the compiled problem (a fresh Clarabel solver, as there)."""
        from blind_planner.blind.compiled_conic import ClarabelSession

        p = self.p
        c = p.theta.center
        Ahat, Bhat, chat = c.A + CA, c.B + CB, c.c + Cc
        j = p.J
        vals = {"base": np.einsum("ri,ri->r", p.H, p.W[j] @ Ahat.T + chat), "G": p.H @ Bhat,
                "rB_eps": float(rho[1] * p.eps[1]),
                "rad0": rho[0] * p.eps[0] * p.w_norm[j] + rho[2] * p.eps[2]}
        entry, cc = self._prepare("polish", vals)
        self.n_solves += 1
        if not cc.solve(ClarabelSession()):
            return U
        U_new = np.clip(np.asarray(cc.value(entry["vars"]["U"])), p.u_lo, p.u_hi)
        if p.violation(CA, CB, Cc, rho, U_new) > _VERIFY_TOL:
            return U
        ex = p.rows.is_exit

        def speed(Ux):
            return float(np.min(-(p.row_lhs(CA, CB, Cc, rho, Ux)[ex])))

        return U_new if speed(U_new) > speed(U) else U


_MISSING = object()

# --------------------------------------------------------------------------------------------------
# Method 1: SLSQP on the full problem (as in the paper)
# --------------------------------------------------------------------------------------------------


class _SlsqpFunctions:
    """Packing of the active variables and analytic gradients for SLSQP."""

    _RHO_MIN = 1e-10
    _SMOOTH = 1e-9  # ||u|| ~ sqrt(||u||^2 + SMOOTH^2) >= ||u||: conservative and differentiable

    def __init__(self, p: _Problem):
        self.p = p
        n, m, nv = p.n, p.m, p.nv
        self.sizes = [n * n, n * m, n]
        self.act = [k for k in range(3) if p.active[k]]
        self.offsets = {}
        off = 0
        for k in self.act:
            self.offsets[k] = off
            off += self.sizes[k]
        self.rho_off = off
        off += len(self.act)
        self.u_off = off
        self.nz = off + nv * m

    def unpack(self, z):
        p = self.p
        C = [np.zeros((p.n, p.n)), np.zeros((p.n, p.m)), np.zeros(p.n)]
        shapes = [(p.n, p.n), (p.n, p.m), (p.n,)]
        rho = np.ones(3)
        for i, k in enumerate(self.act):
            C[k] = z[self.offsets[k]:self.offsets[k] + self.sizes[k]].reshape(shapes[k])
            rho[k] = z[self.rho_off + i]
        U = z[self.u_off:].reshape(p.nv, p.m)
        return C[0], C[1], C[2], rho, U

    def pack(self, CA, CB, Cc, rho, U):
        z = np.zeros(self.nz)
        for i, k in enumerate(self.act):
            z[self.offsets[k]:self.offsets[k] + self.sizes[k]] = (CA, CB, Cc)[k].ravel()
            z[self.rho_off + i] = rho[k]
        z[self.u_off:] = U.ravel()
        return z

    def bounds(self):
        p = self.p
        b = [(None, None)] * self.rho_off + [(self._RHO_MIN, 1.0)] * len(self.act)
        b += [(float(p.u_lo[i]), float(p.u_hi[i])) for _ in range(p.nv) for i in range(p.m)]
        return b

    def objective(self, z):
        g = np.zeros(self.nz)
        val = 0.0
        for i, k in enumerate(self.act):
            r = max(z[self.rho_off + i], self._RHO_MIN)
            val -= self.p.dims[k] * np.log(r)
            g[self.rho_off + i] = -self.p.dims[k] / r
        return val, g

    def cons(self, z):
        p = self.p
        CA, CB, Cc, rho, U = self.unpack(z)
        c = p.theta.center
        j = p.J
        u_norm = np.sqrt(np.sum(U**2, axis=1) + self._SMOOTH**2)
        vel = p.W @ (c.A + CA).T + U @ (c.B + CB).T + c.c + Cc
        rad = rho[0] * p.eps[0] * p.w_norm + rho[1] * p.eps[1] * u_norm + rho[2] * p.eps[2]
        rows = -p.margin - (np.einsum("ri,ri->r", p.H, vel[j]) + p.hn * rad[j])
        balls = [(p.eps[k] * (1 - rho[k])) ** 2 - np.sum((CA, CB, Cc)[k] ** 2) for k in self.act]
        return np.concatenate([rows, balls]) if balls else rows

    def cons_jac(self, z):
        p = self.p
        CA, CB, Cc, rho, U = self.unpack(z)
        c = p.theta.center
        j = p.J
        R = j.size
        u_norm = np.sqrt(np.sum(U**2, axis=1) + self._SMOOTH**2)
        Jr = np.zeros((R, self.nz))
        for i, k in enumerate(self.act):
            o = self.offsets[k]
            if k == 0:
                Jr[:, o:o + self.sizes[0]] = -p.KA
            elif k == 1:
                Jr[:, o:o + self.sizes[1]] = -np.einsum("rp,rq->rpq", p.H, U[j]).reshape(R, -1)
            else:
                Jr[:, o:o + self.sizes[2]] = -p.H
            scale = (p.w_norm[j], u_norm[j], np.ones(R))[k]
            Jr[:, self.rho_off + i] = -p.hn * p.eps[k] * scale
        dU = p.H @ (c.B + CB) + (p.hn * rho[1] * p.eps[1] / u_norm[j])[:, None] * U[j]  # (R, m)
        for r in range(R):
            a = self.u_off + j[r] * p.m
            Jr[r, a:a + p.m] = -dU[r]
        Jb = np.zeros((len(self.act), self.nz))
        for i, k in enumerate(self.act):
            o = self.offsets[k]
            Jb[i, o:o + self.sizes[k]] = -2.0 * (CA, CB, Cc)[k].ravel()
            Jb[i, self.rho_off + i] = -2.0 * p.eps[k] ** 2 * (1 - rho[k])
        return np.vstack([Jr, Jb])


def _solve_slsqp(p: _Problem, U0: np.ndarray, n_starts: int, seed: int, max_iter: int):
    fns = _SlsqpFunctions(p)
    rng = np.random.default_rng(seed)
    zero = (np.zeros((p.n, p.n)), np.zeros((p.n, p.m)), np.zeros(p.n))
    starts = [(U0, p.start_rho(U0))]
    span = p.u_hi - p.u_lo
    for _ in range(max(0, n_starts - 1)):
        U = np.clip(U0 + rng.normal(scale=_SLSQP_START_SPREAD, size=U0.shape) * span, p.u_lo, p.u_hi)
        rho = np.where(p.active, rng.uniform(*_SLSQP_RHO_START, size=3), 1.0)
        starts.append((U, rho))
    best, n_fail, statuses = None, 0, []
    for U, rho in starts:
        z0 = fns.pack(*zero, rho, U)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(fns.objective, z0, jac=True, method="SLSQP", bounds=fns.bounds(),
                           constraints=[{"type": "ineq", "fun": fns.cons, "jac": fns.cons_jac}],
                           options={"maxiter": max_iter, "ftol": _SLSQP_FTOL})
        CA, CB, Cc, rho_s, U_s = fns.unpack(res.x)
        rho_s = p.repair(CA, CB, Cc, rho_s)
        U_s = np.clip(U_s, p.u_lo, p.u_hi)
        viol = p.violation(CA, CB, Cc, rho_s, U_s)
        ok = viol <= _VERIFY_TOL and p.objective(rho_s) > float("-inf")
        statuses.append(f"{res.status}:{'ok' if ok else f'violation {viol:.2g}'}")
        if not ok:
            n_fail += 1
            continue
        obj = p.objective(rho_s)
        if best is None or obj > best[0]:
            best = (obj, CA, CB, Cc, rho_s, U_s)
        if best[0] >= -_FULL_VOLUME_TOL:  # the whole of Theta is certified: the other starts cannot do better
            break
    return best, n_fail, statuses


# --------------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------------


def select_nominal_model(
    box: Box,
    exit_facet: int,
    theta: ModelSet,
    input_box: Box,
    method: str = "alternating",
    side_margin: float = 0.05,
    exit_margin: float = 0.1,
    n_starts: int = 4,
    seed: int = 0,
    max_iter: int | None = None,
    tol: float = 1e-4,
    polish: bool = True,
) -> NominalSolution:
    """Nominal model, vertex inputs and certified set of a blind tile (paper eq. bigOptimization).

    ``side_margin`` / ``exit_margin`` (m/s) replace the paper's ``<= 0`` / ``> 0``; since the
    optimum makes the worst-case exit speed over Theta_reach equal ``exit_margin`` at the binding
    vertex, ``exit_margin`` is also the certified minimum exit speed (see
    :func:`worst_case_exit_time`). ``n_starts`` applies to SLSQP (the first start is the phase-one
    solution with the largest feasible common rho; the others perturb it, seeded by ``seed``);
    ``max_iter`` bounds SLSQP iterations per start (default 300) or alternating rounds (default 20;
    joint steps share a budget of ``4 max_iter`` convex solves);
    ``tol`` is the alternating stopping tolerance on the objective. ``polish``: after either method,
    re-choose the inputs to maximise the certified minimum exit speed with the model and
    Theta_reach fixed (the volume is unchanged; the volume optimum leaves the inputs undetermined
    wherever constraints are slack). Never raises for an infeasible action: it returns
    ``admissible=False`` with the reason in ``message``.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    k = _check_facet(box, exit_facet)
    if max_iter is None:
        max_iter = _SLSQP_MAX_ITER if method == "slsqp" else _ALTERNATING_MAX_ROUNDS
    t0 = time.perf_counter()
    p = _Problem(box, k, theta, input_box, side_margin, exit_margin)
    U0, s0 = phase_one(box, k, theta.center, input_box, side_margin + _SOLVER_TIGHTEN,
                       exit_margin + _SOLVER_TIGHTEN)
    s_min = float(np.min(s0))
    rho_none = np.zeros(3)

    def _inadmissible(msg: str) -> NominalSolution:
        return NominalSolution(False, None, None, rho_none, float("-inf"), method, time.perf_counter() - t0,
                               msg, k, None, s_min)

    need_positive = bool(np.any(p.active))
    if s_min < (_PHASE_ONE_TOL if need_positive else -_PHASE_ONE_TOL):
        axis, side = facet_axis_side(k)
        return _inadmissible(f"phase one infeasible: the centre model cannot meet the vertex conditions for "
                             f"facet {k} (axis {axis}, {'upper' if side else 'lower'}) with margins "
                             f"side={side_margin}, exit={exit_margin} m/s (best slack {s_min:.4g} m/s)")
    details: dict = {}
    if not need_positive:  # Theta is a single model: phase one is the whole problem
        best = (0.0, np.zeros((p.n, p.n)), np.zeros((p.n, p.m)), np.zeros(p.n), np.ones(3), U0)
        msg = "eps = 0: Theta is one model; phase-one inputs"
    elif method == "alternating":
        solver = _CompiledSolver(p)
        best, history, n_solves = _solve_alternating(p, U0, max_iter, tol, solver)
        details.update(objective_history=history, n_convex_solves=n_solves, n_reused=solver.n_reused)
        msg = f"alternating: {len(history)} rounds, {n_solves} convex solves"
    elif method == "alternating_reference":
        best, history, n_solves = _solve_alternating(p, U0, max_iter, tol)
        details.update(objective_history=history, n_convex_solves=n_solves)
        msg = f"alternating_reference: {len(history)} rounds, {n_solves} convex solves"
    else:
        best, n_fail, statuses = _solve_slsqp(p, U0, n_starts, seed, max_iter)
        details.update(n_fail=n_fail, statuses=statuses)
        msg = f"slsqp: {len(statuses) - n_fail}/{len(statuses)} starts feasible"
    if best is None:
        # Phase one proved rho > 0 feasible: fall back to its sound point rather than give up.
        rho = p.start_rho(U0)
        best = (p.objective(rho), np.zeros((p.n, p.n)), np.zeros((p.n, p.m)), np.zeros(p.n), rho, U0)
        msg += "; solver failed, phase-one start returned"
        details["solver_failed"] = True
    obj, CA, CB, Cc, rho, U = best
    if polish:
        U = _CompiledSolver(p).polish(CA, CB, Cc, rho, U) if method == "alternating" else \
            _polish_exit_speed(p, CA, CB, Cc, rho, U)
    c = theta.center
    model = AffineModel(c.A + CA, c.B + CB, c.c + Cc, c.x_ref)
    certified = ModelSet(model, *(float(r) for r in rho * p.eps))
    return NominalSolution(True, model, np.asarray(U, dtype=float), rho, float(obj), method,
                           time.perf_counter() - t0, msg, k, certified, s_min, details)


def certify_inputs(
    box: Box,
    exit_facet: int,
    theta: ModelSet,
    input_box: Box,
    vertex_inputs,
    side_margin: float = 0.05,
    exit_margin: float = 0.1,
) -> NominalSolution:
    """The certificate of *given* vertex inputs: the largest Theta_reach they reach the facet for
    (docs/ARCHITECTURE.md §4.7 "Certify what is played").

    Step C of the alternating method with ``u`` fixed (paper eq. bigOptimization in ``(C, rho)``
    only: concave, solved exactly), verified in numpy against the exact rows; the C = 0 common-rho
    point (:meth:`_Problem.start_rho`) is the fallback. ``admissible`` is False when no ball with
    ``rho > 0`` about any shifted centre is certified by these inputs (the inputs certify nothing),
    or when an input leaves ``input_box``. Used for the robust schedule, whose inputs replace the
    volume-maximising ones: the published label, Theta_reach, T and paper probabilities must describe
    what is played.
    """
    t0 = time.perf_counter()
    k = _check_facet(box, exit_facet)
    p = _Problem(box, k, theta, input_box, side_margin, exit_margin)
    U = _check_inputs(box, theta.center.m, vertex_inputs)
    zeros = (np.zeros((p.n, p.n)), np.zeros((p.n, p.m)), np.zeros(p.n))

    def _no(msg: str) -> NominalSolution:
        return NominalSolution(False, None, None, np.zeros(3), float("-inf"), "certify", time.perf_counter() - t0,
                               msg, k)

    if np.any(U < p.u_lo - _VERIFY_TOL) or np.any(U > p.u_hi + _VERIFY_TOL):
        return _no("vertex inputs outside the input box")
    candidates = []
    if np.any(p.active):
        res = _CompiledSolver(p).step_c(U)
        if res is not None:
            candidates.append(res)
        candidates.append((*zeros, p.start_rho(U)))
    else:
        candidates.append((*zeros, np.ones(3)))
    best = None
    for CA, CB, Cc, rho in candidates:
        rho = p.repair(CA, CB, Cc, rho)
        if p.violation(CA, CB, Cc, rho, U) > _VERIFY_TOL:
            continue
        obj = p.objective(rho)
        if np.isfinite(obj) and (best is None or obj > best[0]):
            best = (obj, CA, CB, Cc, rho)
    if best is None:
        return _no("the inputs certify no model set with rho > 0 (the vertex conditions fail for every centre)")
    obj, CA, CB, Cc, rho = best
    c = theta.center
    model = AffineModel(c.A + CA, c.B + CB, c.c + Cc, c.x_ref)
    return NominalSolution(True, model, U.copy(), rho, float(obj), "certify", time.perf_counter() - t0,
                           "step C for the given inputs", k, ModelSet(model, *(float(r) for r in rho * p.eps)))


def exit_time_bound(box: Box, exit_facet: int, model: AffineModel, vertex_inputs, radii=(0.0, 0.0, 0.0)) -> float:
    """Upper bound ``(beta - alpha) / c1`` (s) on the time to leave through ``exit_facet`` (§III-C).

    ``c1 = min_j [n_e^T (A w_j + B u_j + c) - ||n_e|| (r_A ||w_j|| + r_B ||u_j|| + r_c)]`` is the
    worst exit speed over the ball of ``radii`` about ``model`` (paper's c1 with the parentheses
    docs/ARCHITECTURE.md §9.1 asks for). Under the piecewise-affine vertex law the closed-loop velocity is the
    barycentric combination of the vertex velocities, so ``n_e^T xdot >= c1`` everywhere in the tile.
    ``inf`` when ``c1 <= 0``.
    """
    k = _check_facet(box, exit_facet)
    U = _check_inputs(box, model.m, vertex_inputs)
    n_e = box.normals[k]
    vel = model.velocity(box.vertices, U)
    rA, rB, rc = (float(r) for r in radii)
    rad = rA * np.linalg.norm(box.vertices - model.x_ref, axis=1) + rB * np.linalg.norm(U, axis=1) + rc
    c1 = float(np.min(vel @ n_e - np.linalg.norm(n_e) * rad))
    proj = box.vertices @ n_e
    width = float(proj.max() - proj.min())
    return width / c1 if c1 > 0 else float("inf")


def worst_case_exit_time(box: Box, exit_facet: int, solution: NominalSolution) -> float:
    """Time bound T of a blind tile's intended transition, worst case over Theta_reach (docs/ARCHITECTURE.md §9.8).

    ``inf`` for an inadmissible solution.
    """
    if not solution.admissible or solution.certified is None:
        return float("inf")
    cs = solution.certified
    return exit_time_bound(box, exit_facet, cs.center, solution.vertex_inputs, (cs.eps_A, cs.eps_B, cs.eps_c))
