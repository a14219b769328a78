"""Edge weights of the tile graph (paper §III-C).

* Certified edges: the exit-time bound ``T <= (beta - alpha) / c_1`` with
  ``alpha = min_j n_e^T v_j``, ``beta = max_j n_e^T v_j`` and
  ``c_1 = min_j n_e^T (A v_j + B u_j + c)`` (the paper's formula lacks the parentheses, docs/ARCHITECTURE.md
  §9.1). For predicted tiles ``c_1`` is the worst case over Theta
  (:attr:`PredictedReachability.exit_speed_worst`); for a guarantee on the true dynamics subtract
  the within-tile remainder (:attr:`FacetReachability.exit_speed_guaranteed`). Seconds.
* Nominal crossing times (``reachability.edge_time: nominal``, docs/ARCHITECTURE.md §4.6): the time the
  identified model's closed loop under the chosen vertex controls takes from the centre of the facet
  opposite the exit facet to the exit facet (:func:`nominal_crossing_time`); an expectation like the blind
  tiles' rollout times, not a worst case. Seconds.
* Uncertain edges: ``w = C_u l_u / (1 + beta_u E[IG_e])`` with
  ``E[IG_e] = p_e sum_{e' in E(l')} H(e')``, ``E(l')`` the uncertain out-edges of the tile the edge
  reaches (all of them, the one leading back included), ``H`` the binary entropy in nats and
  ``p_e = 0.5`` without a prior (docs/ARCHITECTURE.md §4.6).

Edges are given as arrays ``edge_from``/``edge_to`` (E,) of tile indices so that non-uniform
partitions (one facet, several neighbours) are handled the same way.
"""

from __future__ import annotations

import numpy as np

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import unit_barycentric_weights, unit_normals, vertex_bits

#: Prior probability that an uncertain edge exists when nothing else is known (docs/ARCHITECTURE.md §4.6).
P_PRIOR = 0.5


def exit_extent(tiles_lo, tiles_hi) -> np.ndarray:
    """(T, 2n) ``beta - alpha = max_j n_e^T v_j - min_j n_e^T v_j`` per tile and exit facet (m)."""
    lo = np.atleast_2d(np.asarray(tiles_lo, dtype=float))
    hi = np.atleast_2d(np.asarray(tiles_hi, dtype=float))
    if lo.shape != hi.shape:
        raise ShapeError(f"tiles_lo/tiles_hi: shapes differ, {lo.shape} vs {hi.shape}")
    n = lo.shape[1]
    verts = np.where(vertex_bits(n).astype(bool)[None], hi[:, None, :], lo[:, None, :])  # (T, V, n)
    proj = np.einsum("kn,tvn->tkv", unit_normals(n), verts)
    return proj.max(axis=-1) - proj.min(axis=-1)


