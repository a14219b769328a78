"""Facet reachability of boxes under affine models (paper §II-C, eqs. reachOriginal1-4).

For a box tile with vertices ``v_j``, an affine model ``xdot = A (x - x_ref) + B u + c`` and an exit
facet ``F_e``, a piecewise-affine reach controller exists if there are vertex inputs ``u_j`` in the
input box with (paper eqs. reachOriginal1-4)

* ``n_e^T xdot_j > 0`` for every vertex (eqs. 1, 4), and
* ``n_i^T xdot_j <= 0`` for every ``i in W_j \\ {e}`` (eqs. 2, 3).

For a box, ``W_j`` holds one facet per axis. On the exit axis that facet is ``e`` itself (vertex on
``F_e``) or the opposite facet, whose condition ``-n_e^T xdot_j <= 0`` is implied by the exit
condition; so each vertex has exactly ``n - 1`` *side* constraints, one per other axis, and the
conditions decouple per vertex into tiny LPs in ``u_j`` (m variables).

Margins (docs/ARCHITECTURE.md §4.4, §9.3, §9.5): the strict ``>`` is enforced as ``exit >= exit_margin`` and the
sides as ``side <= -side_margin``; a ``remainder`` (e.g. from :func:`tile_remainder`, the
nonlinear error inside the tile) is added to both so a certificate also covers the true dynamics.

Vertex-control rule (``rule``):

* ``"balanced"`` (default): stage 1 maximises ``t`` subject to ``exit slack >= t`` and
  ``side slack >= gamma t`` (slacks measured beyond the margins; ``t*`` is the vertex's max-min
  robustness); stage 2 then maximises the exit speed keeping ``exit slack >= phi t*`` and
  ``side slack >= phi gamma t*`` with ``phi = robust_fraction``. ``phi = 1`` keeps the max-min
  point (where the side is the bottleneck the exit speed then equals ``t*``, often slow);
  ``phi = 0`` is ``"max_exit"``; the default 0.5 keeps half the achievable side robustness and
  spends the rest on exit speed.
* ``"max_exit"``: maximise the exit speed subject to the margins only (fastest; the controls ride
  the side constraints, which lets the true nonlinear closed loop leak through side facets).

Both rules have the same feasible set: a facet is feasible iff ``t* >= 0`` at every vertex.

The LPs are solved by batched vertex enumeration (every choice of ``k`` active constraints out of
``M``, solved as ``k x k`` systems with numpy, feasible candidates kept, best taken), vectorised over
tiles x facets x vertices (x input cells for the robust version). The same machinery solves the
robust conditions over a model set Theta (used by :mod:`blind_planner.reach.predicted`): the
worst case of ``n^T(dA w + dB u + dc)`` over the Frobenius balls is
``eps_A ||w|| + eps_B ||u||_2 + eps_c``; ``||u||_2`` is replaced by a sound piecewise-affine upper
bound on cells of the input box (see :func:`input_cells`).

Units for the case study: metres, seconds, m/s.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box, kuhn_permutations, kuhn_simplex_vertices, vertex_bits
from blind_planner.models.affine import AFFINE_FIELDS, AffineModel, ModelSet, affine_arrays, within_tile_remainder

#: Absolute tolerance (m/s) on LP constraints and on the ``t* >= 0`` feasibility test.
TOL = 1e-9

RULES = ("balanced", "max_exit")
#: Defaults of the vertex-control rule (module docstring) shared by every entry point:
#: ``balanced`` with side slack weighted like exit slack (``gamma`` 1) and half the max-min
#: robustness kept (``robust_fraction`` 0.5; docs/ARCHITECTURE.md §4.4: 98.4 % of certified facets
#: survive the true closed loop, against 50 % for ``max_exit``).
DEFAULT_RULE = "balanced"
DEFAULT_GAMMA = 1.0
DEFAULT_ROBUST_FRACTION = 0.5
#: Grid cells per input axis for the ``||u||_2`` bound (docs/ARCHITECTURE.md §9.4): 2 puts the origin of a symmetric
#: input box on a grid point, where the bound is exact.
DEFAULT_CELLS_PER_AXIS = 2
#: Seed and range of the random values that reveal structurally singular row subsets
#: (:func:`_structural_combos`), and the |det| below which such a subset counts as singular.
_PATTERN_SEED, _PATTERN_RANGE, _PATTERN_DET_TOL = 12345, (1.0, 2.0), 1e-9
#: Relative |det| (against Hadamard's bound) below which a k x k system counts as singular.
_SINGULAR_RTOL = 1e-12


# --------------------------------------------------------------------------------------------
# Model batches and result type
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelBatch:
    """``T`` affine models stacked: ``A`` (T, n, n), ``B`` (T, n, m), ``c`` (T, n), ``x_ref`` (T, n)."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    x_ref: np.ndarray

    def __post_init__(self) -> None:
        arrays = affine_arrays("ModelBatch", self.A, self.B, self.c, self.x_ref, batched=True)
        for name, value in zip(AFFINE_FIELDS, arrays):
            object.__setattr__(self, name, value)

    @classmethod
    def from_models(cls, models) -> ModelBatch:
        """Stack a sequence of :class:`AffineModel` (all with the same n, m)."""
        models = list(models)
        if not models:
            raise ShapeError("ModelBatch.from_models: got an empty sequence of models")
        return cls(np.stack([mo.A for mo in models]), np.stack([mo.B for mo in models]),
                   np.stack([mo.c for mo in models]), np.stack([mo.x_ref for mo in models]))

    @property
    def T(self) -> int:
        return self.c.shape[0]

    @property
    def n(self) -> int:
        return self.c.shape[1]

    @property
    def m(self) -> int:
        return self.B.shape[2]

    def model(self, i: int) -> AffineModel:
        return AffineModel(self.A[i], self.B[i], self.c[i], self.x_ref[i])

    def take(self, idx) -> ModelBatch:
        """Sub-batch (or repetition) by an index array."""
        idx = np.asarray(idx)
        return ModelBatch(self.A[idx], self.B[idx], self.c[idx], self.x_ref[idx])


