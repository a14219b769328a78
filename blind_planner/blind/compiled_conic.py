"""A cvxpy problem compiled once for Clarabel and re-solved for new parameter values at low cost.

cvxpy compiles a DPP problem (one written with :class:`cvxpy.Parameter` so that the problem data are
affine in the parameters) into a sparse map from the parameter vector to the solver's data, and
caches it. ``Problem.solve`` still spends about a millisecond per call in Python around that map;
for the blind-tile volume maximisation (docs/ARCHITECTURE.md §4.7), which makes dozens of tiny conic
solves per action, that overhead was most of the run time. :class:`CompiledConic` keeps the compiled
map and does per solve only what cvxpy's cached path does: one sparse product for the data, a Clarabel
call, and an index lookup for the variables.

Clarabel solver objects are reused the way cvxpy reuses them (``warm_start=True``, cvxpy's default):
a :class:`ClarabelSession` creates a solver on its first solve and afterwards *updates* it with the
new data (Clarabel keeps the first data's equilibration, so an updated and a fresh solver can differ
around 1e-6 on degenerate problems). A session therefore stands for one cvxpy Problem object: results
match cvxpy's own solves of the same problem in the same order.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

#: Clarabel statuses cvxpy reports as OPTIMAL / OPTIMAL_INACCURATE (the ones callers accept).
_ACCEPTED_STATUS = ("Solved", "AlmostSolved")


class CompiledConic:
    """``problem`` (a DPP cvxpy Problem) compiled once for CLARABEL.

    ``set(param, value)`` writes a parameter value; ``solve(session)`` solves with the current
    values and returns True when Clarabel reports Solved / AlmostSolved; ``value(var)`` then reads a
    variable of the original problem.
    """

    def __init__(self, problem, variables):
        import cvxpy as cp
        from cvxpy.lin_ops.lin_op import CONSTANT_ID
        from cvxpy.reductions.solution import Solution
        from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones
        from cvxpy.reductions.solvers.conic_solvers.conic_solver import ConicSolver

        data, chain, inverse = problem.get_problem_data(cp.CLARABEL, enforce_dpp=True)
        pp = data[cp.settings.PARAM_PROB]
        self.n_x = int(pp.x.size)
        self._theta = np.zeros(pp.total_param_size + 1)
        self._theta[pp.param_id_to_col[CONSTANT_ID]] = 1.0
        self._cols = {}
        for param in problem.parameters():
            col = pp.param_id_to_col[param.id]
            self._cols[param.id] = slice(col, col + pp.param_id_to_size[param.id])
        # Objective: dense (tiny) map; constraints: cvxpy's reduced CSR map and CSC pattern.
        self._Q = pp.q.toarray() if sp.issparse(pp.q) else np.asarray(pp.q)
        pp.reduced_A.cache(False)
        self._RA = pp.reduced_A.reduced_mat.tocsr()
        indices, indptr, shape = pp.reduced_A.problem_data_index
        self._m = int(shape[0])
        n_a = int(indptr[-2])   # entries of the columns before the last (the last is the offset b)
        self._n_a = n_a
        self._a_indices = np.asarray(indices[:n_a], dtype=np.int64)
        self._a_indptr = np.asarray(indptr[:-1], dtype=np.int64)
        self._b_rows = np.asarray(indices[n_a:], dtype=np.int64)
        self._P = sp.triu(sp.csc_array((self.n_x, self.n_x))).tocsc()
        self._cones = dims_to_solver_cones(data[ConicSolver.DIMS])
        # Where each original variable lives in Clarabel's x: invert the chain (all but the solver
        # step) on x = 0, 1, 2, ... (the inverse maps of these reductions only select and reshape).
        sol = Solution(cp.OPTIMAL, 0.0, {pp.x.id: np.arange(self.n_x, dtype=float)}, {}, {})
        for red, inv in reversed(list(zip(chain.reductions[:-1], inverse[:-1]))):
            sol = red.invert(sol, inv)
        self._index = {}
        for var in variables:
            idx = np.asarray(sol.primal_vars[var.id], dtype=float)
            self._index[var.id] = np.rint(idx).astype(np.int64).reshape(var.shape)
        self.x = None

    def set(self, param, value) -> None:
        """Write ``value`` into ``param``'s slot (column-major, as cvxpy flattens)."""
        v = np.asarray(value, dtype=float)
        self._theta[self._cols[param.id]] = v.ravel(order="F") if v.ndim > 1 else v.reshape(-1)

    def data(self):
        """``(P, q, A, b)`` of the current parameter values, as cvxpy's CLARABEL interface builds them."""
        flat = self._RA @ self._theta
        q = (self._Q @ self._theta)[:self.n_x]
        A = sp.csc_array((-flat[:self._n_a], self._a_indices, self._a_indptr), shape=(self._m, self.n_x))
        b = np.zeros(self._m)
        np.add.at(b, self._b_rows, flat[self._n_a:])
        return self._P, q, A, b

    def solve(self, session: ClarabelSession) -> bool:
        P, q, A, b = self.data()
        res = session.solve(self, P, q, A, b)
        ok = res is not None and str(res.status) in _ACCEPTED_STATUS
        self.x = np.asarray(res.x) if ok else None
        return ok

    def value(self, var) -> np.ndarray:
        return self.x[self._index[var.id]]


class ClarabelSession:
    """Clarabel solvers of one sequence of solves, one per compiled problem: created on the first
    solve, updated in place afterwards (cvxpy's ``warm_start`` reuse; see the module docstring)."""

    def __init__(self):
        import clarabel

        self._clarabel = clarabel
        self._solvers: dict[int, object] = {}

    def _settings(self):
        s = self._clarabel.DefaultSettings()
        s.verbose = False
        return s

    def solve(self, problem: CompiledConic, P, q, A, b):
        key = id(problem)
        solver = self._solvers.get(key)
        if solver is not None:
            if not solver.is_data_update_allowed():
                solver = None
            else:
                try:
                    solver.update(P=P, q=q, A=A, b=b, settings=self._settings())
                except Exception:   # pattern or size changed: cvxpy builds a new solver then too
                    solver = None
        if solver is None:
            solver = self._clarabel.DefaultSolver(P, q, A, b, problem._cones, self._settings())
        self._solvers[key] = solver
        try:
            return solver.solve()
        except Exception:   # cvxpy turns a solver exception into SolverError; callers see a failure
            return None
