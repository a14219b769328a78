"""ROS-free core of the quadrotor simulator: true-dynamics integration and the PyBullet world.

The vehicle flies at a fixed altitude; an onboard low-level loop holds altitude and tracks the planar
velocity it *receives*, which is the scenario's true dynamics ``xdot = f(x) + g(x) u`` evaluated at
the current position for the commanded velocity ``u`` (paper section V, eq. dynamicsDrone). Two
tracking modes:

* ``kinematic`` (default): the body follows the received velocity exactly. The ODE is integrated
  with classical RK4 on fixed substeps of at most :data:`KINEMATIC_MAX_SUBSTEP_S`, and the PyBullet
  base pose is reset to the integrated state after every step, so the paper's model holds exactly
  (up to the integrator's error, < 1 mm over 100 s; see test/test_sim_core.py).
* ``dynamic``: forces through PyBullet at :data:`PHYSICS_RATE_HZ`. A first-order velocity loop
  ``a = K_v (v_received - v)`` with bandwidth :data:`VELOCITY_BANDWIDTH_RAD_S` (time constant
  1/K_v = 0.125 s, -3 dB at about 1.3 Hz), horizontal acceleration limited to
  :data:`MAX_HORIZONTAL_ACCEL`, and a critically damped altitude loop (:data:`ALTITUDE_OMEGA_RAD_S`)
  producing the collective thrust; the attitude loop is taken as infinitely fast (thrust is applied
  at the centre of mass in the world frame, a PD torque keeps the body level).

Units: metres, seconds, m/s. States are ``(n,)`` positions (n <= 3, planar n = 2 for the case
study); inputs are ``(m,)`` commanded velocities. Everything here is deterministic: the same
initial state and command sequence give bit-identical trajectories.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy

from blind_planner.errors import ConfigError, ShapeError
from blind_planner.geometry.boxes import Box
from blind_planner.models.ode import rk4
from blind_planner.models.true_dynamics import ControlAffineDynamics

#: Largest RK4 substep in kinematic mode (s); 0.05 s control steps get 10 substeps.
KINEMATIC_MAX_SUBSTEP_S = 0.005
#: PyBullet physics rate in dynamic mode (Hz); each control step is split into whole physics steps.
PHYSICS_RATE_HZ = 240.0
#: Dynamic mode: bandwidth K_v of the first-order planar velocity loop (rad/s).
VELOCITY_BANDWIDTH_RAD_S = 8.0
#: Dynamic mode: horizontal acceleration limit (m/s^2), about a 64 degree tilt at 1 g of lift.
MAX_HORIZONTAL_ACCEL = 20.0
#: Dynamic mode: natural frequency of the critically damped altitude loop (rad/s).
ALTITUDE_OMEGA_RAD_S = 6.0
#: Dynamic mode: attitude PD gains (N m / rad, N m s / rad) that keep the body level.
ATTITUDE_KP, ATTITUDE_KD = 2.0, 0.3
GRAVITY = 9.81

TRACKING_MODES = ("kinematic", "dynamic")

VelocityField = Callable[[Sequence[float], Sequence[float]], list]


def compile_velocity_field(dyn: ControlAffineDynamics) -> VelocityField:
    """Compile ``(x, u) -> f(x) + g(x) u`` into a scalar ``math``-module function (fast, exact floats)."""
    xs = sympy.symbols(f"x1:{dyn.n + 1}", real=True)
    us = sympy.symbols(f"u1:{dyn.m + 1}", real=True)
    exprs = [dyn.f_exprs[i] + sum(dyn.g_exprs[i][j] * us[j] for j in range(dyn.m)) for i in range(dyn.n)]
    fn = sympy.lambdify([xs, us], exprs, modules="math", cse=True)

    def field(x: Sequence[float], u: Sequence[float]) -> list:
        return [float(v) for v in fn(tuple(x), tuple(u))]

    return field


def rk4_integrate(field: VelocityField, x0: Sequence[float], u: Sequence[float], duration: float,
                  substeps: int) -> np.ndarray:
    """Integrate ``xdot = field(x, u)`` (u held constant) over ``duration`` s with ``substeps`` RK4 steps.

    The package's one RK4 (:func:`blind_planner.models.ode.rk4`); the field sees plain Python floats.
    Returns the final state ``(n,)``, bit-reproducible.
    """
    u = tuple(float(v) for v in u)
    return rk4(lambda x: np.array(field(x.tolist(), u), dtype=float), np.array(x0, dtype=float), duration,
               substeps)


def kinematic_substeps(dt: float) -> int:
    """Number of RK4 substeps for a control period ``dt`` (s)."""
    return max(1, math.ceil(dt / KINEMATIC_MAX_SUBSTEP_S - 1e-9))


@dataclass(frozen=True)
class CommandDecision:
    """Outcome of checking one raw command: what is applied and why."""

    u: np.ndarray        #: applied command (m,), m/s
    clipped: bool        #: the raw command was outside the input box and was clipped onto it
    rejected: bool       #: the raw command was not finite; the last valid command is applied
    reason: str = ""


class CommandFilter:
    """Clip commands to the input box; reject non-finite ones and keep the last valid command.

    Counts clipped and rejected commands. The initial "last valid command" is zero (hover).
    """

    def __init__(self, input_box: Box):
        self.box = input_box
        self.last_valid = np.zeros(input_box.n)
        self.clipped_count = 0
        self.rejected_count = 0

    def reject(self, reason: str) -> CommandDecision:
        """Record a command that could not be decoded; the last valid command is applied."""
        self.rejected_count += 1
        return CommandDecision(self.last_valid.copy(), False, True, reason)

    def apply(self, u_raw) -> CommandDecision:
        """Check ``u_raw`` ``(m,)`` and return the command to apply."""
        u = np.asarray(u_raw, dtype=float).reshape(-1)
        if u.shape != (self.box.n,):
            return self.reject(f"command has shape {u.shape}, expected ({self.box.n},)")
        if not np.all(np.isfinite(u)):
            return self.reject(f"non-finite command {u.tolist()}")
        clipped_u = np.clip(u, self.box.lo, self.box.hi)
        clipped = bool(np.any(clipped_u != u))
        if clipped:
            self.clipped_count += 1
        self.last_valid = clipped_u
        return CommandDecision(clipped_u.copy(), clipped, False,
                               f"clipped {u.tolist()} to the input box" if clipped else "")


class WorkspaceMonitor:
    """Report the moment the state leaves (and re-enters) the closed workspace box."""

    def __init__(self, workspace: Box):
        self.workspace = workspace
        self.inside = True
        self.exits = 0

    def update(self, x) -> str | None:
        """Return ``"left"`` / ``"reentered"`` on a change of side, else None."""
        inside = self.workspace.contains(x)
        event = None
        if self.inside and not inside:
            self.exits += 1
            event = "left"
        elif inside and not self.inside:
            event = "reentered"
        self.inside = inside
        return event


def default_urdf_path() -> Path:
    """models/quadrotor.urdf: the source tree's copy when present, else the installed share copy."""
    source = Path(__file__).resolve().parents[1] / "models" / "quadrotor.urdf"
    if source.is_file():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory("blind_planner"))
    except Exception:  # ament_index missing or package not indexed: fall back to the prefix layout
        share = Path(sys.prefix) / "share" / "blind_planner"
    return share / "models" / "quadrotor.urdf"


