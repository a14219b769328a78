"""The package's one ODE integrator: classical fourth-order Runge-Kutta (RK4) on equal steps.

Used by the simulator (:func:`blind_planner.cores.sim.rk4_integrate`, the true dynamics), the
blind-tile rollouts with a remainder field (:mod:`blind_planner.blind.exit_probability`), the tools
and the tests that replay trajectories. The input, if any, is held constant by the caller's
right-hand side. Plain float64 arithmetic in a fixed order, so results are bit-reproducible.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def rk4(rhs: Callable[[np.ndarray], np.ndarray], x0, duration: float, substeps: int = 1) -> np.ndarray:
    """Integrate ``xdot = rhs(x)`` from ``x0`` over ``duration`` s with ``substeps`` equal RK4 steps.

    ``x0`` has any shape ``rhs`` accepts (e.g. ``(n,)`` or a batch ``(k, n)``); returns the final
    state as a float array of that shape.
    """
    if substeps < 1:
        raise ValueError(f"rk4: substeps must be >= 1, got {substeps}")
    h = duration / substeps
    x = np.asarray(x0, dtype=float)
    for _ in range(substeps):
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * h * k1)
        k3 = rhs(x + 0.5 * h * k2)
        k4 = rhs(x + h * k3)
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


__all__ = ["rk4"]