def time_bound(extent, exit_speed_min) -> np.ndarray:
    """``(beta - alpha) / c_1`` in s; ``inf`` where ``c_1`` is not positive or NaN (no certificate)."""
    extent = np.asarray(extent, dtype=float)
    c1 = np.asarray(exit_speed_min, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = extent / c1
    return np.where(np.isfinite(c1) & (c1 > 0), out, np.inf)


def certified_time_bound(tiles_lo, tiles_hi, exit_speed_min) -> np.ndarray:
    """(T, 2n) exit-time bound of every tile/facet from its ``c_1`` (T, 2n), paper §III-C."""
    return time_bound(exit_extent(tiles_lo, tiles_hi), exit_speed_min)


#: Progress steps (midpoint rule in the exit coordinate) of :func:`nominal_crossing_time`.
CROSSING_STEPS = 32


def nominal_crossing_time(tiles_lo, tiles_hi, A, B, c, x_ref, vertex_controls, steps: int = CROSSING_STEPS,
                          ) -> np.ndarray:
    """(T, 2n) time (s) the closed loop ``xdot = A (x - x_ref) + B u(x) + c`` takes from the centre of the
    facet opposite exit facet ``k`` to facet ``k``; ``u(x)`` interpolates ``vertex_controls`` (T, 2n, 2^n, m)
    on the Kuhn simplices (the reach law the controller plays, paper eq. controllerParameter).

    ``A`` (T, n, n), ``B`` (T, n, m), ``c`` (T, n), ``x_ref`` (T, n). Integrated with the midpoint rule in
    the exit coordinate ``s`` (0 at the opposite facet, 1 at the exit): ``dt/ds = w / (n_k . xdot)`` with
    ``w`` the tile's width along ``n_k``, and the other coordinates following ``dx/ds = xdot dt/ds``,
    clamped to the tile. ``inf`` where the controls are NaN (no certificate) or the exit speed is not
    positive on the way (the model cannot reach the facet from there). Exact for constant fields; for
    an affine field along the exit axis alone it converges to ``w ln(v_1/v_0) / (v_1 - v_0)`` (the
    speeds ``v_0``, ``v_1`` at the two facets), which the paper's bound ``w / min_j v_j`` exceeds.
    """
    lo = np.atleast_2d(np.asarray(tiles_lo, dtype=float))
    hi = np.atleast_2d(np.asarray(tiles_hi, dtype=float))
    U = np.asarray(vertex_controls, dtype=float)
    T, n = lo.shape
    E = 2 * n
    if U.shape[:3] != (T, E, 2**n):
        raise ShapeError(f"vertex_controls: expected shape ({T}, {E}, {2**n}, m), got {U.shape}")
    size = hi - lo
    axis = np.arange(E) // 2
    sign = np.where(np.arange(E) % 2 == 1, 1.0, -1.0)
    # pairs (tile, facet), flattened
    ti = np.repeat(np.arange(T), E)
    ax = np.tile(axis, T)
    sg = np.tile(sign, T)
    Up = U.reshape(T * E, 2**n, -1)
    ok = np.all(np.isfinite(Up), axis=(1, 2))
    Up = np.where(ok[:, None, None], Up, 0.0)
    y = np.full((T * E, n), 0.5)
    y[np.arange(T * E), ax] = np.where(sg > 0, 0.0, 1.0)
    sz = size[ti]
    width = sz[np.arange(T * E), ax]
    lo_p = lo[ti]
    A_p, B_p = np.asarray(A, float)[ti], np.asarray(B, float)[ti]
    offset = np.asarray(c, float)[ti] - np.einsum("pij,pj->pi", A_p, np.asarray(x_ref, float)[ti])

    def rate(yy):
        """(dy/ds, dt/ds) at unit coordinates ``yy``."""
        u = np.einsum("pv,pvm->pm", unit_barycentric_weights(yy), Up)
        xdot = np.einsum("pij,pj->pi", A_p, lo_p + yy * sz) + np.einsum("pij,pj->pi", B_p, u) + offset
        v = sg * xdot[np.arange(T * E), ax]
        with np.errstate(divide="ignore", invalid="ignore"):
            dtds = np.where(v > 0, width / v, np.inf)
            dyds = np.where(np.isfinite(dtds)[:, None], xdot * dtds[:, None] / sz, 0.0)
        return dyds, dtds

    ds = 1.0 / steps
    t = np.zeros(T * E)
    for _ in range(steps):
        dyds, _ = rate(y)
        mid = np.clip(y + 0.5 * ds * dyds, 0.0, 1.0)
        dyds_m, dtds_m = rate(mid)
        t = t + ds * dtds_m
        y = np.clip(y + ds * dyds_m, 0.0, 1.0)
    t = np.where(ok, t, np.inf)
    return t.reshape(T, E)


def binary_entropy(p) -> np.ndarray:
    """``H(p) = -(p ln p + (1 - p) ln(1 - p))`` in nats, with ``H(0) = H(1) = 0``."""
    p = np.asarray(p, dtype=float)
    if np.any((p < 0) | (p > 1)):
        raise ValueError("binary_entropy: probabilities must lie in [0, 1]")
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(np.where(p > 0, p * np.log(p), 0.0) + np.where(p < 1, (1 - p) * np.log1p(-p), 0.0))
    return h


def _edges(edge_from, edge_to, uncertain, p):
    a = np.asarray(edge_from, dtype=np.intp).reshape(-1)
    b = np.asarray(edge_to, dtype=np.intp).reshape(-1)
    unc = np.asarray(uncertain, dtype=bool).reshape(-1)
    if not (a.shape == b.shape == unc.shape):
        raise ShapeError(f"edge_from, edge_to, uncertain: expected equal (E,) shapes, got {a.shape}, {b.shape}, "
                         f"{unc.shape}")
    pe = np.broadcast_to(np.asarray(p, dtype=float), a.shape)
    return a, b, unc, pe


def expected_information_gain(edge_from, edge_to, uncertain, p=P_PRIOR) -> np.ndarray:
    """(E,) ``E[IG_e] = p_e * sum of H(p_e')`` over the uncertain out-edges ``e'`` of ``edge_to[e]`` (nats).

    ``uncertain`` (E,) bool marks the uncertain edges; ``p`` scalar or (E,) prior existence
    probabilities. Defined for every edge (callers use it for the uncertain ones).
    """
    a, b, unc, pe = _edges(edge_from, edge_to, uncertain, p)
    n_tiles = int(max(a.max(initial=-1), b.max(initial=-1))) + 1
    out_entropy = np.zeros(n_tiles)
    np.add.at(out_entropy, a[unc], binary_entropy(pe[unc]))
    return pe * out_entropy[b]


def uncertain_edge_weight(length, expected_ig, C_u: float, beta_u: float) -> np.ndarray:
    """``C_u l_u / (1 + beta_u E[IG])`` (paper eq. uncertainWeights); ``length`` in m."""
    if not (C_u > 0 and beta_u > 0):
        raise ValueError(f"C_u and beta_u must be positive, got C_u={C_u}, beta_u={beta_u}")
    return C_u * np.asarray(length, dtype=float) / (1.0 + beta_u * np.asarray(expected_ig, dtype=float))


def uncertain_edge_weights(edge_from, edge_to, uncertain, length, C_u: float, beta_u: float,
                           p=P_PRIOR) -> np.ndarray:
    """(E,) exploratory weights of the uncertain edges (NaN on the others).

    ``length`` (E,) or scalar: ``l_u``, the source cell's length along the transition direction.
    """
    a, b, unc, pe = _edges(edge_from, edge_to, uncertain, p)
    w = uncertain_edge_weight(np.broadcast_to(np.asarray(length, dtype=float), a.shape),
                              expected_information_gain(a, b, unc, pe), C_u, beta_u)
    return np.where(unc, w, np.nan)
