"""Scenario files: schema, defaults, validation, overrides, and the per-node parameter files.

One YAML scenario holds everything a run needs (see ``config/case_study.yaml``). Loading fills in
defaults, checks every key against the schema below and reports *all* problems at once, each with
its dotted key path and the reason, before any process starts. ``--set key.path=value`` overrides
are applied to the raw mapping before validation, so they are checked the same way.

ROS parameter files for the nodes are derived from the resolved scenario by
:func:`node_parameter_files`: each node gets ``/**: ros__parameters:`` with ``use_sim_time``, the
path of the resolved scenario and its own flat parameters.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from blind_planner.errors import ConfigError
from blind_planner.geometry.boxes import Box
from blind_planner.scenario.goals import goal_problem

SCHEMA_VERSION = 1

#: Defaults for every optional key; a key absent here and from REQUIRED is unknown.
DEFAULTS: dict[str, Any] = {
    "name": "scenario",
    "dynamics": "case_study",
    "lipschitz": {"L_df": 0.045, "L_g": 0.03},
    "blind_regions": [],
    # Goal changes during the run: [{at_s: sim time, goal: [x1..xn]}]; each holds from the first step
    # at or after at_s (published on goal_pose stamped at_s; blind_planner.scenario.goals).
    "goal_changes": [],
    "target_tolerance": 0.2,
    "partition": {"coarse_size": 4.0, "h_min": 1.0},
    # uncertified_facets (docs/ARCHITECTURE.md §4.11): explore (ours: a facet of an identified tile that
    # the fit reaches but cannot certify is an uncertain transition, priced like an unvisited tile's) |
    # exclude (the paper: an identified tile keeps its certified facets only).
    "exploration": {"C_u": 8.0, "beta_u": 0.4, "p_prior": 0.5, "uncertified_facets": "explore"},
    "risk": {
        "lambda": 1.0,
        "estimator": "rollout",      # rollout (ours) | paper (volume ratio, eq. p_k)
        # Blind-action outcomes (docs/ARCHITECTURE.md §4.7 "Entry-conditioned outcomes"): conditioned (ours;
        # exit probabilities and time per entry facet, the SSP state of a blind tile records its entry) |
        # pooled (one outcome per action, pooled over entries at every other facet: the behaviour before
        # issue 14). Unset (null): conditioned, except pooled with estimator paper (the paper's method).
        "entry_outcomes": None,
        # Where the conditioned rollouts enter a facet (docs/ARCHITECTURE.md §4.7 "Entry-conditioned
        # outcomes"): central (the facet centre and the points halfway to its corners) | facet (a grid of
        # midpoints over the whole facet: an entry point uniform over it). Needs entry_outcomes conditioned.
        "entry_states": "central",
        "cost_model": "recovery",    # recovery (ours) | paper (eq. costUnobserved)
        "schedule": "robust",        # robust (ours) | paper (eq. openLoopcontroller)
        # Theta of a blind tile (docs/ARCHITECTURE.md §4.7 "Theta from identified models"): identified (ours;
        # the paper's Lipschitz radii plus the cross-tile prediction error of the identified models, a
        # noisy fit's own error bound and the tile's within-tile remainder) | none (paper eq. dynamicsBounds
        # alone, exact only for exact linearisations).
        "theta_inflation": "identified",
        # Monte-Carlo law over Theta for the blind rollouts (docs/ARCHITECTURE.md §4.7 "Sampling Theta"):
        # uniform (over the set, the paper's measure) | empirical (each sampled model as far out in its
        # Theta as the identified tiles' cross-tile errors reach in theirs; needs theta_inflation identified) |
        # operating_point (that law, with each sample's velocity pinned at the reference's operating input
        # and the cross-tile first-order correction added; also needs theta_inflation identified).
        "theta_sampling": "uniform",
        "n_samples": 10000,
        "failure_cost": 1000.0,
        # Base seed of the blind-tile Monte Carlo; each (tile, facet) gets its own stream
        # (blind_planner.abstraction.builder.blind_facet_seed).
        "seed": 0,
        # Exit margin (m/s) of the blind tiles' vertex conditions (paper eq. bigOptimization): the
        # certified minimum exit speed, so the time bound is T = width / blind_exit_margin. Larger
        # than reachability.exit_margin because nothing corrects a blind crossing.
        "blind_exit_margin": 0.1,
        # Time cost T of a blind action (docs/ARCHITECTURE.md §4.7): mean (the mean first-exit time of the
        # rollouts of the schedule played, the ones that give the exit probabilities) | quantile (their upper
        # time_quantile) | margin (the paper-like bound width / worst-case exit speed over Theta_reach, §9.8).
        "blind_time": "mean",
        "time_quantile": 0.9,
        # A policy whose probability of reaching the goal tile (not FAILURE) is below this is refused
        # (no_policy naming the risky blind actions; docs/ARCHITECTURE.md §4.8). 0 accepts every policy.
        "min_success_probability": 0.9,
    },
    # edge_time: bound (an observed certified edge costs the paper's exit-time bound (beta - alpha) / c_1,
    # §III-C) | nominal (the identified model's closed-loop crossing time under the reach law,
    # blind_planner.reach.edge_weights.nominal_crossing_time; docs/ARCHITECTURE.md §4.6).
    "reachability": {"exit_margin": 0.05, "side_margin": 0.05, "bounds_reference": "intersection",
                     "edge_time": "bound"},
    # min_samples: samples per fit of a tile, m + 2 (B and c per row and one more, A leaning on the
    # neighbour's model through the ridge; 2 (m + 1) = 6 before issue 11's family figures,
    # docs/ARCHITECTURE.md §7.5). A prior-less fit (the bootstrap) needs at least n + m + 2, so that its
    # residual can show pose noise (docs/ARCHITECTURE.md §4.3).
    # noise_model: auto (the position fit once the poses turn out noisy) | none (finite differences only);
    # max_velocity_error (m/s) and max_noisy_steps: readiness of the position fit
    # (blind_planner.models.identification, docs/ARCHITECTURE.md §4.3).
    # bootstrap: the first (prior-less) identification, whose drift the robot cannot cancel for its first
    # m + 1 steps; handover (its fit, once ready, is the prior of the tile the robot is in) | return (the
    # same, but where the drift carried the robot farther from the goal it first drives back, into the
    # start tile or as close to the goal as it started, unless the way back stalls) | start_tile (its
    # model is given to the start tile; the behaviour before issue 11). docs/ARCHITECTURE.md §4.3.
    # hold_in_tile: an identification with a prior postpones (for up to 2 s) an excitation offset whose
    # predicted next state leaves its tile while the centring input alone gains ground, and a tile left
    # twice without its identifier gaining a sample (crossed in one step) is identified from its prior,
    # with the Lipschitz radii as its error bound (issue 11; false: the behaviour before).
    "identification": {"min_samples": 4, "excitation_amplitude": 1.0, "max_condition": 1.0e3,
                       "refit_while_driving": False, "noise_model": "auto", "max_velocity_error": 0.15,
                       "max_noisy_steps": 200, "bootstrap": "return", "hold_in_tile": True},
    # max_dropout_steps: consecutive missing poses in observed tiles bridged by dead reckoning
    # (blind_planner.cores.dead_reckoning); 0 = every missing pose is sight loss (the paper). 3 from
    # the loss figures (docs/RELIABILITY.md, docs/ARCHITECTURE.md §4.10): at 40 % loss 0 fails 10/10
    # runs, 3 succeeds 9/10 and 6 8/10; no effect without pose loss.
    # realtime_wait_fraction: real time only; the longest a control period waits for its ticks, as a
    # fraction of the wall period dt / real_time_factor (blind_planner.cores.realtime,
    # docs/ARCHITECTURE.md §3 "Real time").
    # final_approach: tile_invariant (bounded least squares that keeps the next state in the target tile,
    # docs/ARCHITECTURE.md §4.9) | least_squares (the input box only; the behaviour before issue 11).
    # unidentified_tiles: cross_certified (a tile whose policy action is certified by the Lipschitz
    # prediction is crossed with that certificate's reach law, identified only if the robot is still in it
    # when the fit is ready; docs/ARCHITECTURE.md §4.9 "Crossing on a prediction") | identify (every
    # observed tile is identified on entry; the paper).
    "control": {"rate_hz": 20.0, "blind_watchdog_s": 30.0, "max_dropout_steps": 3,
                "realtime_wait_fraction": 0.5, "final_approach": "tile_invariant",
                "unidentified_tiles": "cross_certified"},
    "sim": {
        "lockstep": True,
        "real_time_factor": 0.0,
        "seed": 0,
        "max_sim_time": 2000.0,
        "tracking": "kinematic",     # kinematic | dynamic
        "command_timeout_s": 0.5,
        "altitude": 1.0,
        "gui": False,
    },
    "gate": {"noise_std": 0.0, "drop_probability": 0.0, "seed": 0},
}

REQUIRED = ("workspace", "input_bounds", "start", "target")

# Resource bounds checked before any process starts (docs/ARCHITECTURE.md §6.1): a scenario that
# passes validation cannot exhaust memory or hang a node by its size alone.
#: Largest scenario file read (bytes); the shipped ones are about 2 KiB.
MAX_FILE_BYTES = 1 << 20
#: Deepest YAML nesting and most YAML nodes (aliases counted as often as they are expanded).
MAX_YAML_DEPTH = 32
MAX_YAML_NODES = 100_000
#: Most tiles of side h_min that may cover the workspace (the partition's worst case).
MAX_FINE_TILES = 100_000
#: Control rate bounds (Hz): the period is an integer number of nanoseconds, at least 1 ms.
MIN_RATE_HZ, MAX_RATE_HZ = 0.1, 1000.0
#: Most Monte-Carlo samples per blind-tile facet (memory grows linearly with it).
MAX_N_SAMPLES = 1_000_000
#: State dimensions the simulator supports (planar n = 2; n = 3 flies at the state's z).
SIM_DIMENSIONS = (1, 2, 3)
#: Longest run (sim seconds): about 11.6 days.
MAX_SIM_TIME_S = 1e6
#: Longest value text echoed in an error message (characters), and the longest scenario name.
MAX_ECHO = 200
#: goal_pose's history depth (nodes.common.GOAL_DEPTH) minus the target.
MAX_GOAL_CHANGES = 63

_ENUMS = {
    "risk.estimator": ("rollout", "paper"),
    "exploration.uncertified_facets": ("explore", "exclude"),
    "risk.entry_outcomes": ("conditioned", "pooled"),
    "risk.entry_states": ("central", "facet"),
    "risk.theta_inflation": ("identified", "none"),
    "risk.theta_sampling": ("uniform", "empirical", "operating_point"),
    "risk.cost_model": ("recovery", "paper"),
    "risk.schedule": ("robust", "paper"),
    "risk.blind_time": ("mean", "quantile", "margin"),
    "reachability.bounds_reference": ("intersection", "nearest"),
    "reachability.edge_time": ("bound", "nominal"),
    "sim.tracking": ("kinematic", "dynamic"),
    "identification.noise_model": ("auto", "none"),
    "identification.bootstrap": ("handover", "return", "start_tile"),
    "control.final_approach": ("tile_invariant", "least_squares"),
    "control.unidentified_tiles": ("identify", "cross_certified"),
}
_POSITIVE = ("target_tolerance", "partition.coarse_size", "partition.h_min", "exploration.C_u",
             "exploration.beta_u", "control.rate_hz", "control.blind_watchdog_s", "sim.max_sim_time",
             "sim.command_timeout_s", "sim.altitude", "risk.failure_cost", "risk.blind_exit_margin",
             "identification.excitation_amplitude", "identification.max_condition",
             "identification.max_velocity_error")
_NON_NEGATIVE = ("lipschitz.L_df", "lipschitz.L_g", "risk.lambda", "sim.real_time_factor", "gate.noise_std",
                 "reachability.exit_margin", "reachability.side_margin")
_INTEGERS = ("risk.n_samples", "risk.seed", "sim.seed", "gate.seed", "identification.min_samples",
             "control.max_dropout_steps", "identification.max_noisy_steps")
_AT_LEAST = {"identification.min_samples": 3, "identification.max_noisy_steps": 1}
_BOOLS = ("sim.lockstep", "sim.gui", "identification.refit_while_driving", "identification.hold_in_tile")


class ScenarioError(ConfigError):
    """One or more scenario problems; ``problems`` lists ``(key_path, reason)``."""

    def __init__(self, problems: list[tuple[str, str]], source: str = ""):
        self.problems = problems
        where = f" in {source}" if source else ""
        problems = [(_clip(k), _clip(r, 4 * MAX_ECHO)) for k, r in problems]
        self.problems = problems
        lines = [f"invalid scenario{where}:"] + [f"  {k or '<root>'}: {r}" for k, r in problems]
        ConfigError.__init__(self, problems[0][0] if problems else "", "\n".join(lines))
        self.args = ("\n".join(lines),)

    def __str__(self) -> str:
        return self.args[0]


def _clip(text: str, limit: int = MAX_ECHO) -> str:
    """``text`` cut to ``limit`` characters, so a huge value is never echoed whole."""
    text = str(text)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _get(d: dict, path: str) -> Any:
    cur: Any = d
    for part in path.split("."):
        cur = cur[part]
    return cur


def _merge_defaults(raw: dict, defaults: dict, prefix: str, problems: list) -> dict:
    out: dict = {}
    for key, value in raw.items():
        path = f"{prefix}{key}"
        if key not in defaults and not (prefix == "" and key in REQUIRED):
            known = sorted(list(defaults) + (list(REQUIRED) if not prefix else []))
            problems.append((path, f"unknown key (known: {known})"))
            continue
        if key in defaults and isinstance(defaults[key], dict):
            if not isinstance(value, dict):
                problems.append((path, f"expected a mapping, got {type(value).__name__}"))
                continue
            out[key] = _merge_defaults(value, defaults[key], f"{path}.", problems)
        else:
            out[key] = value
    for key, value in defaults.items():
        if key not in out and f"{prefix}{key}" not in {p for p, _ in problems}:
            out[key] = copy.deepcopy(value)
    return out


def _get_number(d: dict, path: str) -> float | None:
    """The number at ``path`` if it is a finite number there, else None."""
    try:
        v = _get(d, path)
    except (KeyError, TypeError):
        return None
    return float(v) if _is_number(v) else None


def _is_number(v: Any) -> bool:
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an int beyond float range
        return False


def _check_box(value: Any, path: str, problems: list, n: int | None = None) -> np.ndarray | None:
    if not isinstance(value, list) or not value or not all(isinstance(r, list) and len(r) == 2 for r in value):
        problems.append((path, "expected a box: a list of [lo, hi] pairs, one per dimension"))
        return None
    if not all(_is_number(v) for r in value for v in r):
        problems.append((path, "box bounds must be finite numbers"))
        return None
    arr = np.asarray(value, dtype=float)
    if n is not None and arr.shape[0] != n:
        problems.append((path, f"wrong shape: expected {n} [lo, hi] pairs (state dimension {n}), got {arr.shape[0]}"))
        return None
    for i, (lo, hi) in enumerate(arr):
        if lo >= hi:
            problems.append((f"{path}[{i}]", f"lower bound {lo:g} is not below upper bound {hi:g}"))
            return None
    return arr


def _check_point(value: Any, path: str, n: int, problems: list) -> np.ndarray | None:
    if not isinstance(value, list) or len(value) != n or not all(_is_number(v) for v in value):
        problems.append((path, f"expected a list of {n} finite numbers (state dimension {n})"))
        return None
    return np.asarray(value, dtype=float)


def _check_goal_changes(changes: Any, n: int, ws: np.ndarray, blind: list[np.ndarray], sc: dict,
                        problems: list) -> None:
    """``goal_changes``: a list of {at_s, goal}; each goal valid like ``target``, at_s within the run."""
    if not isinstance(changes, list):
        problems.append(("goal_changes", "expected a list of {at_s: seconds, goal: [..]} mappings"))
        return
    if len(changes) > MAX_GOAL_CHANGES:
        problems.append(("goal_changes", f"at most {MAX_GOAL_CHANGES} goal changes (goal_pose keeps "
                                         f"{MAX_GOAL_CHANGES + 1} goals for late joiners), got {len(changes)}"))
    max_t = _get(sc, "sim.max_sim_time") if isinstance(sc.get("sim"), dict) else None
    for i, change in enumerate(changes):
        path = f"goal_changes[{i}]"
        if not isinstance(change, dict) or set(change) != {"at_s", "goal"}:
            problems.append((path, f"expected a mapping with exactly the keys at_s and goal, got {change!r}"))
            continue
        at = change["at_s"]
        if not _is_number(at) or at <= 0:
            problems.append((f"{path}.at_s", f"must be a positive number of seconds, got {at!r}"))
        elif _is_number(max_t) and at >= max_t:
            problems.append((f"{path}.at_s", f"{at} s is not before sim.max_sim_time = {max_t} s"))
        goal = _check_point(change["goal"], f"{path}.goal", n, problems)
        if goal is None:
            continue
        reason = goal_problem(goal, Box(ws[:, 0], ws[:, 1]), [Box(b[:, 0], b[:, 1]) for b in blind])
        if reason is not None:
            problems.append((f"{path}.goal", reason))


_DYNAMICS_CHECKS: dict[tuple, tuple[int, tuple[str, str] | None]] = {}


def _check_dynamics(key: str, spec: Any, n: int, workspace: tuple | None) -> tuple[int, tuple[str, str] | None]:
    """``(m, problem or None)`` for a dynamics spec; remembered by ``(key, n, workspace)`` (``key``: the
    spec's repr) for the last few specs, since compiling the expressions dominates validation time."""
    from blind_planner.models.true_dynamics import ControlAffineDynamics

    cache_key = (key, n, workspace)
    if cache_key not in _DYNAMICS_CHECKS:
        try:
            dyn = ControlAffineDynamics.from_spec(spec, n)
            result = dyn.m, None if workspace is None else dyn.first_nonfinite(np.asarray(workspace))
        except ConfigError as exc:
            result = 0, (exc.key_path, exc.reason)
        if len(_DYNAMICS_CHECKS) >= 32:
            _DYNAMICS_CHECKS.pop(next(iter(_DYNAMICS_CHECKS)))
        _DYNAMICS_CHECKS[cache_key] = result
    return _DYNAMICS_CHECKS[cache_key]


def validate(raw: Any, source: str = "") -> dict:
    """Return the resolved scenario (defaults filled in) or raise ScenarioError listing every problem."""
    problems: list[tuple[str, str]] = []
    if not isinstance(raw, dict):
        raise ScenarioError([("", f"a scenario must be a mapping, got {type(raw).__name__}")], source)
    for key in REQUIRED:
        if key not in raw:
            problems.append((key, "required key is missing"))
    sc = _merge_defaults(raw, DEFAULTS, "", problems)
    bad_paths = {p for p, _ in problems}

    def check(paths: tuple, pred: Callable[[Any], bool], reason: str) -> None:
        for p in paths:
            if p in bad_paths or p.split(".")[0] in bad_paths:
                continue
            try:
                v = _get(sc, p)
            except (KeyError, TypeError):
                continue
            if not pred(v):
                problems.append((p, f"{reason}, got {v!r}"))

    rk = sc.get("risk")
    resolved = isinstance(rk, dict) and rk.get("entry_outcomes", "") is None
    if resolved:   # the documented default (DEFAULTS)
        rk["entry_outcomes"] = "pooled" if rk.get("estimator") == "paper" else "conditioned"
    if isinstance(rk, dict) and rk.get("entry_states") == "facet" and rk.get("entry_outcomes") == "pooled":
        why = " (unset: resolved from risk.estimator: paper)" if resolved else ""
        problems.append(("risk.entry_states", "facet places the entry states of conditioned outcomes; it needs "
                                              f"risk.entry_outcomes: conditioned, got entry_outcomes pooled{why}"))
    law = rk.get("theta_sampling") if isinstance(rk, dict) else None
    if law in ("empirical", "operating_point") and rk.get("theta_inflation") == "none":
        problems.append(("risk.theta_sampling", f"{law} needs risk.theta_inflation: identified (its law comes "
                                                "from the cross-tile prediction errors), got theta_inflation none"))
    check(_POSITIVE, lambda v: _is_number(v) and v > 0, "must be a positive number")
    check(_NON_NEGATIVE, lambda v: _is_number(v) and v >= 0, "must be a non-negative number")
    check(_INTEGERS, lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
          "must be a non-negative integer")
    check(_BOOLS, lambda v: isinstance(v, bool), "must be true or false")
    check(("gate.drop_probability",), lambda v: _is_number(v) and 0 <= v < 1, "must be a probability in [0, 1)")
    check(("exploration.p_prior",), lambda v: _is_number(v) and 0 < v < 1, "must be a probability in (0, 1)")
    check(("risk.time_quantile",), lambda v: _is_number(v) and 0 < v <= 1,
          "must be a quantile level in (0, 1] (0.9: the time 90 % of the rollouts' exits stay within)")
    check(("risk.min_success_probability",), lambda v: _is_number(v) and 0 <= v <= 1,
          "must be a probability in [0, 1] (0 accepts every policy)")
    check(("control.realtime_wait_fraction",), lambda v: _is_number(v) and 0 < v <= 1,
          "must be a fraction of the control period in (0, 1]")
    check(("reachability.exit_margin",), lambda v: not _is_number(v) or v > 0,
          "must be positive (the strict '>' of eq. reachOriginal1 needs a margin)")
    sim = sc.get("sim") if isinstance(sc.get("sim"), dict) else {}
    if sim.get("lockstep") is False and _is_number(sim.get("real_time_factor")) and sim["real_time_factor"] == 0:
        problems.append(("sim.lockstep", "false needs sim.real_time_factor > 0 (real-time mode); "
                                         "real_time_factor 0 means lockstep"))
    check(("name",), lambda v: isinstance(v, str) and 0 < len(v) <= MAX_ECHO,
          f"must be a non-empty string of at most {MAX_ECHO} characters")
    check(("sim.max_sim_time",), lambda v: not _is_number(v) or v <= MAX_SIM_TIME_S,
          f"must be at most {MAX_SIM_TIME_S:g} s")
    for path, allowed in _ENUMS.items():
        check((path,), lambda v, a=allowed: v in a, f"must be one of {list(allowed)}")
    check(("risk.n_samples",), lambda v: not isinstance(v, int) or v >= 100, "must be at least 100")
    check(("risk.n_samples",), lambda v: not isinstance(v, int) or v <= MAX_N_SAMPLES,
          f"must be at most {MAX_N_SAMPLES}")
    check(("control.rate_hz",), lambda v: not _is_number(v) or v <= 0 or MIN_RATE_HZ <= v <= MAX_RATE_HZ,
          f"must be between {MIN_RATE_HZ:g} and {MAX_RATE_HZ:g} Hz")
    for path, low in _AT_LEAST.items():
        check((path,), lambda v, lo=low: not isinstance(v, int) or v >= lo, f"must be at least {low}")

    ws = _check_box(sc.get("workspace"), "workspace", problems) if "workspace" in sc else None
    if ws is not None and ws.shape[0] not in SIM_DIMENSIONS:
        problems.append(("workspace", f"the simulator supports {list(SIM_DIMENSIONS)} state dimensions, "
                                      f"got {ws.shape[0]}"))
        ws = None
    n = ws.shape[0] if ws is not None else None
    if n is not None and n != 2 and sim.get("tracking") == "dynamic":
        problems.append(("sim.tracking", f"dynamic tracking needs a planar state (n = 2), got n = {n}"))
    h_min = _get(sc, "partition.h_min") if isinstance(sc.get("partition"), dict) else None
    if ws is not None and _is_number(h_min) and h_min > 0:
        fine = float(np.prod(np.ceil((ws[:, 1] - ws[:, 0]) / h_min)))
        if fine > MAX_FINE_TILES:
            problems.append(("partition.h_min", f"{h_min:g} m would allow {fine:.3g} tiles on this workspace; "
                                                f"at most {MAX_FINE_TILES} (raise h_min)"))
    rate, max_t = _get_number(sc, "control.rate_hz"), _get_number(sc, "sim.max_sim_time")
    if rate and max_t and MIN_RATE_HZ <= rate and max_t < 1.0 / rate:
        problems.append(("sim.max_sim_time", f"{max_t:g} s is shorter than one control period ({1.0 / rate:g} s)"))
    ub = _check_box(sc.get("input_bounds"), "input_bounds", problems) if "input_bounds" in sc else None
    if ub is not None and not np.all((ub[:, 0] <= 0) & (ub[:, 1] >= 0)):
        problems.append(("input_bounds", "the input box must contain u = 0 (the hover command)"))
    blind: list[np.ndarray] = []
    if n is not None:
        regions = sc.get("blind_regions")
        if not isinstance(regions, list):
            problems.append(("blind_regions", "expected a list of boxes"))
        else:
            for i, b in enumerate(regions):
                arr = _check_box(b, f"blind_regions[{i}]", problems, n)
                if arr is not None:
                    if np.any(arr[:, 0] < ws[:, 0]) or np.any(arr[:, 1] > ws[:, 1]):
                        problems.append((f"blind_regions[{i}]", "box reaches outside the workspace"))
                    blind.append(arr)
        for key in ("start", "target"):
            if key not in sc:
                continue
            p = _check_point(sc[key], key, n, problems)
            if p is None:
                continue
            if np.any(p < ws[:, 0]) or np.any(p > ws[:, 1]):
                problems.append((key, f"{p.tolist()} is outside the workspace {ws.tolist()}"))
            for i, b in enumerate(blind):
                if np.all(p >= b[:, 0]) and np.all(p <= b[:, 1]):
                    problems.append((key, f"{p.tolist()} lies in blind_regions[{i}]; the paper's Assumption 3 "
                                          "requires start and target in the observed region"))
        _check_goal_changes(sc.get("goal_changes"), n, ws, blind, sc, problems)
        if ub is not None and "dynamics" not in bad_paths:
            m, dynamics_problem = _check_dynamics(repr(sc["dynamics"]), sc["dynamics"], n,
                                                  tuple(map(tuple, ws.tolist())) if ws is not None else None)
            if dynamics_problem is not None:
                problems.append(dynamics_problem)
            elif m != ub.shape[0]:
                problems.append(("input_bounds", f"wrong shape: dynamics has m = {m} inputs but "
                                                 f"input_bounds has {ub.shape[0]} pairs"))
        ps = sc.get("partition", {})
        if _is_number(ps.get("h_min")) and _is_number(ps.get("coarse_size")) and ps["h_min"] > ps["coarse_size"]:
            problems.append(("partition.h_min", f"h_min {ps['h_min']} exceeds coarse_size {ps['coarse_size']}"))
    if problems:
        raise ScenarioError(problems, source)
    return sc


def parse_override(text: str) -> tuple[str, Any]:
    """``"risk.lambda=300"`` -> ``("risk.lambda", 300)``; the value is read as YAML."""
    if "=" not in text:
        raise ConfigError("--set", f"expected key.path=value, got {text!r}")
    key, value = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError("--set", f"bad key path {key!r} in {text!r}")
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError as exc:
        raise ConfigError(key, f"value {_clip(repr(value))} is not valid YAML: {exc}") from None
    if isinstance(parsed, str) and _FLOAT_TEXT.fullmatch(parsed.strip()):
        parsed = float(parsed)  # YAML 1.1 reads "1e5" (no dot) as a string; a user means the number
    return key, parsed


_FLOAT_TEXT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    out = copy.deepcopy(raw)
    for text in overrides:
        key, value = parse_override(text)
        cur = out
        parts = key.split(".")
        for part in parts[:-1]:
            if not isinstance(cur.get(part, {}), dict):
                raise ConfigError(key, f"{part!r} is not a mapping, cannot set {key}")
            cur = cur.setdefault(part, {})
        cur[parts[-1]] = value
    return out


def _check_yaml_shape(text: str, where: str) -> None:
    """Refuse YAML nested deeper than MAX_YAML_DEPTH or with more than MAX_YAML_NODES nodes once its
    aliases are expanded (an alias bomb), from the event stream, before anything is built."""
    depth, total = 0, 0
    sizes: dict[str, int] = {}
    open_collections: list[tuple[str | None, int]] = []  # (anchor, total when it opened)
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.AliasEvent):
            total += sizes.get(event.anchor, 1)
        elif isinstance(event, (yaml.ScalarEvent, yaml.SequenceStartEvent, yaml.MappingStartEvent)):
            total += 1
            if isinstance(event, yaml.ScalarEvent):
                if event.anchor:
                    sizes[event.anchor] = 1
            else:
                depth += 1
                open_collections.append((event.anchor, total - 1))
                if depth > MAX_YAML_DEPTH:
                    raise ConfigError("", f"{where} is nested deeper than {MAX_YAML_DEPTH} levels")
        elif isinstance(event, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
            depth -= 1
            anchor, start = open_collections.pop()
            if anchor:
                sizes[anchor] = total - start
        if total > MAX_YAML_NODES:
            raise ConfigError("", f"{where} has more than {MAX_YAML_NODES} YAML nodes once its aliases "
                                  "are expanded (an alias bomb?)")


def read_yaml(path: str | Path) -> Any:
    """Read a scenario file: at most MAX_FILE_BYTES of UTF-8 YAML, bounded in depth and size."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError("", f"cannot read scenario file {path}: {exc.strerror}") from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError("", f"scenario file {path} is larger than {MAX_FILE_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError("", f"scenario file {path} is not UTF-8 text (byte {exc.start})") from None
    return parse_yaml(text, str(path))


def parse_yaml(text: str, where: str = "scenario") -> Any:
    """YAML text to data with the bounds of :func:`read_yaml`; ConfigError for anything wrong."""
    try:
        _check_yaml_shape(text, where)
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError("", f"{where} is not valid YAML: {_clip(str(exc), 4 * MAX_ECHO)}") from None
    except (RecursionError, MemoryError, ValueError, OverflowError) as exc:
        raise ConfigError("", f"{where} cannot be read as YAML ({type(exc).__name__})") from None


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; ``data`` is the fully resolved mapping (what metrics.json stores)."""

    data: dict

    @classmethod
    def load(cls, path: str | Path, overrides: list[str] | None = None) -> Scenario:
        raw = read_yaml(path)
        if isinstance(raw, dict) and overrides:
            raw = apply_overrides(raw, overrides)
        return cls(validate(raw, str(path)))

    @classmethod
    def from_dict(cls, raw: dict, overrides: list[str] | None = None) -> Scenario:
        if overrides:
            raw = apply_overrides(raw, overrides)
        return cls(validate(raw))

    def __getitem__(self, path: str) -> Any:
        return _get(self.data, path)

    @property
    def n(self) -> int:
        return len(self.data["workspace"])

    @property
    def m(self) -> int:
        return len(self.data["input_bounds"])

    @property
    def workspace(self) -> Box:
        return Box.from_bounds(self.data["workspace"])

    @property
    def input_box(self) -> Box:
        return Box.from_bounds(self.data["input_bounds"])

    @property
    def blind_regions(self) -> list[Box]:
        return [Box.from_bounds(b) for b in self.data["blind_regions"]]

    @property
    def start(self) -> np.ndarray:
        return np.asarray(self.data["start"], dtype=float)

    @property
    def target(self) -> np.ndarray:
        return np.asarray(self.data["target"], dtype=float)

    @property
    def goal_changes(self) -> list[tuple[int, np.ndarray]]:
        """``goal_changes`` as (stamp in ns, goal ``(n,)``), in the order given."""
        return [(int(round(float(c["at_s"]) * 1e9)), np.asarray(c["goal"], dtype=float))
                for c in self.data["goal_changes"]]

    @property
    def period_ns(self) -> int:
        """Control period in integer nanoseconds: the lockstep stamp unit (t_k = k * period_ns)."""
        return int(round(1e9 / float(self.data["control"]["rate_hz"])))

    @property
    def max_sim_time_ns(self) -> int:
        """``sim.max_sim_time`` in integer nanoseconds (the run's sim-time horizon)."""
        return int(round(float(self.data["sim"]["max_sim_time"]) * 1e9))

    @property
    def max_steps(self) -> int:
        """The run's time limit as a step index: the first step ``k`` with ``k * period_ns >= max_sim_time_ns``.

        ``ceil(max_sim_time_ns / period_ns)`` in integer arithmetic. Step ``max_steps`` is the last pose
        published and checked (the run ends there as a timeout unless it ended before), so a run
        integrates at most ``max_steps`` control periods. The simulator node, the in-process loop and
        the run tracker all use this one rule.
        """
        return -(-self.max_sim_time_ns // self.period_ns)

    @property
    def max_stamp_ns(self) -> int:
        """Stamp of step :attr:`max_steps` (ns): the time-limit stamp of every run."""
        return self.max_steps * self.period_ns

    @property
    def dt(self) -> float:
        """Control period in seconds, ``period_ns * 1e-9``."""
        return self.period_ns * 1e-9

    def dynamics(self):
        """True dynamics: for the simulator and tests only, never for the planner."""
        from blind_planner.models.true_dynamics import ControlAffineDynamics
        return ControlAffineDynamics.from_spec(self.data["dynamics"], self.n)

    def dump(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(yaml.safe_dump(self.data, sort_keys=False))
        return path


NODE_NAMES = ("quadrotor_sim", "observation_gate", "identification", "ssp_planner", "controller")


def node_parameters(scenario: Scenario, scenario_file: str | Path, monitored: bool = False) -> dict[str, dict]:
    """Flat ROS parameters per node, derived from the scenario.

    ``monitored``: a run monitor also subscribes ``ground_truth/pose``; the simulator then waits for
    two subscribers (gate and monitor) before step 0, so the recording starts at step 0.
    """
    common = {"use_sim_time": True, "scenario_file": str(scenario_file)}
    s = scenario
    return {
        "quadrotor_sim": {**common, "use_sim_time": False, "rate_hz": float(s["control.rate_hz"]),
                          "lockstep": bool(s["sim.lockstep"]), "real_time_factor": float(s["sim.real_time_factor"]),
                          "tracking": s["sim.tracking"], "seed": int(s["sim.seed"]),
                          "command_timeout_s": float(s["sim.command_timeout_s"]), "gui": bool(s["sim.gui"]),
                          "min_pose_subscribers": 2 if monitored else 1, "startup_settle_s": 1.0 if monitored else 0.5},
        "observation_gate": {**common, "noise_std": float(s["gate.noise_std"]),
                             "drop_probability": float(s["gate.drop_probability"]), "seed": int(s["gate.seed"])},
        "identification": {**common},
        "ssp_planner": {**common, "lambda": float(s["risk.lambda"])},
        "controller": {**common},
    }


def node_parameter_files(scenario: Scenario, out_dir: str | Path, monitored: bool = False) -> dict[str, Path]:
    """Write the resolved scenario and one ROS params file per node into ``out_dir``; return the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scenario_file = scenario.dump(out_dir / "scenario.resolved.yaml")
    paths = {}
    for node, params in node_parameters(scenario, scenario_file.resolve(), monitored).items():
        p = out_dir / f"{node}.params.yaml"
        p.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}, sort_keys=True))
        paths[node] = p
    return paths
