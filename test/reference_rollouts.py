"""Independent reference for rollouts of open-loop schedules in a tile: scipy's solve_ivp, period by
period (input held), with terminal events on every facet. Shared by the exit-probability and
blind-time tests."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from blind_planner.blind.nominal_model import select_nominal_model
from blind_planner.blind.schedule import Leg, build_schedule
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import predicted_model_set
from blind_planner.models.true_dynamics import ControlAffineDynamics, true_affine_linearisation

#: The input box of the case-study checks.
U2 = Box([-5.0, -5.0], [5.0, 5.0])


def case_study_plus_x1_case():
    """Case-study blind tile [-2,-1]x[2,3] (Theta from the truth at (-2.5, 2.5)), action +x1 against the
    drift: ``(box, theta, nominal solution, entry state, schedule)``."""
    dyn = ControlAffineDynamics.case_study()
    box = Box([-2.0, 2.0], [-1.0, 3.0])
    theta = predicted_model_set(true_affine_linearisation(dyn, [-2.5, 2.5]), box.center, 0.045, 0.03)
    sol = select_nominal_model(box, 1, theta, U2)
    entry = box.facet_center(0) + np.array([1e-9, 0.0])
    schedule = build_schedule(entry, [Leg(box, 1, sol.model, sol.vertex_inputs)], 0.05, 30.0)
    return box, theta, sol, entry, schedule


def first_exit_by_solve_ivp(box, schedule, velocity, entry, time_cap: float, t_start: float | None = None
                            ) -> tuple[int, float]:
    """``(facet, absolute time)`` of the first exit of ``xdot = velocity(x, u)`` under ``schedule``
    (last input held after its end) from ``entry`` at ``t_start`` (default the schedule's t0), or
    ``(-1, nan)`` within ``time_cap``."""
    x = np.array(entry, dtype=float)
    t = schedule.t0 if t_start is None else t_start
    t_stop = t + time_cap
    events = []
    for f in range(2 * box.n):
        def ev(t, y, f=f):
            return box.normals[f] @ y - box.offsets[f]
        ev.terminal, ev.direction = True, 1
        events.append(ev)
    while t < t_stop - 1e-12:
        u = schedule.input_at(t, hold=True)
        t_next = min(schedule.t0 + (schedule.step_index(t) + 1) * schedule.dt, t_stop)
        res = solve_ivp(lambda s, y, u=u: velocity(y, u), (t, t_next), x, events=events, rtol=1e-10, atol=1e-12)
        for f, te in enumerate(res.t_events):
            if len(te):
                return f, float(te[0])
        x = res.y[:, -1]
        t = t_next
    return -1, float("nan")
