"""How far a model predicted from an identified tile can be from the truth: Theta inflation for
blind tiles (docs/ARCHITECTURE.md §4.7 "Theta from identified models").

Paper eq. dynamicsBounds gives radii that hold when the reference model is the *exact*
linearisation of the truth at its tile's centre. An identified model is not: its ``A`` is mostly the
ridge's (the data spread a few centimetres), so its drift error grows with the distance it is
predicted over (0.15 1/s in ``A`` and 0.06-0.08 m/s in ``c`` on the case study, docs/ARCHITECTURE.md
§4.7). Two terms are added to Theta:

* the **cross-tile prediction error** ``e(d) = e_0 + e_A d`` (m/s; :func:`cross_tile_prediction_error`):
  for every ordered pair of identified tiles ``(i, j)`` at distance ``d_ij``, the residual of
  predicting tile ``j``'s identified velocity from tile ``i``'s model, beyond what the Lipschitz
  constants allow (``1/2 L_df d^2 + L_g d ||u||``), at every vertex of the input box, per metre of
  ``d_ij``; ``e_A`` is the largest (``e_0 = 0``). Residual-based: it measures the identification
  error only along the directions identified tiles can check each other in, and is zero below two
  tiles, so it narrows the gap without closing it (docs/ARCHITECTURE.md §4.7 gives the measured
  containment);
* the **within-tile remainder** of the blind tile itself (docs/ARCHITECTURE.md §9.3):
  ``1/2 L_df r^2`` on ``c`` and ``L_g r`` on ``B`` with ``r`` its half-diagonal, since Theta's affine
  models stand for a nonlinear field over the whole tile.

:func:`inflated_model_set` applies both (and a noisy fit's own error bound) to a predicted Theta.

The same pairs say how much of such a bound the real error uses (``PredictionError.usage``: per
ordered pair and input, the ratio of the residual to ``L_g d ||u|| + 1/2 L_df d^2 + e_A d``, in [0, 1]);
:func:`radius_law` turns them into the Monte-Carlo law over Theta of ``risk.theta_sampling:
empirical`` (docs/ARCHITECTURE.md §4.7 "Sampling Theta"); :func:`operating_point_correction` and
:class:`OperatingPointLaw` add the pinned velocity and the first-order cross-tile correction of
``risk.theta_sampling: operating_point``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel, ModelSet


@dataclass(frozen=True)
class PredictionError:
    """``e(d) = e_0 + e_A d`` (m/s): velocity error of a model predicted ``d`` metres from its
    identified tile, beyond the Lipschitz bound; ``n_pairs`` ordered tile pairs measured it."""

    e_0: float = 0.0
    e_A: float = 0.0
    n_pairs: int = 0
    #: per ordered pair and input (``u = 0``, then the input box's vertices), the fraction of the bound
    #: ``L_g d ||u|| + 1/2 L_df d^2 + e(d)`` its residual uses, in pair order; empty below two models
    usage: tuple[float, ...] = field(default=(), compare=False)

    def at(self, distance: float) -> float:
        """``e_0 + e_A * distance`` (m/s)."""
        return float(self.e_0 + self.e_A * float(distance))

    def to_dict(self) -> dict:
        usage = np.asarray(self.usage, dtype=float)
        return {"e_0": float(self.e_0), "e_A": float(self.e_A), "n_pairs": int(self.n_pairs),
                "usage_median": float(np.median(usage)) if usage.size else None}


def _pair_residuals(source: AffineModel, target: AffineModel, L_df: float, L_g: float,
                    input_box: Box) -> tuple[np.ndarray, np.ndarray, float]:
    """``(residual, allowed, d)``: per input (``u = 0`` and the vertices of ``input_box``), the residual
    (m/s) of predicting ``target``'s velocity at its centre from ``source`` and the Lipschitz allowance
    ``1/2 L_df d^2 + L_g d ||u||``; ``d`` the distance of the centres (m)."""
    d_vec = np.asarray(target.x_ref, dtype=float) - np.asarray(source.x_ref, dtype=float)
    d = float(np.linalg.norm(d_vec))
    inputs = np.vstack([np.zeros(input_box.n), input_box.vertices])   # (K, m)
    predicted = source.A @ d_vec + inputs @ source.B.T + source.c     # (K, n)
    identified = inputs @ target.B.T + target.c
    residual = np.linalg.norm(identified - predicted, axis=1)
    allowed = 0.5 * L_df * d * d + L_g * d * np.linalg.norm(inputs, axis=1)
    return residual, allowed, d


def pair_excess(source: AffineModel, target: AffineModel, L_df: float, L_g: float, input_box: Box) -> float:
    """Largest residual (m/s) of predicting ``target``'s velocity at its centre from ``source``,
    beyond ``1/2 L_df d^2 + L_g d ||u||``, over the vertices of ``input_box`` and ``u = 0``."""
    residual, allowed, _ = _pair_residuals(source, target, L_df, L_g, input_box)
    return float(max(0.0, np.max(residual - allowed)))


def cross_tile_prediction_error(models: Mapping[int, AffineModel], L_df: float, L_g: float,
                                input_box: Box) -> PredictionError:
    """:class:`PredictionError` from every ordered pair of the identified ``models`` (tile id -> model
    about its centre): ``e_A = max_ij excess_ij / d_ij`` (the largest residual per metre, ``e_0 = 0``),
    the envelope through the origin, which keeps every pair inside it and, unlike a fitted intercept,
    grows with the distances blind tiles are predicted over (further than neighbouring tiles). Zero
    with fewer than two models."""
    items = sorted(models.items())
    pairs = []
    for i, (_, src) in enumerate(items):
        for j, (_, dst) in enumerate(items):
            if i != j:
                residual, allowed, d = _pair_residuals(src, dst, L_df, L_g, input_box)
                if d > 0:
                    pairs.append((residual, allowed, d))
    e_A = max((max(0.0, float(np.max(r - a))) / d for r, a, d in pairs), default=0.0)
    usage = []
    for r, a, d in pairs:
        bound = a + e_A * d
        ratio = np.where(bound > 0, r / np.where(bound > 0, bound, 1.0), np.where(r > 0, 1.0, 0.0))
        usage.extend(float(v) for v in np.minimum(1.0, ratio))
    return PredictionError(0.0, e_A, len(pairs), tuple(usage))


#: Points of :func:`radius_law` (midpoint quantiles of the usage) and their rounding (fraction).
RADIUS_LAW_POINTS = 20
RADIUS_LAW_STEP = 0.01


def radius_law(error: PredictionError) -> tuple[float, ...]:
    """The Monte-Carlo law over Theta of ``risk.theta_sampling: empirical`` (docs/ARCHITECTURE.md §4.7
    "Sampling Theta"): the :data:`RADIUS_LAW_POINTS` midpoint quantiles of ``error.usage``, rounded up
    to :data:`RADIUS_LAW_STEP`, so that a model is drawn as far out in its blind tile's Theta as the
    identified tiles' errors reach in theirs. Empty (uniform sampling) below two identified tiles."""
    if not error.usage:
        return ()
    probs = (np.arange(RADIUS_LAW_POINTS) + 0.5) / RADIUS_LAW_POINTS
    q = np.quantile(np.asarray(error.usage, dtype=float), probs)
    return tuple(float(v) for v in np.clip(np.ceil(q / RADIUS_LAW_STEP - 1e-9) * RADIUS_LAW_STEP, 0.0, 1.0))


