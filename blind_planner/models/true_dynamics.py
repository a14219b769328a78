"""True control-affine dynamics ``xdot = f(x) + g(x) u`` (paper eq. dynamics).

Only the simulator and the tests that check against the truth use this module: the planner never
sees f or g. Expressions are parsed with sympy under a whitelist of symbols and functions (never
Python ``eval``), then compiled to vectorised numpy functions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import sympy
from sympy.parsing.sympy_parser import parse_expr, standard_transformations

from blind_planner.errors import ConfigError, ShapeError

#: Functions allowed in dynamics expressions.
ALLOWED_FUNCTIONS = {
    "sin": sympy.sin, "cos": sympy.cos, "tan": sympy.tan, "exp": sympy.exp, "log": sympy.log,
    "sqrt": sympy.sqrt, "tanh": sympy.tanh, "atan": sympy.atan, "Abs": sympy.Abs, "abs": sympy.Abs,
    "pi": sympy.pi,
}

#: The paper's case study (section V, eq. dynamicsDrone).
CASE_STUDY_F = ["-0.5*sin(0.1*x1 - 0.2*x2) - 4.5", "-0.2*sin(0.3*x1 - 0.1*x2) - 4.5"]
CASE_STUDY_G = [["1 + 0.02*x1", "0.02*x2"], ["0.02*x1", "-1 + 0.02*x2"]]

#: Named presets accepted by the scenario key ``dynamics``.
PRESETS = {
    "case_study": {"f": CASE_STUDY_F, "g": CASE_STUDY_G},
    "single_integrator_2d": {"f": ["0", "0"], "g": [["1", "0"], ["0", "1"]]},
}


def parse_expression(text, n: int, key_path: str) -> sympy.Expr:
    """Parse one expression in ``x1..xn`` with the whitelist; raise ConfigError naming ``key_path``."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return sympy.Float(text)
    if not isinstance(text, str):
        raise ConfigError(key_path, f"expected an expression string, got {type(text).__name__}")
    symbols = {f"x{i + 1}": sympy.Symbol(f"x{i + 1}", real=True) for i in range(n)}
    local = dict(ALLOWED_FUNCTIONS)
    local.update(symbols)
    if "__" in text or any(ch in text for ch in ";'\"`[]{}\\"):
        raise ConfigError(key_path, f"unparsable expression {text!r}: forbidden characters")
    try:
        expr = parse_expr(text, local_dict=local, global_dict={"__builtins__": {}, **_sympy_atoms()},
                          transformations=standard_transformations, evaluate=True)
    except Exception as exc:  # sympy raises many types (SyntaxError, TokenError, TypeError...)
        raise ConfigError(key_path, f"unparsable expression {text!r}: {exc}") from None
    if not isinstance(expr, sympy.Expr):
        raise ConfigError(key_path, f"unparsable expression {text!r}: not a scalar expression")
    unknown = {s.name for s in expr.free_symbols} - set(symbols)
    if unknown:
        raise ConfigError(key_path, f"expression {text!r} uses unknown symbols {sorted(unknown)}; "
                                    f"allowed are x1..x{n}")
    bad = {type(f).__name__ for f in expr.atoms(sympy.Function)} - {
        type(f(sympy.Symbol("t"))).__name__ for f in ALLOWED_FUNCTIONS.values() if callable(f)}
    if bad:
        raise ConfigError(key_path, f"expression {text!r} uses functions {sorted(bad)} that are not allowed")
    return expr


def _sympy_atoms() -> dict:
    """Names sympy's parser needs to build numbers and basic operations (no builtins)."""
    return {"Integer": sympy.Integer, "Float": sympy.Float, "Rational": sympy.Rational,
            "Symbol": sympy.Symbol}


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
