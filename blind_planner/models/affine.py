"""Local affine models and the Lipschitz uncertainty sets around them.

A local model is written about a reference point ``x_ref`` (normally its tile's centre):

    xdot = A (x - x_ref) + B u + c                                   (paper eq. approximateDynamics)

so ``c`` is the drift *at the tile centre*, not the intercept at the origin. docs/ARCHITECTURE.md §9.2: the
paper's intercept form makes eps_c grow with ||x|| (the ``L_df d ||x_l'||`` term); the centred form
gives ``eps_c = 1/2 L_df d^2`` (see :func:`lipschitz_radii`). ``mode="paper"`` keeps the paper's
bound for comparison.

Shapes: ``A`` (n, n), ``B`` (n, m), ``c`` (n,), ``x_ref`` (n,). Units for the case study: metres,
seconds, velocity commands in m/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from blind_planner.errors import ShapeError

#: The arrays of an affine model (and of a batch of them), in constructor order.
AFFINE_FIELDS = ("A", "B", "c", "x_ref")


def affine_arrays(owner: str, A, B, c, x_ref, batched: bool = False) -> tuple[np.ndarray, ...]:
    """``(A, B, c, x_ref)`` as float arrays, shapes checked: the one rule for a model and a batch.

    One model (``batched=False``): ``A`` (n, n), ``B`` (n, m), ``c`` (n,), ``x_ref`` (n,), with ``c``
    and ``x_ref`` flattened first. A batch (:class:`~blind_planner.reach.facet.ModelBatch`): the same
    with a leading axis T on all four. Raises ShapeError naming ``owner.<field>`` and both shapes.
    """
    # C-contiguous copies where needed: numpy's small matrix products take different summation paths
    # for strided views, so a model decoded from a message (contiguous) and the same model built in
    # process (possibly a transposed view) would otherwise give results that differ in the last bit.
    A, B, c, x_ref = (np.ascontiguousarray(v, dtype=float) for v in (A, B, c, x_ref))
    if not batched:
        c, x_ref = c.reshape(-1), x_ref.reshape(-1)
    elif c.ndim != 2:
        raise ShapeError(f"{owner}.c: expected (T, n), got {c.shape}")
    lead, n = c.shape[:-1], c.shape[-1]

    def expected(*dims) -> str:
        parts = [str(d) for d in (*lead, *dims)]
        return f"({parts[0]},)" if len(parts) == 1 else f"({', '.join(parts)})"

    if A.shape != (*lead, n, n):
        raise ShapeError(f"{owner}.A: expected {expected(n, n)}, got {A.shape}")
    if B.ndim != len(lead) + 2 or B.shape[:-1] != (*lead, n):
        raise ShapeError(f"{owner}.B: expected {expected(n, 'm')}, got {B.shape}")
    if x_ref.shape != (*lead, n):
        raise ShapeError(f"{owner}.x_ref: expected {expected(n)}, got {x_ref.shape}")
    return A, B, c, x_ref


@dataclass(frozen=True)
class AffineModel:
    """``xdot = A (x - x_ref) + B u + c``."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    x_ref: np.ndarray

    def __post_init__(self) -> None:
        for name, value in zip(AFFINE_FIELDS, affine_arrays("AffineModel", self.A, self.B, self.c, self.x_ref)):
            object.__setattr__(self, name, value)

    @property
    def n(self) -> int:
        return self.c.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    def drift(self, x) -> np.ndarray:
        """``A (x - x_ref) + c`` for ``x`` of shape ``(..., n)``."""
        x = np.asarray(x, dtype=float)
        return (x - self.x_ref) @ self.A.T + self.c

    def velocity(self, x, u) -> np.ndarray:
        """``xdot`` for ``x`` ``(..., n)`` and ``u`` ``(..., m)``."""
        return self.drift(x) + np.asarray(u, dtype=float) @ self.B.T

    def recentered(self, x_ref) -> AffineModel:
        """The same affine map written about another reference point."""
        x_ref = np.asarray(x_ref, dtype=float)
        return AffineModel(self.A, self.B, self.drift(x_ref), x_ref)

    def intercept_form(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, c0)`` with ``xdot = A x + B u + c0`` (the paper's form)."""
        return self.A, self.B, self.c - self.A @ self.x_ref

    def to_dict(self) -> dict:
        return {"A": self.A.tolist(), "B": self.B.tolist(), "c": self.c.tolist(), "x_ref": self.x_ref.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> AffineModel:
        return cls(np.array(d["A"]), np.array(d["B"]), np.array(d["c"]), np.array(d["x_ref"]))


@dataclass(frozen=True)
class ModelSet:
    """Theta: product of Frobenius balls around ``center`` (paper section IV-A).

    ``{(A, B, c): ||A - A*|| <= eps_A, ||B - B*|| <= eps_B, ||c - c*|| <= eps_c}`` with
    ``(A*, B*, c*)`` the centre model's matrices, all about the same ``x_ref``.
    """

    center: AffineModel
    eps_A: float
    eps_B: float
    eps_c: float
    #: Monte-Carlo law over Theta (docs/ARCHITECTURE.md §4.7 "Sampling Theta"): empty, uniform over the
    #: set (its volume measure, the paper's); else every sampled model lies at a fraction ``q`` of each
    #: radius from the centre, ``q`` drawn from these values (``risk.theta_sampling: empirical``). The
    #: law weighs models for the exit probabilities and times; it never changes what Theta certifies.
    #: Not part of ``to_dict`` (a sampling choice, not part of the set).
    radius_law: tuple[float, ...] = ()
    #: With ``risk.theta_sampling: operating_point``, a
    #: :class:`~blind_planner.models.prediction_error.OperatingPointLaw`: samples keep the reference's
    #: velocity at its operating input pinned and carry the cross-tile correction; None otherwise. Also a
    #: sampling choice, not part of ``to_dict``.
    operating_law: object | None = None

    def to_dict(self) -> dict:
        return {"center": self.center.to_dict(), "eps_A": self.eps_A, "eps_B": self.eps_B, "eps_c": self.eps_c}

    @classmethod
    def from_dict(cls, d: dict) -> ModelSet:
        return cls(AffineModel.from_dict(d["center"]), float(d["eps_A"]), float(d["eps_B"]), float(d["eps_c"]))


def lipschitz_radii(
    L_df: float, L_g: float, x_from, x_to, mode: str = "centered"
) -> tuple[float, float, float]:
    """``(eps_A, eps_B, eps_c)`` between models identified at ``x_from`` and predicted at ``x_to``.

    Paper eq. dynamicsBounds: ``eps_A = L_df d``, ``eps_B = L_g d`` with ``d = ||x_to - x_from||``.
    ``mode="paper"``: ``eps_c = 1/2 L_df d^2 + L_df d ||x_to||`` (intercept form).
    ``mode="centered"`` (default, docs/ARCHITECTURE.md §9.2): ``eps_c = 1/2 L_df d^2``, valid for the centred
    form when the predicted centre drift is ``c_from + A_from (x_to - x_from)``.
    """
    x_from = np.asarray(x_from, dtype=float)
    x_to = np.asarray(x_to, dtype=float)
    d = float(np.linalg.norm(x_to - x_from))
    eps_A = L_df * d
    eps_B = L_g * d
    if mode == "centered":
        eps_c = 0.5 * L_df * d * d
    elif mode == "paper":
        eps_c = 0.5 * L_df * d * d + L_df * d * float(np.linalg.norm(x_to))
    else:
        raise ValueError(f"lipschitz_radii: mode must be 'centered' or 'paper', got {mode!r}")
    return eps_A, eps_B, eps_c


def predicted_model_set(
    source: AffineModel, x_to, L_df: float, L_g: float, mode: str = "centered"
) -> ModelSet:
    """Theta for a tile centred at ``x_to`` predicted from the identified model ``source``."""
    eps = lipschitz_radii(L_df, L_g, source.x_ref, x_to, mode)
    return ModelSet(source.recentered(x_to), *eps)


def within_tile_remainder(L_df: float, L_g: float, half_diagonal: float, u_norm_max: float) -> float:
    """Bound on |true xdot - affine model| inside a tile (docs/ARCHITECTURE.md §9.3), in state units per second.

    Taylor remainder of f about the centre plus the variation of g over the tile times ||u||:
    ``1/2 L_df r^2 + L_g r ||u||_max`` with ``r`` the tile's half-diagonal.
    """
    r = half_diagonal
    return 0.5 * L_df * r * r + L_g * r * u_norm_max