@dataclass(frozen=True)
class OperatingPointLaw:
    """The parts of the ``risk.theta_sampling: operating_point`` law over a blind tile's Theta beyond the
    radius law (docs/ARCHITECTURE.md §4.7 "Sampling Theta"; not in the paper).

    ``operating_input`` ``(m,)`` m/s: the mean input of the reference tile's fit, where its velocity
    ``B u + c`` is pinned, so a sampled ``B`` error ``dB`` moves ``c`` by ``-dB u_op`` with it;
    ``correction_A`` ``(n, n)`` 1/s and ``correction_c`` ``(n,)`` m/s: the first-order error of the
    reference's prediction that the other identified tiles show (:func:`operating_point_correction`),
    added to every sample (zeros below ``n + 1`` other tiles spanning the space)."""

    operating_input: np.ndarray
    correction_A: np.ndarray
    correction_c: np.ndarray

    def distance(self, other: OperatingPointLaw, eps_A: float, eps_B: float, eps_c: float) -> float:
        """How far the two laws' samples can move apart, as a fraction of Theta's radii: the largest of
        ``||dE|| / eps_A``, ``||d correction_c|| / eps_c`` and ``eps_B ||d u_op|| / eps_c``."""

        def share(value: float, radius: float) -> float:
            return float(value / radius) if radius > 0 else (0.0 if value == 0 else float("inf"))

        return max(share(float(np.linalg.norm(self.correction_A - other.correction_A)), eps_A),
                   share(float(np.linalg.norm(self.correction_c - other.correction_c)), eps_c),
                   share(eps_B * float(np.linalg.norm(self.operating_input - other.operating_input)), eps_c))


