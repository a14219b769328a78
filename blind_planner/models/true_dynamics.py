"""True control-affine dynamics ``xdot = f(x) + g(x) u`` (paper eq. dynamics).

Only the simulator and the tests that check against the truth use this module: the planner never
sees f or g. Expressions are parsed by :mod:`blind_planner.models.expressions` (a whitelisting walker
over Python's ``ast``; no string ever reaches sympy's parser or ``eval``), then compiled to
vectorised numpy functions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import sympy

from blind_planner.errors import ConfigError, ShapeError
from blind_planner.models.expressions import parse_expression

#: The paper's case study (section V, eq. dynamicsDrone).
CASE_STUDY_F = ["-0.5*sin(0.1*x1 - 0.2*x2) - 4.5", "-0.2*sin(0.3*x1 - 0.1*x2) - 4.5"]
CASE_STUDY_G = [["1 + 0.02*x1", "0.02*x2"], ["0.02*x1", "-1 + 0.02*x2"]]

#: Most grid points at which a scenario's dynamics are checked to be finite on the workspace.
FINITE_CHECK_POINTS = 1200

#: Named presets accepted by the scenario key ``dynamics``.
PRESETS = {
    "case_study": {"f": CASE_STUDY_F, "g": CASE_STUDY_G},
    "single_integrator_2d": {"f": ["0", "0"], "g": [["1", "0"], ["0", "1"]]},
}


@dataclass
class ControlAffineDynamics:
    """``xdot = f(x) + g(x) u`` with f, g compiled from sympy expressions.

    ``f(x)``: ``(..., n)`` -> ``(..., n)``; ``g(x)``: ``(..., n)`` -> ``(..., n, m)``.
    """

    f_exprs: list
    g_exprs: list
    n: int = field(init=False)
    m: int = field(init=False)

    def __post_init__(self) -> None:
        self.n = len(self.f_exprs)
        self.m = len(self.g_exprs[0]) if self.g_exprs else 0
        xs = sympy.symbols(f"x1:{self.n + 1}", real=True)
        self._xs = xs
        self._f = [sympy.lambdify(xs, e, "numpy") for e in self.f_exprs]
        self._g = [[sympy.lambdify(xs, e, "numpy") for e in row] for row in self.g_exprs]
        jac = sympy.Matrix(self.f_exprs).jacobian(sympy.Matrix(xs))
        self._df = [[sympy.lambdify(xs, jac[i, j], "numpy") for j in range(self.n)] for i in range(self.n)]

    @classmethod
    def from_spec(cls, spec, n: int, key_path: str = "dynamics") -> ControlAffineDynamics:
        """From a preset name or ``{f: [...], g: [[...], ...]}``; validates shapes against ``n``."""
        if isinstance(spec, str):
            if spec not in PRESETS:
                raise ConfigError(key_path, f"unknown preset {spec!r}; known: {sorted(PRESETS)}")
            spec = PRESETS[spec]
        if not isinstance(spec, dict) or set(spec) != {"f", "g"}:
            raise ConfigError(key_path, "expected a preset name or a mapping with exactly the keys f and g")
        f, g = spec["f"], spec["g"]
        if not isinstance(f, list) or len(f) != n:
            raise ConfigError(f"{key_path}.f", f"expected a list of {n} expressions (state dimension {n})")
        if not isinstance(g, list) or len(g) != n or not all(isinstance(r, list) for r in g):
            raise ConfigError(f"{key_path}.g", f"expected {n} rows (state dimension {n})")
        m = len(g[0])
        if m == 0 or any(len(r) != m for r in g):
            raise ConfigError(f"{key_path}.g", "rows must all have the same non-zero length m")
        f_exprs = [parse_expression(e, n, f"{key_path}.f[{i}]") for i, e in enumerate(f)]
        g_exprs = [[parse_expression(e, n, f"{key_path}.g[{i}][{j}]") for j, e in enumerate(r)]
                   for i, r in enumerate(g)]
        return cls(f_exprs, g_exprs)

    @classmethod
    def case_study(cls) -> ControlAffineDynamics:
        return cls.from_spec("case_study", 2)

    def _eval(self, fn: Callable, x: np.ndarray) -> np.ndarray:
        val = fn(*[x[..., i] for i in range(self.n)])
        return np.broadcast_to(np.asarray(val, dtype=float), x.shape[:-1])

    def _check(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape[-1] != self.n:
            raise ShapeError(f"dynamics: state must have last dimension {self.n}, got shape {x.shape}")
        return x

    def f(self, x) -> np.ndarray:
        x = self._check(x)
        return np.stack([self._eval(fn, x) for fn in self._f], axis=-1)

    def g(self, x) -> np.ndarray:
        x = self._check(x)
        return np.stack([np.stack([self._eval(fn, x) for fn in row], axis=-1) for row in self._g], axis=-2)

    def jacobian_f(self, x) -> np.ndarray:
        """``(..., n, n)`` gradient of f (the true A of the local linearisation, u-independent part)."""
        x = self._check(x)
        return np.stack([np.stack([self._eval(fn, x) for fn in row], axis=-1) for row in self._df], axis=-2)

    def velocity(self, x, u) -> np.ndarray:
        """``f(x) + g(x) u`` for ``x`` ``(..., n)``, ``u`` ``(..., m)``."""
        u = np.asarray(u, dtype=float)
        return self.f(x) + np.einsum("...ij,...j->...i", self.g(x), u)

    def first_nonfinite(self, workspace: np.ndarray, key_path: str = "dynamics") -> tuple[str, str] | None:
        """``(key path, reason)`` where f or g is not finite on a grid over ``workspace`` (``(n, 2)``), or None.

        A sampled check (grid of :data:`FINITE_CHECK_POINTS` points at most, corners included): it
        catches ``sqrt(x1 - 100)`` or ``1/(x1 - 0.5)`` on a workspace that contains such points on
        the grid before any process starts, not every singularity.
        """
        workspace = np.asarray(workspace, dtype=float)
        # 2^k + 1 points per axis: the centre, quarters, eighths... of the workspace are on the grid.
        per_axis = 2 ** max(1, int(np.log2(max(FINITE_CHECK_POINTS ** (1.0 / self.n) - 1, 2)))) + 1
        axes = [np.linspace(lo, hi, per_axis) for lo, hi in workspace]
        x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, self.n)
        with np.errstate(all="ignore"):
            f, g = self.f(x), self.g(x)
        for name, values in (("f", f), ("g", g)):
            bad = ~np.isfinite(values)
            if np.any(bad):
                point, *entry = np.argwhere(bad)[0]
                where = "".join(f"[{i}]" for i in entry)
                return (f"{key_path}.{name}{where}", f"not finite at x = {x[point].round(6).tolist()} "
                        f"(inside the workspace)")
        return None

    def as_strings(self) -> dict:
        return {"f": [str(e) for e in self.f_exprs], "g": [[str(e) for e in r] for r in self.g_exprs]}


def true_affine_linearisation(dyn: ControlAffineDynamics, x_ref: Sequence[float], u_ref=None):
    """Exact local affine model of the truth at ``x_ref`` (tests only: the planner must not call it).

    Returns ``AffineModel`` with ``A = df/dx + d(g u_ref)/dx`` (u_ref defaults to 0), ``B = g(x_ref)``,
    ``c = f(x_ref)``, i.e. ``xdot ~ A (x - x_ref) + B u + c`` near ``(x_ref, u_ref)``.
    """
    from blind_planner.models.affine import AffineModel

    x_ref = np.asarray(x_ref, dtype=float)
    A = dyn.jacobian_f(x_ref)
    if u_ref is not None:
        h = 1e-6
        u_ref = np.asarray(u_ref, dtype=float)
        cols = []
        for i in range(dyn.n):
            e = np.zeros(dyn.n)
            e[i] = h
            cols.append((dyn.g(x_ref + e) @ u_ref - dyn.g(x_ref - e) @ u_ref) / (2 * h))
        A = A + np.stack(cols, axis=-1)
    return AffineModel(A, dyn.g(x_ref), dyn.f(x_ref), x_ref)
