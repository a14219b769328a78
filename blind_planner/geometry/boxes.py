"""Axis-aligned boxes in R^n: vertices, facets, incidence, and the Kuhn triangulation.

Conventions used throughout the package (dimension-generic, n = state dimension):

* Vertex ``j`` (0 <= j < 2^n) has coordinate ``hi[d]`` along axis ``d`` if bit ``d`` of ``j`` is
  set, else ``lo[d]``.
* Facet ``k = 2*d + s`` (0 <= k < 2n) is the face ``x_d = lo[d]`` (``s = 0``, outward normal
  ``-e_d``) or ``x_d = hi[d]`` (``s = 1``, outward normal ``+e_d``).
* ``W_j`` (paper section II-C) is the set of facets that contain vertex ``j``: exactly one per
  axis, ``{2*d + bit_d(j)}``.
* The Kuhn (Freudenthal) triangulation splits a box into n! simplices, one per permutation
  ``sigma`` of the axes; all their vertices are box vertices, so vertex controls defined on the box
  vertices give a piecewise-affine law that is continuous across simplices (paper eqs.
  controller/controllerParameter).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache, cached_property

import numpy as np

from blind_planner.errors import ShapeError


def facet_index(axis: int, upper: bool) -> int:
    """Index of the facet normal to ``axis`` on the upper (True) or lower (False) side."""
    return 2 * axis + int(upper)


def facet_axis_side(k: int) -> tuple[int, int]:
    """``(axis, side)`` of facet ``k``; side 1 is the upper face."""
    return k // 2, k % 2


@cache
def vertex_bits(n: int) -> np.ndarray:
    """``(2^n, n)`` 0/1 array: bit ``d`` of vertex ``j``."""
    j = np.arange(2**n)[:, None]
    return ((j >> np.arange(n)[None, :]) & 1).astype(np.int8)


@cache
def unit_normals(n: int) -> np.ndarray:
    """``(2n, n)`` outward unit normals of the facets, in facet-index order."""
    normals = np.zeros((2 * n, n))
    for d in range(n):
        normals[2 * d, d] = -1.0
        normals[2 * d + 1, d] = 1.0
    return normals


@cache
def incidence(n: int) -> np.ndarray:
    """``(2^n, 2n)`` boolean: ``incidence[j, k]`` is True when vertex j lies on facet k (k in W_j)."""
    bits = vertex_bits(n)
    inc = np.zeros((2**n, 2 * n), dtype=bool)
    for d in range(n):
        inc[:, 2 * d] = bits[:, d] == 0
        inc[:, 2 * d + 1] = bits[:, d] == 1
    return inc


@cache
def kuhn_permutations(n: int) -> tuple[tuple[int, ...], ...]:
    """All n! axis permutations; permutation ``p`` defines simplex ``y[p0] >= y[p1] >= ...``."""
    return tuple(itertools.permutations(range(n)))


@cache
def kuhn_simplex_vertices(n: int, perm: tuple[int, ...]) -> tuple[int, ...]:
    """Box-vertex indices ``(n+1,)`` of the Kuhn simplex for ``perm``: 0, then add axes in order."""
    idx = [0]
    cur = 0
    for axis in perm:
        cur |= 1 << axis
        idx.append(cur)
    return tuple(idx)


@dataclass(frozen=True)
class Box:
    """Closed axis-aligned box ``{x : lo <= x <= hi}`` in R^n (units: metres for the case study)."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=float).reshape(-1)
        hi = np.asarray(self.hi, dtype=float).reshape(-1)
        if lo.shape != hi.shape:
            raise ShapeError(f"Box: lo has shape {lo.shape} but hi has shape {hi.shape}")
        if np.any(hi <= lo):
            raise ValueError(f"Box: every hi must exceed lo, got lo={lo}, hi={hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def from_bounds(cls, bounds) -> Box:
        """From ``[[lo_1, hi_1], ..., [lo_n, hi_n]]`` (the scenario file's format)."""
        b = np.asarray(bounds, dtype=float)
        if b.ndim != 2 or b.shape[1] != 2:
            raise ShapeError(f"Box.from_bounds: expected shape (n, 2), got {b.shape}")
        return cls(b[:, 0], b[:, 1])

    @property
    def n(self) -> int:
        return self.lo.shape[0]

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    def bounds(self) -> list[list[float]]:
        return [[float(a), float(b)] for a, b in zip(self.lo, self.hi)]

    @cached_property
    def vertices(self) -> np.ndarray:
        """``(2^n, n)`` vertex coordinates in vertex-index order."""
        bits = vertex_bits(self.n)
        return np.where(bits == 1, self.hi[None, :], self.lo[None, :])

    @property
    def normals(self) -> np.ndarray:
        """``(2n, n)`` outward unit normals."""
        return unit_normals(self.n)

    @cached_property
    def offsets(self) -> np.ndarray:
        """``(2n,)`` so that the box is ``{x : normals @ x <= offsets}``."""
        off = np.empty(2 * self.n)
        off[0::2] = -self.lo
        off[1::2] = self.hi
        return off

    def facet_vertex_indices(self, k: int) -> np.ndarray:
        """Indices of the 2^(n-1) vertices lying on facet ``k``."""
        return np.flatnonzero(incidence(self.n)[:, k])

    def facet_box(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` of facet ``k`` as a degenerate box (one coordinate fixed)."""
        axis, side = facet_axis_side(k)
        lo, hi = self.lo.copy(), self.hi.copy()
        value = self.hi[axis] if side else self.lo[axis]
        lo[axis] = hi[axis] = value
        return lo, hi

    def facet_center(self, k: int) -> np.ndarray:
        lo, hi = self.facet_box(k)
        return 0.5 * (lo + hi)

    def contains(self, x, tol: float = 0.0) -> bool:
        x = np.asarray(x, dtype=float)
        return bool(np.all(x >= self.lo - tol) and np.all(x <= self.hi + tol))

    def intersects(self, other: Box, strict: bool = False) -> bool:
        """Closed-box intersection; ``strict`` requires a positive-volume overlap."""
        if strict:
            return bool(np.all(self.lo < other.hi) and np.all(other.lo < self.hi))
        return bool(np.all(self.lo <= other.hi) and np.all(other.lo <= self.hi))

    def normalized(self, x) -> np.ndarray:
        """Coordinates of ``x`` in the unit cube of this box (``(..., n)``)."""
        return (np.asarray(x, dtype=float) - self.lo) / self.size

    def simplex_of(self, x) -> tuple[int, ...]:
        """Permutation of the Kuhn simplex containing ``x`` (ties broken by axis order)."""
        y = np.clip(self.normalized(x), 0.0, 1.0)
        return tuple(int(a) for a in np.argsort(-y, kind="stable"))


def barycentric_weights(box: Box, x) -> np.ndarray:
    """``(2^n,)`` weights of the box vertices for ``x`` under the Kuhn triangulation.

    At most n+1 weights are non-zero (those of the containing simplex); they are non-negative and
    sum to one for ``x`` in the box, so interpolating vertex values with them is the paper's
    piecewise-affine reach controller (eq. controllerParameter), continuous across simplices.
    Points outside the box are clamped onto it first.
    """
    y = np.clip(box.normalized(x), 0.0, 1.0)
    perm = np.argsort(-y, kind="stable")
    ys = y[perm]
    w = np.zeros(2**box.n)
    verts = kuhn_simplex_vertices(box.n, tuple(int(a) for a in perm))
    lam = np.empty(box.n + 1)
    lam[0] = 1.0 - ys[0]
    lam[1:-1] = ys[:-1] - ys[1:]
    lam[-1] = ys[-1]
    for v, weight in zip(verts, lam):
        w[v] += weight
    return w


def unit_barycentric_weights(y: np.ndarray) -> np.ndarray:
    """Kuhn-triangulation barycentric weights ``(N, 2^n)`` of points ``y`` ``(N, n)`` in the unit cube.

    Vectorised twin of :func:`barycentric_weights` (same clamping and tie-breaking); the
    weights depend only on the normalised coordinates, so one table serves every tile.
    """
    y = np.clip(np.atleast_2d(np.asarray(y, dtype=float)), 0.0, 1.0)
    N, n = y.shape
    perm = np.argsort(-y, axis=1, kind="stable")
    ys = np.take_along_axis(y, perm, axis=1)
    lam = np.empty((N, n + 1))
    lam[:, 0] = 1.0 - ys[:, 0]
    lam[:, 1:-1] = ys[:, :-1] - ys[:, 1:]
    lam[:, -1] = ys[:, -1]
    idx = np.zeros((N, n + 1), dtype=np.intp)
    idx[:, 1:] = np.cumsum(1 << perm, axis=1)
    w = np.zeros((N, 2**n))
    np.add.at(w, (np.repeat(np.arange(N), n + 1), idx.ravel()), lam.ravel())
    return w


def interpolate_vertex_values(box: Box, vertex_values: np.ndarray, x) -> np.ndarray:
    """Piecewise-affine interpolation of ``vertex_values`` ``(2^n, m)`` at ``x`` -> ``(m,)``."""
    vertex_values = np.asarray(vertex_values, dtype=float)
    if vertex_values.shape[0] != 2**box.n:
        raise ShapeError(
            f"vertex_values: expected {2**box.n} rows (one per vertex), got shape {vertex_values.shape}"
        )
    return barycentric_weights(box, x) @ vertex_values


def simplex_affine_law(box: Box, vertex_values: np.ndarray, perm: tuple[int, ...]):
    """Affine law ``u = F x + g`` on the Kuhn simplex ``perm`` (paper eq. controllerParameter).

    Solves ``[F | g] [v_1..v_{n+1}; 1..1] = [u_1..u_{n+1}]``. Returns ``F`` ``(m, n)``, ``g`` ``(m,)``.
    """
    vertex_values = np.asarray(vertex_values, dtype=float)
    idx = list(kuhn_simplex_vertices(box.n, tuple(perm)))
    V = np.vstack([box.vertices[idx].T, np.ones(box.n + 1)])  # (n+1, n+1)
    U = vertex_values[idx].T  # (m, n+1)
    Fg = np.linalg.solve(V.T, U.T).T  # (m, n+1)
    return Fg[:, :-1], Fg[:, -1]