def operating_point_correction(models: Mapping[int, AffineModel], operating_inputs: Mapping[int, np.ndarray],
                               reference: int, x_to) -> tuple[np.ndarray, np.ndarray]:
    """``(E, E (x_to - x_i))``: the first-order error of predicting velocities from ``reference``'s model
    (tile ``i``, about its centre ``x_i``), measured on the other identified ``models``.

    For every other tile ``j`` (centre ``x_j``, operating input ``u_j``, zeros when unknown) the residual
    ``r_j = (c_j + B_j u_j) - (c_i + A_i (x_j - x_i) + B_i u_j)`` compares the two models where ``j``'s
    data pin its velocity; ``E`` ``(n, n)`` is the least-squares fit ``r_j ~ E (x_j - x_i)``. An
    identified ``A`` is mostly its ridge's (its data spread a few centimetres, §4.0), so the gradient
    of the field between tiles shows up here, not in ``A_i``. Zeros with fewer than ``n + 1`` other
    tiles or displacements that do not span the space (no check of the fit is then possible)."""
    ref = models[reference]
    n = ref.n
    others = [j for j in sorted(models) if j != reference]
    zero = (np.zeros((n, n)), np.zeros(n))
    if len(others) < n + 1:
        return zero
    D = np.array([models[j].x_ref - ref.x_ref for j in others])                      # (K, n)
    if np.linalg.matrix_rank(D) < n:
        return zero
    R = []
    for j in others:   # both models at j's centre and operating input
        x_j, u = models[j].x_ref, np.asarray(operating_inputs.get(j, np.zeros(ref.m)), dtype=float)
        R.append(models[j].velocity(x_j, u) - ref.velocity(x_j, u))
    E = np.linalg.lstsq(D, np.array(R), rcond=None)[0].T                             # (n, n)
    return E, E @ (np.asarray(x_to, dtype=float) - ref.x_ref)


def inflated_model_set(theta: ModelSet, box: Box, distance: float, error: PredictionError,
                       L_df: float, L_g: float, fit_radii: tuple[float, float] = (0.0, 0.0)) -> ModelSet:
    """Theta of a blind tile ``box`` predicted ``distance`` metres from its reference, inflated by the
    cross-tile prediction ``error``, the reference's own noisy-fit radii ``fit_radii = (eps_B, eps_c)``
    (:meth:`IdentificationError.radii`, zeros for a noise-free fit) and the tile's within-tile
    remainder; the centre is unchanged.

    ``eps_A += e_A``, ``eps_B += fit_eps_B + L_g r``, ``eps_c += e(distance) + fit_eps_c + 1/2 L_df r^2``
    with ``r`` the half-diagonal of ``box`` (the prediction error at a point ``w`` from the tile's
    centre is at most ``e_0 + e_A (distance + ||w||)``).
    """
    r = 0.5 * float(np.linalg.norm(np.asarray(box.hi) - np.asarray(box.lo)))
    eps_B_fit, eps_c_fit = (float(v) for v in fit_radii)
    return ModelSet(theta.center, float(theta.eps_A + error.e_A),
                    float(theta.eps_B + eps_B_fit + L_g * r),
                    float(theta.eps_c + error.at(distance) + eps_c_fit + 0.5 * L_df * r * r))


__all__ = ["OperatingPointLaw", "PredictionError", "cross_tile_prediction_error", "inflated_model_set",
           "operating_point_correction", "pair_excess", "radius_law"]