@dataclass(frozen=True)
class FacetReachability:
    """Per tile and exit facet: feasibility of the vertex conditions and the chosen vertex controls.

    Shapes (T tiles, n states, m inputs, facets k = 2*axis + side, vertices in geometry bit order):

    * ``feasible`` (T, 2n) bool: the vertex conditions hold with the margins.
    * ``vertex_controls`` (T, 2n, 2^n, m): chosen ``u_j`` (NaN where not feasible).
    * ``vertex_robustness`` (T, 2n, 2^n): stage-1 optimum ``t*`` per vertex (m/s; >= 0 iff the
      vertex's conditions are satisfiable).
    * ``exit_speed_min`` (T, 2n): paper's ``c_1 = min_j n_e^T (A w_j + B u_j + c)``, worst case over
      Theta for the robust version; NaN where not feasible (m/s).
    * ``side_slack_min`` (T, 2n): ``min_j min_i -n_i^T xdot_j`` over side facets (worst case over
      Theta); NaN where not feasible, +inf for n = 1.
    * ``remainder`` (T,): the nonlinear remainder added to both margins (m/s).
    """

    feasible: np.ndarray
    vertex_controls: np.ndarray
    vertex_robustness: np.ndarray
    exit_speed_min: np.ndarray
    side_slack_min: np.ndarray
    remainder: np.ndarray
    exit_margin: float
    side_margin: float
    rule: str

    @property
    def exit_speed_guaranteed(self) -> np.ndarray:
        """``c_1`` minus the remainder: a lower bound on the true exit speed (m/s), (T, 2n)."""
        return self.exit_speed_min - self.remainder[:, None]


# --------------------------------------------------------------------------------------------
# Batched LP by vertex enumeration
# --------------------------------------------------------------------------------------------


@cache
def _combos(M: int, k: int) -> np.ndarray:
    return np.array(list(itertools.combinations(range(M), k)), dtype=np.intp).reshape(-1, k)


def _structural_combos(G: np.ndarray, k: int) -> np.ndarray:
    """The k-subsets of rows that are not singular for *every* problem (e.g. both bounds of one
    input). Detected on random values placed on the union sparsity pattern of ``G`` (fixed seed)."""
    M = G.shape[1]
    combos = _combos(M, k)
    pattern = np.any(G != 0, axis=0)  # (M, k)
    R = pattern * np.random.default_rng(_PATTERN_SEED).uniform(*_PATTERN_RANGE, size=pattern.shape)
    det = np.abs(np.linalg.det(R[combos]))
    return combos[det > _PATTERN_DET_TOL]