class SimCore:
    """PyBullet quadrotor driven by the true dynamics; advance with :meth:`step`.

    ``x0`` ``(n,)`` start position (m), ``dt`` control period (s), ``altitude`` flight height (m) used
    for the body's z when n < 3. ``substeps`` overrides the kinematic RK4 substep count.
    """

    def __init__(self, dynamics: ControlAffineDynamics, x0, dt: float, altitude: float = 1.0,
                 tracking: str = "kinematic", gui: bool = False, urdf: str | Path | None = None,
                 substeps: int | None = None):
        import pybullet

        if tracking not in TRACKING_MODES:
            raise ConfigError("sim.tracking", f"must be one of {list(TRACKING_MODES)}, got {tracking!r}")
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (dynamics.n,):
            raise ShapeError(f"SimCore: x0 has shape {x0.shape}, expected ({dynamics.n},)")
        if not 1 <= dynamics.n <= 3:
            raise ConfigError("workspace", f"the quadrotor simulator supports 1..3 state dimensions, got {dynamics.n}")
        if tracking == "dynamic" and dynamics.n != 2:
            raise ConfigError("sim.tracking", f"dynamic tracking needs a planar state (n = 2), got n = {dynamics.n}")
        if dt <= 0:
            raise ValueError(f"SimCore: dt must be positive, got {dt}")
        self.dynamics = dynamics
        self.field = compile_velocity_field(dynamics)
        self.dt = float(dt)
        self.altitude = float(altitude)
        self.tracking = tracking
        self.substeps = int(substeps) if substeps is not None else kinematic_substeps(self.dt)
        self.physics_steps = max(1, math.ceil(self.dt * PHYSICS_RATE_HZ - 1e-9))
        self.steps = 0
        self._x = x0.copy()
        self._velocity = np.zeros(dynamics.n)

        self._pb = pybullet
        self.client = pybullet.connect(pybullet.GUI if gui else pybullet.DIRECT)
        if self.client < 0:
            raise RuntimeError("PyBullet: could not connect a physics server")
        self.urdf = Path(urdf) if urdf is not None else default_urdf_path()
        if not self.urdf.is_file():
            raise ConfigError("urdf", f"quadrotor model not found at {self.urdf}")
        self.body = pybullet.loadURDF(str(self.urdf), self._body_position(self._x).tolist(), [0, 0, 0, 1],
                                      physicsClientId=self.client)
        pybullet.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=self.client)
        self.mass = float(pybullet.getDynamicsInfo(self.body, -1, physicsClientId=self.client)[0])
        if tracking == "dynamic":
            pybullet.setGravity(0, 0, -GRAVITY, physicsClientId=self.client)
            pybullet.setTimeStep(self.dt / self.physics_steps, physicsClientId=self.client)
        else:
            pybullet.setGravity(0, 0, 0, physicsClientId=self.client)

    # -- state -------------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """Current position ``(n,)`` (m)."""
        return self._x.copy()

    @property
    def velocity(self) -> np.ndarray:
        """Planar velocity ``(n,)`` (m/s) over the last step: the received one (kinematic) or the body's."""
        return self._velocity.copy()

    @property
    def t(self) -> float:
        return self.steps * self.dt

    def body_position(self) -> np.ndarray:
        """PyBullet base position ``(3,)`` (m)."""
        pos, _ = self._pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        return np.array(pos, dtype=float)

    def altitude_now(self) -> float:
        return float(self.body_position()[2]) if self.dynamics.n < 3 else self.altitude

    def received_velocity(self, u) -> np.ndarray:
        """``f(x) + g(x) u`` at the current position (m/s)."""
        return np.array(self.field(self._x, np.asarray(u, dtype=float).reshape(-1)), dtype=float)

    def _body_position(self, x: np.ndarray) -> np.ndarray:
        pos = np.zeros(3)
        pos[: x.shape[0]] = x
        if x.shape[0] < 3:
            pos[2] = self.altitude
        return pos

    # -- stepping ----------------------------------------------------------------------------
    def step(self, u) -> np.ndarray:
        """Apply command ``u`` ``(m,)`` over one control period; return the new position ``(n,)``."""
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.dynamics.m,):
            raise ShapeError(f"SimCore.step: u has shape {u.shape}, expected ({self.dynamics.m},)")
        if self.tracking == "kinematic":
            self._velocity = self.received_velocity(u)
            self._x = rk4_integrate(self.field, self._x, u, self.dt, self.substeps)
            self._pb.resetBasePositionAndOrientation(self.body, self._body_position(self._x).tolist(), [0, 0, 0, 1],
                                                     physicsClientId=self.client)
        else:
            self._step_dynamic(u)
        self.steps += 1
        return self.x

    def _step_dynamic(self, u: np.ndarray) -> None:
        pb, c = self._pb, self.client
        wz = ALTITUDE_OMEGA_RAD_S
        for _ in range(self.physics_steps):
            pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
            lin, ang = pb.getBaseVelocity(self.body, physicsClientId=c)
            v_ref = self.field(pos[:2], u)
            a = np.array([VELOCITY_BANDWIDTH_RAD_S * (v_ref[0] - lin[0]),
                          VELOCITY_BANDWIDTH_RAD_S * (v_ref[1] - lin[1])])
            norm = float(np.hypot(a[0], a[1]))
            if norm > MAX_HORIZONTAL_ACCEL:
                a *= MAX_HORIZONTAL_ACCEL / norm
            az = GRAVITY + wz * wz * (self.altitude - pos[2]) - 2.0 * wz * lin[2]
            force = [self.mass * a[0], self.mass * a[1], self.mass * max(0.0, az)]
            pb.applyExternalForce(self.body, -1, force, pos, pb.WORLD_FRAME, physicsClientId=c)
            rpy = pb.getEulerFromQuaternion(orn)
            torque = [-ATTITUDE_KP * rpy[i] - ATTITUDE_KD * ang[i] for i in range(3)]
            pb.applyExternalTorque(self.body, -1, torque, pb.WORLD_FRAME, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
        pos, _ = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, _ = pb.getBaseVelocity(self.body, physicsClientId=c)
        self._x = np.array(pos[:2], dtype=float)
        self._velocity = np.array(lin[:2], dtype=float)

    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if self.client is not None and self.client >= 0:
            try:
                self._pb.disconnect(physicsClientId=self.client)
            except Exception:  # already disconnected (e.g. GUI window closed)
                pass
            self.client = -1

    def __enter__(self) -> SimCore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
