"""Predicted reachability (paper §III-A): soundness by sampling Theta, exact SOCP reference, case study."""

import cvxpy as cp
import numpy as np
import pytest

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box, incidence, unit_normals
from blind_planner.models.affine import AffineModel, predicted_model_set
from blind_planner.models.true_dynamics import ControlAffineDynamics
from blind_planner.reach.facet import ModelBatch, facet_reachability, input_cells, robust_facet_reachability
from blind_planner.reach.predicted import (
    CERTIFIED,
    EXCLUDED,
    UNCERTAIN,
    facet_areas,
    facet_larger_than_entry,
    label_facets,
    predicted_model_sets,
    predicted_reachability,
)
from blind_planner.tools.reachability_map import case_study_models, grid_tiles

CASE_INPUT = Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
L_DF, L_G = 0.045, 0.03


def _random_thetas(seed: int, n: int, m: int, T: int, c_scale: float):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-5, 5, size=(T, n))
    hi = lo + rng.uniform(0.3, 2.0, size=(T, n))
    centers = ModelBatch(rng.normal(scale=0.6, size=(T, n, n)), rng.normal(size=(T, n, m)),
                         rng.normal(scale=c_scale, size=(T, n)), 0.5 * (lo + hi))
    eps = rng.uniform(0, 1, (T, 3)) * np.array([0.3, 0.3, 0.5])
    ubox = Box(-rng.uniform(0.5, 2.0, m), rng.uniform(0.5, 3.0, m))
    return lo, hi, centers, eps, ubox


def _ball_samples(rng, shape, radius, count):
    """``count`` points uniform in the Frobenius ball of ``radius`` (T,) in R^shape, -> (T, count, *shape)."""
    T = radius.shape[0]
    D = int(np.prod(shape))
    g = rng.normal(size=(T, count, D))
    g /= np.linalg.norm(g, axis=-1, keepdims=True)
    r = radius[:, None] * rng.uniform(size=(T, count)) ** (1.0 / D)
    return (g * r[..., None]).reshape(T, count, *shape)


def _vertex_velocities(lo, hi, A, B, c, x_ref, u):
    """xdot_j for models (T, S, ...) and vertex controls u (T, 2n, V, m) -> (T, S, 2n, V, n)."""
    T, n = lo.shape
    verts = np.stack([Box(lo[t], hi[t]).vertices for t in range(T)])  # (T, V, n)
    w = verts - x_ref[:, None]
    drift = np.einsum("tsab,tvb->tsva", A, w) + c[:, :, None]  # (T, S, V, n)
    return drift[:, :, None] + np.einsum("tsam,tevm->tseva", B, u)


def _conditions_hold(lo, hi, vel, em, sm):
    """Vertex conditions (eqs. reachOriginal1-4, with margins) for vel (T, S, 2n, V, n) -> (T, S, 2n)."""
    n = lo.shape[1]
    normals = unit_normals(n)
    inc = incidence(n)
    nv = np.einsum("kn,tsevn->tsevk", normals, vel)  # n_k^T xdot_j
    ok = np.ones(nv.shape[:3], dtype=bool)
    for e in range(2 * n):
        ok[:, :, e] &= np.all(nv[:, :, e, :, e] >= em - 1e-9, axis=-1)
        for j in range(2**n):
            for i in np.flatnonzero(inc[j]):
                if i // 2 != e // 2:
                    ok[:, :, e] &= nv[:, :, e, j, i] <= -sm + 1e-9
    return ok


@pytest.mark.parametrize("n,m,c_scale,bound,T", [(2, 2, 2.0, "l2", 200), (2, 2, 2.0, "paper", 200),
                                                 (3, 3, 1.0, "l2", 50), (3, 2, 0.4, "paper", 200)])