def batched_lp_max(obj: np.ndarray, G: np.ndarray, h: np.ndarray, tol: float = TOL,
                   max_elements: int = 4_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``P`` tiny LPs ``max obj^T z s.t. G z <= h`` by vertex enumeration.

    ``obj`` (k,) or (P, k), ``G`` (P, M, k), ``h`` (P, M). Every LP must have a pointed feasible
    set (true here: the inputs are bounded and ``t`` has a unit coefficient in the exit row) and a
    bounded objective. Candidates are the solutions of every ``k``-subset of rows that is
    numerically non-singular; those satisfying all rows within ``tol (1 + |h|)`` are kept. Returns
    ``value`` (P,) (``-inf`` where infeasible) and ``z`` (P, k) (NaN where infeasible).
    """
    G = np.asarray(G, dtype=float)
    h = np.asarray(h, dtype=float)
    P, M, k = G.shape
    obj = np.broadcast_to(np.asarray(obj, dtype=float), (P, k))
    if h.shape != (P, M):
        raise ShapeError(f"batched_lp_max: h must be {(P, M)}, got {h.shape}")
    if M < k:
        raise ShapeError(f"batched_lp_max: need at least k={k} rows, got M={M}")
    value = np.full(P, -np.inf)
    z_out = np.full((P, k), np.nan)
    combos = _structural_combos(G, k) if P else np.zeros((0, k), dtype=np.intp)
    C = combos.shape[0]
    if C == 0:  # no problems, or no row subset is ever non-singular (no vertex): all infeasible
        return value, z_out
    chunk = max(1, max_elements // (C * max(M, k * k)))
    eye = np.eye(k)
    for s in range(0, P, chunk):
        Gc, hc, oc = G[s:s + chunk], h[s:s + chunk], obj[s:s + chunk]
        Gs = Gc[:, combos]  # (p, C, k, k)
        hs = hc[:, combos]  # (p, C, k)
        try:
            # Near-singular systems need no special care: every candidate is verified below.
            z = np.linalg.solve(Gs, hs[..., None])[..., 0]  # (p, C, k)
            ok = np.all(np.isfinite(z), axis=-1)
        except np.linalg.LinAlgError:  # some system exactly singular: mask those and retry
            det = np.linalg.det(Gs)
            scale = np.prod(np.linalg.norm(Gs, axis=-1), axis=-1)  # Hadamard bound on |det|
            ok = np.abs(det) > _SINGULAR_RTOL * scale
            Gs = np.where(ok[..., None, None], Gs, eye)
            hs = np.where(ok[..., None], hs, 0.0)
            z = np.linalg.solve(Gs, hs[..., None])[..., 0]
        with np.errstate(invalid="ignore", over="ignore"):
            resid = np.einsum("pmk,pck->pcm", Gc, z) - hc[:, None, :]
            feas = ok & np.all(resid <= tol * (1.0 + np.abs(hc[:, None, :])), axis=-1)
            val = np.where(feas, np.einsum("pck,pk->pc", z, oc), -np.inf)
        best = np.argmax(val, axis=1)
        rows = np.arange(Gc.shape[0])
        vb = val[rows, best]
        zb = z[rows, best]
        zb[~np.isfinite(vb)] = np.nan
        value[s:s + chunk] = vb
        z_out[s:s + chunk] = zb
    return value, z_out


# --------------------------------------------------------------------------------------------
# Input cells: polytopes covering the input box, each with an affine upper bound of ||u||_2
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InputCells:
    """Polytopes ``{u : H_s u <= g_s}`` covering the input box, each with ``ell_s(u) = a_s + w_s^T u``.

    ``ell_s >= phi(u)`` on cell ``s`` where ``phi`` is the norm the robust bound uses (``||u||_2`` for
    ``bound="l2"``, ``||u||_1`` for the paper's sign configurations). Shapes: ``H`` (S, q, m),
    ``g`` (S, q), ``w`` (S, m), ``a`` (S,).
    """

    H: np.ndarray
    g: np.ndarray
    w: np.ndarray
    a: np.ndarray

    @property
    def S(self) -> int:
        return self.H.shape[0]


def _box_rows(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = lo.shape[0]
    H = np.concatenate([np.eye(m), -np.eye(m)])
    return H, np.concatenate([hi, -lo])


def input_cells(input_box: Box, bound: str = "l2", cells_per_axis: int = DEFAULT_CELLS_PER_AXIS) -> InputCells:
    """Cover the input box with cells carrying a sound affine upper bound of the input norm.

    * ``bound="none"``: one cell, the box itself, ``ell = 0`` (known model, no ``eps_B`` term).
    * ``bound="l2"`` (docs/ARCHITECTURE.md §9.4): grid the box into ``cells_per_axis^m`` boxes, split each into
      its m! Kuhn simplices, and on each simplex take the affine interpolant of ``||u||_2`` at its
      vertices: a convex function lies below its interpolant on a simplex, so ``ell >= ||u||_2``
      (exact at the grid points; with an even grid on a symmetric box the origin is a grid point).
    * ``bound="paper"``: the paper's sign configurations: one cell per orthant of the box with
      ``ell = sgn^T u = ||u||_1 >= ||u||_2`` (2^m cells).
    """
    lo, hi = input_box.lo, input_box.hi
    m = lo.shape[0]
    if bound == "none":
        H, g = _box_rows(lo, hi)
        return InputCells(H[None], g[None], np.zeros((1, m)), np.zeros(1))
    if bound == "paper":
        Hs, gs, ws = [], [], []
        for signs in itertools.product((1.0, -1.0), repeat=m):
            s = np.array(signs)
            clo = np.where(s > 0, np.maximum(lo, 0.0), lo)
            chi = np.where(s > 0, hi, np.minimum(hi, 0.0))
            if np.any(chi < clo):
                continue
            H, g = _box_rows(clo, chi)
            Hs.append(H)
            gs.append(g)
            ws.append(s)
        return InputCells(np.stack(Hs), np.stack(gs), np.stack(ws), np.zeros(len(ws)))
    if bound != "l2":
        raise ValueError(f"input_cells: bound must be 'l2', 'paper' or 'none', got {bound!r}")
    if cells_per_axis < 1:
        raise ValueError(f"input_cells: cells_per_axis must be >= 1, got {cells_per_axis}")
    K = cells_per_axis
    step = (hi - lo) / K
    Hs, gs, ws, as_ = [], [], [], []
    for idx in itertools.product(range(K), repeat=m):
        clo = lo + np.array(idx) * step
        _kuhn_l2_cells(clo, clo + step, step, Hs, gs, ws, as_)
    return InputCells(np.stack(Hs), np.stack(gs), np.stack(ws), np.array(as_))


def _kuhn_l2_cells(clo, chi, step, Hs, gs, ws, as_) -> None:
    """Append the Kuhn simplices of the cell ``[clo, chi]`` (sides ``step``) with the affine interpolant of
    ``||u||_2`` at their vertices (see :func:`input_cells`)."""
    m = clo.shape[0]
    corners = np.where(vertex_bits(m) == 1, chi, clo)  # (2^m, m)
    for perm in kuhn_permutations(m):
        verts = corners[list(kuhn_simplex_vertices(m, perm))]  # (m+1, m)
        # H-representation: y_p0 <= 1, y_p(k+1) <= y_pk, y_p(m-1) >= 0 in cell coordinates y.
        H = np.zeros((m + 1, m))
        g = np.zeros(m + 1)
        H[0, perm[0]] = 1.0
        g[0] = chi[perm[0]]
        for r in range(m - 1):
            a_, b_ = perm[r + 1], perm[r]
            H[r + 1, a_] = 1.0 / step[a_]
            H[r + 1, b_] = -1.0 / step[b_]
            g[r + 1] = clo[a_] / step[a_] - clo[b_] / step[b_]
        H[m, perm[-1]] = -1.0
        g[m] = -clo[perm[-1]]
        wa = np.linalg.solve(np.hstack([verts, np.ones((m + 1, 1))]), np.linalg.norm(verts, axis=1))
        Hs.append(H)
        gs.append(g)
        ws.append(wa[:m])
        as_.append(wa[m])


def input_cells_about_origin(input_box: Box) -> InputCells:
    """``bound="l2"`` cells of an input box split at the origin along every axis that crosses it.

    For an input box that is not symmetric (e.g. shifted so that the origin is the input a model was
    identified at, docs/ARCHITECTURE.md §4.4), the uniform grid of :func:`input_cells` would not have
    the origin as a grid point and would overestimate ``||u||_2`` near it by up to half a cell; here the
    interpolant is exact at the origin and along every edge through it.
    """
    lo, hi = input_box.lo, input_box.hi
    breaks = [[lo[i], 0.0, hi[i]] if lo[i] < 0.0 < hi[i] else [lo[i], hi[i]] for i in range(lo.shape[0])]
    Hs, gs, ws, as_ = [], [], [], []
    for idx in itertools.product(*[range(len(b) - 1) for b in breaks]):
        clo = np.array([breaks[i][j] for i, j in enumerate(idx)])
        chi = np.array([breaks[i][j + 1] for i, j in enumerate(idx)])
        _kuhn_l2_cells(clo, chi, chi - clo, Hs, gs, ws, as_)
    return InputCells(np.stack(Hs), np.stack(gs), np.stack(ws), np.array(as_))


def input_norm_max(input_box: Box) -> float:
    """``max ||u||_2`` over the input box (attained at a vertex), in input units."""
    return float(np.max(np.linalg.norm(input_box.vertices, axis=1)))


def tile_remainder(tiles_lo, tiles_hi, x_ref, input_box: Box, L_df: float, L_g: float) -> np.ndarray:
    """(T,) bound on ``|true xdot - affine model|`` in each tile (docs/ARCHITECTURE.md §9.3), m/s.

    :func:`models.within_tile_remainder` with the radius ``max_j ||v_j - x_ref||`` (the tile's
    half-diagonal when ``x_ref`` is its centre) and the input box's largest norm. Valid when the
    model is the linearisation of the truth at ``x_ref``.
    """
    lo, hi, x_ref = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (tiles_lo, tiles_hi, x_ref))
    verts = _tile_vertices(lo, hi)
    radius = np.max(np.linalg.norm(verts - x_ref[:, None, :], axis=-1), axis=1)
    u_max = input_norm_max(input_box)
    return np.array([within_tile_remainder(L_df, L_g, float(r), u_max) for r in radius])


# --------------------------------------------------------------------------------------------
# Vertex problems
# --------------------------------------------------------------------------------------------


def _tile_vertices(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    bits = vertex_bits(lo.shape[1]).astype(bool)
    return np.where(bits[None], hi[:, None, :], lo[:, None, :])  # (T, 2^n, n)


@cache
def _facet_structure(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exit axis/sign of each facet e and, per vertex j, its n-1 side facets' axes/signs.

    Returns ``exit_axis`` (2n,), ``exit_sign`` (2n,) (outward normal ``n_e = sign e_axis``),
    ``side_axis`` (2n, n-1) (the axes other than e's) and ``side_sign`` (2n, 2^n, n-1) (outward
    normal sign of the facet of ``W_j`` on that axis: + if vertex j is on the upper face).
    """
    bits = vertex_bits(n)
    exit_axis = np.arange(2 * n) // 2
    exit_sign = np.where(np.arange(2 * n) % 2 == 1, 1.0, -1.0)
    side_axis = np.array([[d for d in range(n) if d != e // 2] for e in range(2 * n)],
                         dtype=np.intp).reshape(2 * n, n - 1)
    side_sign = np.zeros((2 * n, 2**n, n - 1))
    for e in range(2 * n):
        side_sign[e] = np.where(bits[:, side_axis[e]] == 1, 1.0, -1.0)
    return exit_axis, exit_sign, side_axis, side_sign


def _check_tiles(tiles_lo, tiles_hi, models: ModelBatch) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(tiles_lo, dtype=float)
    hi = np.asarray(tiles_hi, dtype=float)
    if lo.ndim != 2 or lo.shape != hi.shape:
        raise ShapeError(f"tiles_lo/tiles_hi: expected equal (T, n) shapes, got {lo.shape} and {hi.shape}")
    if lo.shape != (models.T, models.n):
        raise ShapeError(f"tiles_lo: expected ({models.T}, {models.n}) to match the models, got {lo.shape}")
    if np.any(hi <= lo):
        raise ValueError("tiles: every tiles_hi must exceed tiles_lo")
    return lo, hi


def _per_tile(value, T: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(T, float(arr))
    if arr.shape != (T,):
        raise ShapeError(f"{name}: expected a scalar or shape ({T},), got {arr.shape}")
    return arr.copy()


def robust_facet_reachability(tiles_lo, tiles_hi, centers: ModelBatch, eps, input_box: Box, *,
                              sense: str = "certify", bound: str = "l2",
                              cells_per_axis: int = DEFAULT_CELLS_PER_AXIS,
                              exit_margin=0.05, side_margin=0.05, remainder=0.0,
                              rule: str = DEFAULT_RULE, gamma: float = DEFAULT_GAMMA,
                              robust_fraction: float = DEFAULT_ROBUST_FRACTION,
                              controls: bool = True, eps_origin=None, facet_mask=None,
                              cells: InputCells | None = None) -> FacetReachability:
    """Vertex conditions for every model in Theta (``sense="certify"``) or for some model, row by row
    (``sense="expand"``, the paper's expanded set, eq. nonreachableCondition), for all tiles/facets.

    ``centers`` are the balls' centre models, ``eps`` (T, 3) or (3,) the radii
    ``(eps_A, eps_B, eps_c)`` (zeros: the known-model conditions). Row ``i`` of vertex ``j`` uses the
    worst (certify) or best (expand) case ``n_i^T(A w_j + B u + c) +/- (eps_A ||w_j|| + eps_B ||u||_2 +
    eps_c)``, ``w_j = v_j - x_ref`` (paper eqs. reachableCondition / nonreachableCondition in the
    centred form); ``||u||_2`` is bounded by the cells' ``ell`` (``bound``, see :func:`input_cells`),
    which keeps both senses sound. ``exit_margin``/``side_margin``/``remainder``: scalars or (T,).
    ``controls=False`` skips stage 2 (feasibility and ``t*`` only). ``eps_origin`` (T, n): measure
    the ``eps_A`` term as ``||v_j - eps_origin||`` instead (zeros: the paper's intercept form, where
    the bound reads ``eps_A ||v_j|| + eps_c``). ``facet_mask`` (T, 2n) bool: solve only those
    facets (the others come back infeasible with NaN robustness). ``cells``: input cells to use
    when ``eps_B > 0`` (default :func:`input_cells` of ``input_box``; e.g.
    :func:`input_cells_about_origin`).
    """
    if sense not in ("certify", "expand"):
        raise ValueError(f"sense must be 'certify' or 'expand', got {sense!r}")
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    if not gamma > 0:
        raise ValueError(f"gamma must be positive, got {gamma}")
    if not 0.0 <= robust_fraction <= 1.0:
        raise ValueError(f"robust_fraction must be in [0, 1], got {robust_fraction}")
    lo, hi = _check_tiles(tiles_lo, tiles_hi, centers)
    T, n, m = centers.T, centers.n, centers.m
    if input_box.n != m:
        raise ShapeError(f"input_box: expected dimension m={m} (columns of B), got {input_box.n}")
    eps = np.asarray(eps, dtype=float)
    if eps.shape not in ((3,), (T, 3)):
        raise ShapeError(f"eps: expected (3,) or ({T}, 3), got {eps.shape}")
    eps = np.broadcast_to(eps, (T, 3))
    if np.any(eps < 0):
        raise ValueError("eps: radii must be non-negative")
    e_m = _per_tile(exit_margin, T, "exit_margin")
    s_m = _per_tile(side_margin, T, "side_margin")
    rem = _per_tile(remainder, T, "remainder")
    mask = np.ones((T, 2 * n), dtype=bool) if facet_mask is None else np.asarray(facet_mask, dtype=bool)
    if mask.shape != (T, 2 * n):
        raise ShapeError(f"facet_mask: expected ({T}, {2 * n}), got {mask.shape}")
    kappa = 1.0 if sense == "certify" else -1.0
    robust = bool(np.any(eps[:, 1] > 0))
    if cells is None or not robust:
        cells = input_cells(input_box, bound if robust else "none", cells_per_axis)
    S, q = cells.S, cells.H.shape[1]

    verts = _tile_vertices(lo, hi)  # (T, V, n)
    V = verts.shape[1]
    w = verts - centers.x_ref[:, None, :]
    drift = np.einsum("tab,tvb->tva", centers.A, w) + centers.c[:, None, :]  # (T, V, n)
    # Worst/best-case offset without the u term, (T, V).
    w_eps = w if eps_origin is None else verts - np.broadcast_to(np.asarray(eps_origin, dtype=float), (T, n))[:, None]
    off = kappa * (eps[:, 0:1] * np.linalg.norm(w_eps, axis=-1) + eps[:, 2:3])
    exit_axis, exit_sign, side_axis, side_sign = _facet_structure(n)
    E = 2 * n

    # Exit row coefficient on u and constant, per (T, E, V): slack_e = ce0 + ceu . u - kappa eps_B ell(u).
    ce0 = exit_sign[None, :, None] * drift[:, :, exit_axis].transpose(0, 2, 1) - off[:, None, :] \
        - (e_m + rem)[:, None, None]
    ceu = exit_sign[None, :, None] * centers.B[:, exit_axis, :]  # (T, E, m)
    # Side rows: slack_i = cs0 + csu . u - kappa eps_B ell(u) with cs0 (T, E, V, n-1), csu (T, E, V, n-1, m).
    d_side = drift[:, :, side_axis]  # (T, V, E, n-1)
    cs0 = -side_sign[None] * d_side.transpose(0, 2, 1, 3) - off[:, None, :, None] \
        - (s_m + rem)[:, None, None, None]
    csu = -side_sign[None, :, :, :, None] * centers.B[:, side_axis, :][:, :, None, :, :]
    # Cell terms: ell_s(u) = a_s + w_s . u, multiplied by kappa eps_B.
    kb = kappa * eps[:, 1]  # (T,)
    cell_w = kb[:, None, None] * cells.w[None]  # (T, S, m)
    cell_a = kb[:, None] * cells.a[None]  # (T, S)

    shape = (T, E, V, S)
    # Stage 1: z = (u, t), rows: exit (1), sides (n-1), cell (q). Row form G z <= h.
    M = 1 + (n - 1) + q
    G = np.zeros((*shape, M, m + 1))
    h = np.zeros((*shape, M))
    # exit: -(ceu - cell_w) u + t <= ce0 - cell_a
    G[..., 0, :m] = -(ceu[:, :, None, None, :] - cell_w[:, None, None, :, :])
    G[..., 0, m] = 1.0
    h[..., 0] = ce0[..., None] - cell_a[:, None, None, :]
    if n > 1:
        G[..., 1:n, :m] = -(csu[:, :, :, None] - cell_w[:, None, None, :, None, :])
        G[..., 1:n, m] = gamma
        h[..., 1:n] = cs0[:, :, :, None, :] - cell_a[:, None, None, :, None]
    G[..., n:, :m] = cells.H[None, None, None]
    h[..., n:] = cells.g[None, None, None]
    obj1 = np.zeros(m + 1)
    obj1[m] = 1.0
    sel1 = np.broadcast_to(mask[:, :, None, None], shape).ravel()
    t_cell = np.full(sel1.shape, -np.inf)
    z1 = np.full((sel1.size, m + 1), np.nan)
    t_cell[sel1], z1[sel1] = batched_lp_max(obj1, G.reshape(-1, M, m + 1)[sel1], h.reshape(-1, M)[sel1])
    t_cell = t_cell.reshape(shape)
    z1 = z1.reshape(*shape, m + 1)
    best_cell = np.argmax(t_cell, axis=-1)
    t_star = np.take_along_axis(t_cell, best_cell[..., None], axis=-1)[..., 0]  # (T, E, V)
    t_star[~mask] = np.nan
    u1 = np.take_along_axis(z1, best_cell[..., None, None], axis=-2)[..., 0, :m]
    vertex_ok = t_star >= -TOL
    feasible = np.all(vertex_ok, axis=-1)

    if controls:
        # Stage 2: z = u; exit slack >= t_req, side slack >= gamma_req t_req; maximise exit slack.
        if rule == "balanced":
            t_req = robust_fraction * np.maximum(t_star - TOL * (1.0 + np.abs(t_star)), 0.0)
            side_req = gamma * t_req
        else:
            t_req = np.zeros_like(t_star)
            side_req = t_req
        G2 = G[..., :m]
        h2 = h.copy()
        h2[..., 0] -= t_req[..., None]
        if n > 1:
            h2[..., 1:n] -= side_req[..., None, None]
        # Maximise the (ell-bounded) exit slack h[..., 0] - G[..., 0, :m] u, compared across cells;
        # only for facets feasible at every vertex.
        sel = np.repeat(np.broadcast_to(feasible[:, :, None], (T, E, V)).ravel(), S)
        G2f = G2.reshape(-1, M, m)[sel]
        val2 = np.full(sel.shape, -np.inf)
        u2 = np.full((sel.size, m), np.nan)
        val2[sel], u2[sel] = batched_lp_max(-G2f[:, 0, :], G2f, h2.reshape(-1, M)[sel])
        val2 = val2.reshape(shape) + h[..., 0]
        u2 = u2.reshape(*shape, m)
        best2 = np.argmax(val2, axis=-1)
        ok2 = np.isfinite(np.take_along_axis(val2, best2[..., None], axis=-1)[..., 0])
        u_sel = np.take_along_axis(u2, best2[..., None, None], axis=-2)[..., 0, :]
        u = np.where(ok2[..., None], u_sel, u1)
    else:
        u = u1
    u = np.where(feasible[:, :, None, None], u, np.nan)

    # Exact (not ell-bounded) worst/best-case exit speed and side slack at the chosen controls.
    unorm = np.linalg.norm(u, axis=-1)  # (T, E, V)
    offu = off[:, None, :] + kb[:, None, None] * unorm
    vel = drift[:, None, :, :] + np.einsum("tam,tevm->teva", centers.B, u)  # (T, E, V, n)
    exit_speed = exit_sign[None, :, None] * np.take_along_axis(
        vel, np.broadcast_to(exit_axis[None, :, None, None], (T, E, V, 1)), axis=-1)[..., 0] - offu
    c1 = np.min(exit_speed, axis=-1)
    if n > 1:
        vs = np.take_along_axis(vel, np.broadcast_to(side_axis[None, :, None, :], (T, E, V, n - 1)), axis=-1)
        side = -side_sign[None] * vs - offu[..., None]
        side_min = np.min(side, axis=(-1, -2))
    else:
        side_min = np.full((T, E), np.inf)
    c1 = np.where(feasible, c1, np.nan)
    side_min = np.where(feasible, side_min, np.nan)
    return FacetReachability(feasible=feasible, vertex_controls=u, vertex_robustness=t_star,
                             exit_speed_min=c1, side_slack_min=side_min, remainder=rem,
                             exit_margin=float(np.max(e_m)), side_margin=float(np.max(s_m)), rule=rule)


def facet_reachability(tiles_lo, tiles_hi, models: ModelBatch, input_box: Box, *, exit_margin=0.05,
                       side_margin=0.05, remainder=0.0, rule: str = DEFAULT_RULE,
                       gamma: float = DEFAULT_GAMMA, robust_fraction: float = DEFAULT_ROBUST_FRACTION,
                       ) -> FacetReachability:
    """Known-model facet reachability of T box tiles (paper eqs. reachOriginal1-4), all facets at once.

    ``tiles_lo``/``tiles_hi`` (T, n); ``models`` one affine model per tile; ``input_box`` the input
    set (m-dim box). Enforces ``n_e^T xdot_j >= exit_margin + remainder`` at every vertex and
    ``n_i^T xdot_j <= -(side_margin + remainder)`` on the side facets of ``W_j``; margins and
    remainder are scalars or (T,) in m/s. ``exit_margin`` must be positive (strict '>').
    See the module docstring for ``rule`` and ``gamma``.
    """
    if not np.all(np.asarray(exit_margin, dtype=float) > 0):
        raise ValueError(f"exit_margin must be positive (strict '>' of eq. reachOriginal1), got {exit_margin}")
    if np.any(np.asarray(side_margin, dtype=float) < 0) or np.any(np.asarray(remainder, dtype=float) < 0):
        raise ValueError("side_margin and remainder must be non-negative")
    return robust_facet_reachability(tiles_lo, tiles_hi, models, np.zeros(3), input_box, sense="certify",
                                     exit_margin=exit_margin, side_margin=side_margin, remainder=remainder,
                                     rule=rule, gamma=gamma, robust_fraction=robust_fraction)


def tile_facet_reachability(box: Box, model: AffineModel, input_box: Box, *, lipschitz=None,
                            **kwargs) -> FacetReachability:
    """:func:`facet_reachability` for one tile (result arrays keep a leading axis of length 1).

    ``lipschitz=(L_df, L_g)`` adds :func:`tile_remainder` (valid when ``model`` is the local
    linearisation of the truth about ``model.x_ref``).
    """
    if box.n != model.n:
        raise ShapeError(f"box has dimension {box.n} but the model has n={model.n}")
    batch = ModelBatch.from_models([model])
    if lipschitz is not None:
        kwargs["remainder"] = tile_remainder(box.lo[None], box.hi[None], model.x_ref[None], input_box,
                                             *lipschitz)
    return facet_reachability(box.lo[None], box.hi[None], batch, input_box, **kwargs)


def model_set_batch(sets: list[ModelSet]) -> tuple[ModelBatch, np.ndarray]:
    """``(centres, eps (T, 3))`` from a sequence of :class:`ModelSet`."""
    sets = list(sets)
    return (ModelBatch.from_models([s.center for s in sets]),
            np.array([[s.eps_A, s.eps_B, s.eps_c] for s in sets], dtype=float).reshape(-1, 3))
