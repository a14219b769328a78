"""Predicted facet reachability of unidentified tiles (paper §III-A; docs/ARCHITECTURE.md §4.5, §9.2, §9.4).

For a tile with model set Theta (Frobenius balls about a centre model written about the tile's
centre, :func:`models.predicted_model_set`), each facet gets a label:

* ``CERTIFIED``: the vertex conditions (eqs. reachOriginal1-4, with margins) hold for *every* model
  in Theta with one set of vertex controls (paper eq. reachableCondition). The worst case of
  ``n_i^T (dA w + dB u + dc)`` over the balls is ``||n_i|| (eps_A ||w|| + eps_B ||u||_2 + eps_c)``
  (exact for Frobenius balls), ``w = v_j - x_ref``.
* ``EXCLUDED``: the expanded set (eq. nonreachableCondition; each row may pick its own model) is
  infeasible, so no model in Theta admits vertex controls, even with zero margins (the closure
  ``exit >= 0, side <= 0`` of the strict conditions is tested, which is conservative).
* ``UNCERTAIN`` otherwise.

``mode`` (``bound`` in the lower-level functions) chooses how the input norm enters (docs/ARCHITECTURE.md §9.4):

* ``"l2"`` (default): ``eps_B ||u||_2``, consistent with the blind-tile volume maximisation.
  ``||u||_2`` is not linear; it is replaced by a piecewise-affine *upper* bound (affine
  interpolation on the Kuhn simplices of a grid over the input box,
  :func:`reachability.input_cells`), which keeps both labels sound: the certified set shrinks and
  the expanded set grows.
* ``"paper"``: the paper's sign configurations, ``eps_B ||n|| sgn(u)^T u = eps_B ||u||_1`` on each
  orthant (2^m cells), kept for comparison.

References (docs/ARCHITECTURE.md §4.5): ``"nearest"`` builds Theta from the nearest identified tile;
``"intersection"`` uses every identified tile: the truth lies in all their Thetas, so a facet is
certified if certified under *any* single reference and excluded if excluded under any (references
are visited nearest first; a decided facet is not tested again).

The paper's §III-C rule that a transition through an exit facet larger than the neighbour's entry
facet is uncertain is :func:`facet_larger_than_entry` / the ``larger_than_entry`` argument.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box
from blind_planner.reach.facet import (
    DEFAULT_CELLS_PER_AXIS,
    DEFAULT_GAMMA,
    DEFAULT_ROBUST_FRACTION,
    DEFAULT_RULE,
    TOL,
    FacetReachability,
    ModelBatch,
    robust_facet_reachability,
)

CERTIFIED = 1
UNCERTAIN = 0
EXCLUDED = -1

REFERENCES = ("nearest", "intersection")
#: Identified references the intersection visits, nearest first (docs/ARCHITECTURE.md §4.5): on the case
#: study no label was gained beyond the 4 nearest, and each extra rank costs a pass over the undecided facets.
MAX_REFERENCES = 8


@dataclass(frozen=True)
class PredictedReachability:
    """Labels and certificates for T tiles x 2n facets.

    * ``labels`` (T, 2n) int8: CERTIFIED (1), UNCERTAIN (0), EXCLUDED (-1).
    * ``vertex_controls`` (T, 2n, 2^n, m): controls valid for every model of the certifying Theta
      (NaN unless certified before the entry-facet rule).
    * ``exit_speed_worst`` (T, 2n): worst case over that Theta of ``min_j n_e^T xdot_j`` (paper
      §III-C's c_1 for predicted tiles), m/s; NaN unless certified.
    * ``reference`` (T, 2n): index of the identified reference that certified / excluded (-1 if
      none; always the nearest under ``"nearest"``).
    * ``certified_any`` / ``excluded_any`` (T, 2n): the raw tests before the entry-facet rule.
    """

    labels: np.ndarray
    vertex_controls: np.ndarray
    exit_speed_worst: np.ndarray
    reference: np.ndarray
    certified_any: np.ndarray
    excluded_any: np.ndarray

    def counts(self) -> dict[str, int]:
        return {"certified": int(np.sum(self.labels == CERTIFIED)),
                "uncertain": int(np.sum(self.labels == UNCERTAIN)),
                "excluded": int(np.sum(self.labels == EXCLUDED))}


def facet_larger_than_entry(exit_facet_area, entry_facet_area, rtol: float = 1e-9) -> np.ndarray:
    """True where the exit facet is larger than the neighbour's entry facet (paper §III-C: uncertain).

    With a non-uniform partition a big tile's facet may border several smaller neighbours; reaching
    the facet does not say which neighbour is entered. Areas in m^(n-1), any broadcastable shapes.
    """
    a = np.asarray(exit_facet_area, dtype=float)
    b = np.asarray(entry_facet_area, dtype=float)
    return a > b * (1.0 + rtol)


def facet_areas(tiles_lo, tiles_hi) -> np.ndarray:
    """(T, 2n) (n-1)-volume of each facet of each box (facet order 2*axis + side)."""
    size = np.asarray(tiles_hi, dtype=float) - np.asarray(tiles_lo, dtype=float)
    T, n = size.shape
    areas = np.empty((T, 2 * n))
    for d in range(n):
        other = np.prod(np.delete(size, d, axis=1), axis=1)
        areas[:, 2 * d] = areas[:, 2 * d + 1] = other
    return areas


def predicted_model_sets(tiles_lo, tiles_hi, references: ModelBatch, L_df: float, L_g: float,
                         pairs=None, eps_mode: str = "centered",
                         prediction_error: tuple[float, float] = (0.0, 0.0)) -> tuple[ModelBatch, np.ndarray]:
    """Vectorised :func:`models.predicted_model_set` for (tile, reference) pairs.

    ``pairs`` (P, 2) int ``[tile, reference]`` (default: every tile with every reference, tile-major).
    The centre model is the reference recentred at the tile centre ``x_to``
    (``c~ = c + A (x_to - x_ref)``); radii (paper eq. dynamicsBounds): ``eps_A = L_df d``,
    ``eps_B = L_g d``, ``eps_c = 1/2 L_df d^2`` (``eps_mode="centered"``, docs/ARCHITECTURE.md §9.2) or
    ``+ L_df d ||x_to||`` (``"paper"``), ``d = ||x_to - x_ref||``. ``prediction_error`` ``(e_0, e_A)``
    (m/s, 1/s): the identified references' cross-tile error beyond those radii
    (:class:`models.prediction_error.PredictionError`), added as for a blind tile's Theta (``e_A`` on
    ``eps_A``, ``e_0 + e_A d`` on ``eps_c``; docs/ARCHITECTURE.md §4.7, §4.9); zero is the paper's.
    Returns ``(centres, eps (P, 3))``.
    """
    lo = np.asarray(tiles_lo, dtype=float)
    hi = np.asarray(tiles_hi, dtype=float)
    centres = 0.5 * (lo + hi)
    T, R = lo.shape[0], references.T
    if pairs is None:
        pairs = np.stack(np.meshgrid(np.arange(T), np.arange(R), indexing="ij"), axis=-1).reshape(-1, 2)
    pairs = np.asarray(pairs, dtype=np.intp).reshape(-1, 2)
    ti, ri = pairs[:, 0], pairs[:, 1]
    x_to = centres[ti]
    delta = x_to - references.x_ref[ri]
    d = np.linalg.norm(delta, axis=1)
    c_new = references.c[ri] + np.einsum("pab,pb->pa", references.A[ri], delta)
    e_0, e_A = (float(v) for v in prediction_error)
    eps = np.stack([L_df * d + e_A, L_g * d, 0.5 * L_df * d * d + e_0 + e_A * d], axis=1)
    if eps_mode == "paper":
        eps[:, 2] += L_df * d * np.linalg.norm(x_to, axis=1)
    elif eps_mode != "centered":
        raise ValueError(f"eps_mode must be 'centered' or 'paper', got {eps_mode!r}")
    return ModelBatch(references.A[ri], references.B[ri], c_new, x_to), eps


def label_facets(tiles_lo, tiles_hi, centers: ModelBatch, eps, input_box: Box, *, bound: str = "l2",
                 cells_per_axis: int = DEFAULT_CELLS_PER_AXIS, exit_margin=0.05, side_margin=0.05, remainder=0.0,
                 rule: str = DEFAULT_RULE, gamma: float = DEFAULT_GAMMA,
                 robust_fraction: float = DEFAULT_ROBUST_FRACTION,
                 eps_origin=None, facet_mask=None) -> tuple[FacetReachability, np.ndarray]:
    """Exclude and certify under one Theta per row: returns ``(certificate, excluded (T, 2n))``.

    EXCLUDED: the expanded conditions with zero margins and no remainder are infeasible at some
    vertex (``t* < -TOL``). CERTIFIED (``certificate.feasible``): the robust conditions with the
    margins and remainder hold, tested only where not excluded (and inside ``facet_mask``).
    """
    T = np.asarray(tiles_lo).shape[0]
    n = np.asarray(tiles_lo).shape[1]
    mask = np.ones((T, 2 * n), dtype=bool) if facet_mask is None else np.asarray(facet_mask, dtype=bool)
    expand = robust_facet_reachability(tiles_lo, tiles_hi, centers, eps, input_box, sense="expand", bound=bound,
                                       cells_per_axis=cells_per_axis, exit_margin=0.0, side_margin=0.0,
                                       controls=False, eps_origin=eps_origin, facet_mask=mask)
    excluded = np.any(expand.vertex_robustness < -TOL, axis=-1)
    cert = robust_facet_reachability(tiles_lo, tiles_hi, centers, eps, input_box, sense="certify", bound=bound,
                                     cells_per_axis=cells_per_axis, exit_margin=exit_margin,
                                     side_margin=side_margin, remainder=remainder, rule=rule, gamma=gamma,
                                     robust_fraction=robust_fraction, eps_origin=eps_origin,
                                     facet_mask=mask & ~excluded)
    return cert, excluded


def predicted_reachability(tiles_lo, tiles_hi, references: ModelBatch, input_box: Box, L_df: float, L_g: float,
                           *, reference: str = "nearest", max_references: int | None = MAX_REFERENCES,
                           eps_mode: str = "centered", mode: str = "l2", larger_than_entry=None,
                           prediction_error: tuple[float, float] = (0.0, 0.0),
                           **kwargs) -> PredictedReachability:
    """Label every facet of T unidentified tiles from R identified models (paper §III-A).

    ``references``: identified models, each about its identification point ``x_ref`` (paper's
    ``x_l``; the tile's centre). ``reference``: ``"nearest"`` or ``"intersection"``. The
    intersection visits references in order of distance and tests each facet only while it is
    still undecided, so the certificate kept is the one of the *nearest certifying* reference;
    ``max_references`` caps how many are visited (None: all; on the case study no label was gained
    beyond the 4 nearest, and each extra rank costs a pass over the undecided facets).
    ``larger_than_entry`` (T, 2n) bool: demote
    CERTIFIED to UNCERTAIN there (paper §III-C). ``mode``: ``"l2"`` or ``"paper"`` (sign
    configurations, see the module docstring). ``eps_mode="paper"`` uses the paper's
    intercept-form radii and measures the ``eps_A`` term from the origin. ``prediction_error``
    ``(e_0, e_A)`` widens every predicted Theta (:func:`predicted_model_sets`). Other keyword arguments
    (margins, ``remainder`` per tile, ``rule``, ...) go to :func:`label_facets`.
    """
    if reference not in REFERENCES:
        raise ValueError(f"reference must be one of {REFERENCES}, got {reference!r}")
    lo = np.asarray(tiles_lo, dtype=float)
    hi = np.asarray(tiles_hi, dtype=float)
    if lo.ndim != 2 or lo.shape != hi.shape or lo.shape[1] != references.n:
        raise ShapeError(f"tiles_lo/tiles_hi: expected (T, {references.n}), got {lo.shape} and {hi.shape}")
    T, n = lo.shape
    R, V, m = references.T, 2**n, references.m
    dist = np.linalg.norm(0.5 * (lo + hi)[:, None, :] - references.x_ref[None], axis=-1)  # (T, R)
    order = np.argsort(dist, axis=1, kind="stable")
    k = 1 if reference == "nearest" else (R if max_references is None else max(1, min(R, max_references)))
    rem = np.asarray(kwargs.pop("remainder", 0.0), dtype=float)
    if rem.ndim and rem.shape != (T,):
        raise ShapeError(f"remainder: expected a scalar or ({T},), got {rem.shape}")

    certified = np.zeros((T, 2 * n), dtype=bool)
    excluded = np.zeros((T, 2 * n), dtype=bool)
    ref_of = np.full((T, 2 * n), -1, dtype=np.intp)
    u = np.full((T, 2 * n, V, m), np.nan)
    c1 = np.full((T, 2 * n), np.nan)
    for rank in range(k):
        undecided = ~(certified | excluded)
        tiles = np.flatnonzero(undecided.any(axis=1))
        if tiles.size == 0:
            break
        refs = order[tiles, rank]
        centers, eps = predicted_model_sets(lo, hi, references, L_df, L_g, np.stack([tiles, refs], axis=1), eps_mode,
                                            prediction_error)
        eps_origin = np.zeros_like(centers.x_ref) if eps_mode == "paper" else None
        cert, excl = label_facets(lo[tiles], hi[tiles], centers, eps, input_box, bound=mode, eps_origin=eps_origin,
                                  facet_mask=undecided[tiles], remainder=rem[tiles] if rem.ndim else rem,
                                  **kwargs)
        new_c = cert.feasible & undecided[tiles]
        new_e = excl & undecided[tiles] & ~new_c
        tc, ec = np.nonzero(new_c)
        certified[tiles[tc], ec] = True
        ref_of[tiles[tc], ec] = refs[tc]
        u[tiles[tc], ec] = cert.vertex_controls[tc, ec]
        c1[tiles[tc], ec] = cert.exit_speed_min[tc, ec]
        te, ee = np.nonzero(new_e)
        excluded[tiles[te], ee] = True
        ref_of[tiles[te], ee] = refs[te]
    labels = np.zeros((T, 2 * n), dtype=np.int8)
    labels[certified] = CERTIFIED
    labels[excluded] = EXCLUDED
    if larger_than_entry is not None:
        larger = np.asarray(larger_than_entry, dtype=bool)
        if larger.shape != (T, 2 * n):
            raise ShapeError(f"larger_than_entry: expected ({T}, {2 * n}), got {larger.shape}")
        labels[certified & larger] = UNCERTAIN
    return PredictedReachability(labels=labels, vertex_controls=u, exit_speed_worst=c1, reference=ref_of,
                                 certified_any=certified, excluded_any=excluded)