def test_certified_facets_hold_for_every_sampled_model(n, m, c_scale, bound, T):
    lo, hi, centers, eps, ubox = _random_thetas(7 + n + m, n, m, T, c_scale)
    em, sm = 0.05, 0.05
    cert, excl = label_facets(lo, hi, centers, eps, ubox, bound=bound, exit_margin=em, side_margin=sm)
    assert cert.feasible.sum() >= 5
    assert not np.any(cert.feasible & excl), "certified and excluded at once"
    rows = np.flatnonzero(cert.feasible.any(axis=1))
    lo, hi, eps = lo[rows], hi[rows], eps[rows]
    u = np.where(np.isnan(cert.vertex_controls[rows]), 0.0, cert.vertex_controls[rows])
    rng = np.random.default_rng(1)
    S = 300
    A = centers.A[rows, None] + _ball_samples(rng, (n, n), eps[:, 0], S)
    B = centers.B[rows, None] + _ball_samples(rng, (n, m), eps[:, 1], S)
    c = centers.c[rows, None] + _ball_samples(rng, (n,), eps[:, 2], S)
    vel = _vertex_velocities(lo, hi, A, B, c, centers.x_ref[rows], u)
    ok = _conditions_hold(lo, hi, vel, em, sm)
    assert np.all(ok[np.broadcast_to(cert.feasible[rows][:, None], ok.shape)])
    # The worst model for each single row sits on the balls' boundary: build it and check that row.
    normals = unit_normals(n)
    inc = incidence(n)
    for t_local, t in enumerate(rows):
        box = Box(lo[t_local], hi[t_local])
        for e in np.flatnonzero(cert.feasible[t]):
            for j, v in enumerate(box.vertices):
                w = v - centers.x_ref[t]
                uj = cert.vertex_controls[t, e, j]
                for i in [e] + [k for k in np.flatnonzero(inc[j]) if k // 2 != e // 2]:
                    s = -1.0 if i == e else 1.0  # push the row towards violation
                    ni = s * normals[i]
                    dA = eps[t_local, 0] * np.outer(ni, w) / np.linalg.norm(w)
                    dB = eps[t_local, 1] * np.outer(ni, uj) / max(np.linalg.norm(uj), 1e-300)
                    dc = eps[t_local, 2] * ni
                    assert np.linalg.norm(dA) <= eps[t_local, 0] + 1e-12
                    xdot = (centers.A[t] + dA) @ w + (centers.B[t] + dB) @ uj + centers.c[t] + dc
                    if i == e:
                        assert normals[e] @ xdot >= em - 1e-9
                    else:
                        assert normals[i] @ xdot <= -sm + 1e-9


@pytest.mark.parametrize("n,m,c_scale,bound,T", [(2, 2, 2.0, "l2", 150), (3, 3, 1.0, "l2", 40),
                                                 (2, 2, 2.0, "paper", 150)])
def test_excluded_facets_are_unreachable_for_every_sampled_model(n, m, c_scale, bound, T):
    lo, hi, centers, eps, ubox = _random_thetas(20 + n, n, m, T, c_scale)
    _, excl = label_facets(lo, hi, centers, eps, ubox, bound=bound)
    assert excl.sum() >= 10
    rows = np.flatnonzero(excl.any(axis=1))
    rng = np.random.default_rng(2)
    S = 40 if n == 2 else 15
    A = centers.A[rows, None] + _ball_samples(rng, (n, n), eps[rows, 0], S)
    B = centers.B[rows, None] + _ball_samples(rng, (n, m), eps[rows, 1], S)
    c = centers.c[rows, None] + _ball_samples(rng, (n,), eps[rows, 2], S)
    A[:, 0], B[:, 0], c[:, 0] = centers.A[rows], centers.B[rows], centers.c[rows]  # the centre model too
    rep = np.repeat(rows, S)
    sampled = ModelBatch(A.reshape(-1, n, n), B.reshape(-1, n, m), c.reshape(-1, n), centers.x_ref[rep])
    known = facet_reachability(lo[rep], hi[rep], sampled, ubox, exit_margin=1e-9, side_margin=0.0)
    assert not np.any(known.feasible & excl[rep])


def test_l2_bound_is_inner_approximation_of_exact_socp():
    """The piecewise-affine ||u||_2 bound never claims more robustness than the exact SOCP, and is close."""
    n, m = 2, 2
    lo, hi, centers, eps, ubox = _random_thetas(31, n, m, 12, 1.0)
    res = robust_facet_reachability(lo, hi, centers, eps, ubox, bound="l2", controls=False)
    res4 = robust_facet_reachability(lo, hi, centers, eps, ubox, bound="l2", cells_per_axis=4, controls=False)
    cells = input_cells(ubox, "l2", 2)
    grid = ubox.lo + np.stack(np.meshgrid(*[np.linspace(0, 1, 101)] * m), -1).reshape(-1, m) * ubox.size
    inside = np.all(np.einsum("sqm,pm->psq", cells.H, grid) <= cells.g[None] + 1e-9, axis=-1)
    ell = np.min(np.where(inside, cells.a[None] + grid @ cells.w.T, np.inf), axis=1)
    gap = np.max(ell - np.linalg.norm(grid, axis=1))  # worst overestimate of ||u||_2
    normals = unit_normals(n)
    inc = incidence(n)
    em = sm = 0.05
    checked = 0
    for t in range(lo.shape[0]):
        box = Box(lo[t], hi[t])
        for e in range(2 * n):
            for j, v in enumerate(box.vertices):
                w = v - centers.x_ref[t]
                u, tt = cp.Variable(m), cp.Variable()
                rob = eps[t, 0] * np.linalg.norm(w) + eps[t, 1] * cp.norm(u, 2) + eps[t, 2]
                xdot = centers.A[t] @ w + centers.B[t] @ u + centers.c[t]
                cons = [normals[e] @ xdot - rob - em >= tt, u >= ubox.lo, u <= ubox.hi]
                cons += [-(normals[i] @ xdot) - rob - sm >= tt for i in np.flatnonzero(inc[j]) if i // 2 != e // 2]
                prob = cp.Problem(cp.Maximize(tt), cons)
                prob.solve(solver=cp.CLARABEL)
                exact = tt.value
                mine = res.vertex_robustness[t, e, j]
                assert mine <= exact + 1e-6
                assert exact - mine <= eps[t, 1] * gap + 1e-6
                assert res4.vertex_robustness[t, e, j] >= mine - 1e-9  # finer cells: never looser
                checked += 1
    assert checked == lo.shape[0] * 2 * n * 2**n


def test_predicted_model_sets_match_models_module():
    rng = np.random.default_rng(4)
    refs = ModelBatch(rng.normal(size=(3, 2, 2)), rng.normal(size=(3, 2, 2)), rng.normal(size=(3, 2)),
                      rng.uniform(-5, 5, (3, 2)))
    lo = rng.uniform(-5, 5, (4, 2))
    hi = lo + 1.0
    for mode in ("centered", "paper"):
        centres, eps = predicted_model_sets(lo, hi, refs, L_DF, L_G, eps_mode=mode)
        for p, (t, r) in enumerate([(t, r) for t in range(4) for r in range(3)]):
            ref = predicted_model_set(refs.model(r), 0.5 * (lo[t] + hi[t]), L_DF, L_G, mode=mode)
            np.testing.assert_allclose(centres.c[p], ref.center.c)
            np.testing.assert_allclose(centres.x_ref[p], ref.center.x_ref)
            np.testing.assert_allclose(eps[p], [ref.eps_A, ref.eps_B, ref.eps_c])


def test_entry_facet_rule_and_areas():
    lo = np.array([[0.0, 0.0], [0.0, 0.0]])
    hi = np.array([[2.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(facet_areas(lo, hi), [[1, 1, 2, 2], [1, 1, 1, 1]])
    assert facet_larger_than_entry(2.0, 1.0) and not facet_larger_than_entry(1.0, 1.0)
    assert not facet_larger_than_entry(1.0, 2.0)
    dyn = ControlAffineDynamics.from_spec("single_integrator_2d", 2)
    refs = case_study_models(np.array([[-0.5, -0.5]]), np.array([[0.5, 0.5]]), dyn)
    unit = Box(-np.ones(2), np.ones(2))
    base = predicted_reachability(lo, hi, refs, unit, L_DF, L_G)
    assert np.all(base.labels == CERTIFIED)
    larger = np.zeros((2, 4), dtype=bool)
    larger[0, 3] = True
    demoted = predicted_reachability(lo, hi, refs, unit, L_DF, L_G, larger_than_entry=larger)
    assert demoted.labels[0, 3] == UNCERTAIN and np.sum(demoted.labels != base.labels) == 1
    with pytest.raises(ShapeError, match="larger_than_entry"):
        predicted_reachability(lo, hi, refs, unit, L_DF, L_G, larger_than_entry=larger[:, :2])
    with pytest.raises(ValueError, match="reference"):
        predicted_reachability(lo, hi, refs, unit, L_DF, L_G, reference="closest")


def test_zero_radius_reduces_to_known_model():
    lo, hi, centers, _, ubox = _random_thetas(5, 2, 2, 100, 2.0)
    known = facet_reachability(lo, hi, centers, ubox)
    cert, _ = label_facets(lo, hi, centers, np.zeros(3), ubox)
    assert np.array_equal(known.feasible, cert.feasible)
    np.testing.assert_allclose(known.exit_speed_min, cert.exit_speed_min, equal_nan=True)


# ------------------------------------------------------------------------------------------
# Case study: the truth (exact linearisation at the tile centres) respects every label
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def case_study():
    dyn = ControlAffineDynamics.case_study()
    lo, hi, _ = grid_tiles([[-8, 8], [-8, 8]], 1.0)
    return lo, hi, case_study_models(lo, hi, dyn)


def test_case_study_labels_agree_with_truth_and_intersection_is_tighter(case_study):
    lo, hi, truth = case_study
    rng = np.random.default_rng(0)
    ident = rng.choice(len(lo), 20, replace=False)
    near = predicted_reachability(lo, hi, truth.take(ident), CASE_INPUT, L_DF, L_G, reference="nearest")
    inter = predicted_reachability(lo, hi, truth.take(ident), CASE_INPUT, L_DF, L_G, reference="intersection")
    # Intersection keeps every definite label of "nearest" and adds some.
    definite = near.labels != UNCERTAIN
    assert np.array_equal(inter.labels[definite], near.labels[definite])
    assert np.sum(inter.labels != UNCERTAIN) > np.sum(definite)
    for res in (near, inter):
        assert res.counts()["excluded"] > 0 and res.counts()["certified"] > 0
        # Certified: the returned controls satisfy the vertex conditions for the true linearisation.
        t, e = np.nonzero(res.labels == CERTIFIED)
        u = np.nan_to_num(res.vertex_controls[t])  # (P, 2n, V, m)
        vel = _vertex_velocities(lo[t], hi[t], truth.A[t, None], truth.B[t, None], truth.c[t, None],
                                 truth.x_ref[t], u)
        ok = _conditions_hold(lo[t], hi[t], vel, 0.05, 0.05)[:, 0]  # (P, 2n)
        assert np.all(ok[np.arange(len(t)), e])
        # Excluded: the true linearisation is infeasible even without margins.
        known = facet_reachability(lo, hi, truth, CASE_INPUT, exit_margin=1e-9, side_margin=0.0)
        assert not np.any(known.feasible & (res.labels == EXCLUDED))


def test_case_study_new_identification_only_adds_nearby_definite_labels(case_study):
    lo, hi, truth = case_study
    centres = 0.5 * (lo + hi)
    rng = np.random.default_rng(1)
    ident = list(rng.choice(len(lo), 6, replace=False))
    old = predicted_reachability(lo, hi, truth.take(ident), CASE_INPUT, L_DF, L_G, reference="intersection")
    changed_total = 0
    for new in (108, 211, 40):
        res = predicted_reachability(lo, hi, truth.take(ident + [new]), CASE_INPUT, L_DF, L_G,
                                     reference="intersection")
        changed = res.labels != old.labels
        assert np.all(old.labels[changed] == UNCERTAIN), "a definite label changed"
        assert np.all(res.labels[changed] != UNCERTAIN)
        tiles = np.flatnonzero(changed.any(axis=1))
        assert np.all(np.linalg.norm(centres[tiles] - centres[new], axis=1) <= 5.0)
        changed_total += int(changed.sum())
    assert changed_total > 0


def test_paper_mode_is_sound_and_runs_with_paper_radii(case_study):
    lo, hi, truth = case_study
    ident = np.arange(0, 256, 17)
    for eps_mode in ("centered", "paper"):
        res = predicted_reachability(lo, hi, truth.take(ident), CASE_INPUT, L_DF, L_G, mode="paper",
                                     eps_mode=eps_mode)
        known = facet_reachability(lo, hi, truth, CASE_INPUT)
        assert not np.any((res.labels == CERTIFIED) & ~known.feasible)
        assert res.counts()["certified"] > 0
    l2 = predicted_reachability(lo, hi, truth.take(ident), CASE_INPUT, L_DF, L_G, mode="l2")
    paper = predicted_reachability(lo, hi, truth.take(ident), CASE_INPUT, L_DF, L_G, mode="paper")
    assert l2.counts()["certified"] >= paper.counts()["certified"]


def test_single_model_helpers_shapes():
    model = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), np.zeros(2))
    batch = ModelBatch.from_models([model, model])
    assert batch.T == 2 and batch.take([1]).T == 1
    with pytest.raises(ShapeError):
        ModelBatch(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)), np.zeros((3, 2)), np.zeros((3, 2)))


def test_prediction_error_widens_the_radii_by_hand():
    # one reference at the origin, one tile centred at (3, 4): d = 5
    refs = ModelBatch(np.zeros((1, 2, 2)), np.eye(2)[None], np.zeros((1, 2)), np.zeros((1, 2)))
    lo, hi = np.array([[2.5, 3.5]]), np.array([[3.5, 4.5]])
    _, plain = predicted_model_sets(lo, hi, refs, L_DF, L_G)
    _, wide = predicted_model_sets(lo, hi, refs, L_DF, L_G, prediction_error=(0.01, 0.02))
    np.testing.assert_allclose(plain[0], [L_DF * 5, L_G * 5, 0.5 * L_DF * 25])
    np.testing.assert_allclose(wide[0] - plain[0], [0.02, 0.0, 0.01 + 0.02 * 5])


def test_widened_prediction_holds_for_the_truth_when_the_references_miss_it(case_study):
    """References whose drift misses the truth by 0.3 m/s (an identified, not exact, model): the paper's
    radii certify facets whose controls fail for the true linearisation; with that miss as ``e_0`` every
    certified facet holds for the truth, and the widened certificates are a subset of the plain ones."""
    lo, hi, truth = case_study
    rng = np.random.default_rng(0)
    ident = rng.choice(len(lo), 20, replace=False)
    miss = np.array([0.3, 0.3]) / np.sqrt(2)
    refs = truth.take(ident)
    refs = ModelBatch(refs.A, refs.B, refs.c + miss, refs.x_ref)

    def failures(res):
        t, e = np.nonzero(res.labels == CERTIFIED)
        vel = _vertex_velocities(lo[t], hi[t], truth.A[t, None], truth.B[t, None], truth.c[t, None],
                                 truth.x_ref[t], np.nan_to_num(res.vertex_controls[t]))
        return int(np.sum(~_conditions_hold(lo[t], hi[t], vel, 0.0, 0.0)[:, 0][np.arange(len(t)), e]))

    plain = predicted_reachability(lo, hi, refs, CASE_INPUT, L_DF, L_G, reference="intersection")
    wide = predicted_reachability(lo, hi, refs, CASE_INPUT, L_DF, L_G, reference="intersection",
                                  prediction_error=(0.3, 0.0))
    assert failures(plain) > 0
    assert failures(wide) == 0 and np.sum(wide.labels == CERTIFIED) > 0
    assert not np.any((wide.labels == CERTIFIED) & (plain.labels != CERTIFIED))
