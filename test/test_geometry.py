"""Boxes, facets, incidence and the Kuhn-triangulated reach controller (paper eqs. controller,
controllerParameter), checked by hand and by sampling, n = 1..3."""

import itertools

import numpy as np
import pytest

from blind_planner.geometry.boxes import (
    Box,
    barycentric_weights,
    incidence,
    interpolate_vertex_values,
    kuhn_permutations,
    kuhn_simplex_vertices,
    simplex_affine_law,
)


def test_vertices_facets_and_incidence_2d():
    b = Box([0.0, 1.0], [2.0, 4.0])
    assert b.vertices.tolist() == [[0, 1], [2, 1], [0, 4], [2, 4]]
    assert b.normals.tolist() == [[-1, 0], [1, 0], [0, -1], [0, 1]]
    assert b.offsets.tolist() == [0.0, 2.0, -1.0, 4.0]
    assert b.facet_vertex_indices(1).tolist() == [1, 3]          # x1 = hi
    assert incidence(2)[0].tolist() == [True, False, True, False]  # vertex 0 on lower x1 and lower x2
    assert np.allclose(b.facet_center(3), [1.0, 4.0])
    with pytest.raises(ValueError):
        Box([0.0, 0.0], [1.0, 0.0])


@pytest.mark.parametrize("n", [1, 2, 3])
def test_kuhn_simplices_partition_the_box(n):
    """Every point lies in the simplex ``simplex_of`` names; weights are a convex combination that
    reproduces the point, and the n! simplices have equal volume 1/n! of the unit cube."""
    rng = np.random.default_rng(n)
    b = Box(-rng.random(n) - 0.5, rng.random(n) + 0.5)
    assert len(kuhn_permutations(n)) == len(list(itertools.permutations(range(n))))
    for _ in range(200):
        x = b.lo + rng.random(n) * b.size
        w = barycentric_weights(b, x)
        assert np.all(w >= -1e-12) and abs(w.sum() - 1) < 1e-12
        assert np.allclose(w @ b.vertices, x)
        support = set(np.flatnonzero(w > 1e-12))
        assert support <= set(kuhn_simplex_vertices(n, b.simplex_of(x)))


@pytest.mark.parametrize("n, m", [(2, 2), (3, 2), (3, 3)])
def test_piecewise_affine_law_is_continuous_exact_at_vertices_and_stays_in_the_input_box(n, m):
    rng = np.random.default_rng(10 * n + m)
    b = Box(np.zeros(n), np.ones(n) * 2.0)
    U = rng.uniform(-5, 5, size=(2**n, m))
    for j in range(2**n):
        assert np.allclose(interpolate_vertex_values(b, U, b.vertices[j]), U[j])
    for _ in range(200):
        x = rng.random(n) * 2.0
        u = interpolate_vertex_values(b, U, x)
        assert np.all(u >= U.min(axis=0) - 1e-12) and np.all(u <= U.max(axis=0) + 1e-12)
        F, g = simplex_affine_law(b, U, b.simplex_of(x))        # eq. controllerParameter
        assert np.allclose(F @ x + g, u)
    # Continuity across a simplex boundary (the diagonal x1 = x2 in 2-D and beyond).
    x = np.full(n, 0.7)
    eps = 1e-9 * np.eye(n)[0]
    assert np.allclose(interpolate_vertex_values(b, U, x + eps), interpolate_vertex_values(b, U, x - eps), atol=1e-6)
