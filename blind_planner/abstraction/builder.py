"""Builds the :class:`~blind_planner.abstraction.document.Abstraction` from the partition and the identified
models (the identification node's algorithm, free of ROS).

* Identified observed tiles: facet reachability under the identified model with the side/exit
  margins and the within-tile nonlinear remainder (paper eqs. reachOriginal1-4, docs/ARCHITECTURE.md §9.3);
  a tile identified from noisy poses also carries its identification error bound
  (:class:`~blind_planner.models.identification.IdentificationError`), and its facets are certified for
  every model within it (docs/ARCHITECTURE.md §4.4); certified facets weigh the exit-time bound (paper §III-C).
* Unidentified observed tiles: predicted reachability from the Lipschitz bounds (paper eqs.
  reachableCondition / nonreachableCondition); certified facets weigh the worst-case time bound,
  uncertain ones the exploration weight (paper eq. uncertainWeights).
* Blind tiles: nominal model and vertex inputs by the volume maximisation (paper eq.
  bigOptimization) with the exit margin ``risk.blind_exit_margin``, exit-facet probabilities
  (rollout of the executed schedule by default, the paper's volume ratio kept alongside), and the
  time cost T from the same rollouts (``risk.blind_time``: their mean first-exit time by default, or
  their upper ``risk.time_quantile``, or ``margin``: the worst case over the certified set,
  docs/ARCHITECTURE.md §4.7, §9.8). With ``risk.entry_outcomes: conditioned`` (default) every blind
  action also carries its outcomes and time per entry facet, from rollouts entering through that facet
  (docs/ARCHITECTURE.md §4.7 "Entry-conditioned outcomes"; the pooled ones stay for an unknown entry).

Blind-tile results depend on the tile, the facet and Theta (the nearest identified tile's model and
its distance). They are cached per (tile, facet) and re-solved only when the nearest identified
tile is at most :data:`REFRESH_RATIO` times as far as the one they were solved with: each solve
costs ~0.5 s (volume maximisation plus rollouts), and a slightly closer reference changes Theta's
radii (proportional to the distance, eps_c to its square) little.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from blind_planner.abstraction.document import (
    BOUNDARY,
    CERTIFIED,
    EXCLUDED,
    EXPLORABLE,
    FAILURE,
    UNCERTAIN,
    Abstraction,
    BlindAction,
    ObservedAction,
    TileInfo,
)
from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box
from blind_planner.geometry.partition import Partition, entry_facet_index
from blind_planner.models.affine import AffineModel, ModelSet, lipschitz_radii, predicted_model_set
from blind_planner.models.identification import IdentificationError
from blind_planner.models.prediction_error import (
    OperatingPointLaw,
    PredictionError,
    cross_tile_prediction_error,
    inflated_model_set,
    operating_point_correction,
    radius_law,
)
from blind_planner.reach import edge_weights
from blind_planner.reach import facet as reachability
from blind_planner.reach import predicted as predicted_reachability
from blind_planner.scenario.config import Scenario

#: A blind action is re-solved when its nearest identified tile is at most this fraction as far away.
REFRESH_RATIO = 0.5
#: Slack (m) on that distance test: a re-solve needs the reference closer than the ratio by more than
#: this, so rounding in the distances alone never triggers one.
REFRESH_TOL = 1e-9
#: Relative slack on tile sizes when deciding that a facet is larger than the neighbour's entry facet
#: (tile sizes are powers-of-two fractions of the coarse size; the slack absorbs their rounding).
SIZE_RTOL = 1e-9
#: Exit margin (m/s) of the fit's own test that makes an uncertified facet of an identified tile
#: EXPLORABLE (:meth:`AbstractionBuilder._explorable_facets`, docs/ARCHITECTURE.md §4.11).
EXPLORE_EXIT_MARGIN = 1e-3

#: Blind-facet results of this process by their exact inputs (tile id, box, facet, Theta, input box,
#: margins, risk settings), least recently used dropped first: a facet whose Theta did not change is
#: never solved twice, also across builders (e.g. the runs of one ``compare``). Results are deterministic
#: functions of these inputs, so a hit returns what a solve would.
BLIND_FACET_CACHE_SIZE = 4096
_BLIND_FACET_CACHE: OrderedDict[bytes, BlindFacetSolution | None] = OrderedDict()


def clear_blind_facet_cache() -> None:
    """Forget every cached blind-facet result (benchmarks and tests that time cold solves)."""
    _BLIND_FACET_CACHE.clear()


#: Seed strides of the blind-tile Monte Carlo (:func:`blind_facet_seed`): each (tile, facet) gets its
#: own stream, fixed by the ids alone, so a re-solve or a different build order draws the same
#: samples. 31 * facet <= 31 * (2n - 1) < 7919 for n <= 128, so no two (tile, facet) pairs share a seed.
SEED_TILE_STRIDE = 7919
SEED_FACET_STRIDE = 31


def blind_facet_seed(risk_seed: int, tile_id: int, facet: int) -> int:
    """Seed of the Monte Carlo for ``(tile_id, facet)``: ``risk.seed + 7919 tile_id + 31 facet``."""
    return int(risk_seed) + SEED_TILE_STRIDE * int(tile_id) + SEED_FACET_STRIDE * int(facet)


def blind_entry_seed(risk_seed: int, tile_id: int, facet: int, entry_facet: int) -> list[int]:
    """Seed of the entry-conditioned rollouts of ``(tile_id, facet)`` entered through ``entry_facet``:
    the entropy ``[blind_facet_seed, 1 + entry_facet]`` (a stream of its own, distinct from every int seed)."""
    return [blind_facet_seed(risk_seed, tile_id, facet), 1 + int(entry_facet)]


@dataclass(frozen=True)
class EntryOutcome:
    """Outcomes of one blind action for one entry facet (docs/ARCHITECTURE.md §4.7 "Entry-conditioned outcomes")."""

    p_facets: np.ndarray              # (2n,) exit probability per facet from this entry
    stuck: float
    time_bound: float                 # s, the time cost T from this entry (risk.blind_time)
    expected_time: float = float("nan")
    quantile_time: float = float("nan")


@dataclass(frozen=True)
class BlindFacetSolution:
    """The cached, neighbour-independent result for one (blind tile, exit facet)."""

    time_bound: float                 # s, the time cost T the planner uses (risk.blind_time)
    model: AffineModel                # nominal model
    vertex_inputs: np.ndarray         # (2^n, m)
    p_facets: np.ndarray              # (2n,) exit probability per facet (estimator in use)
    stuck: float                      # probability of no exit within the rollout's time cap
    p_paper: np.ndarray               # (2n,) the paper's volume-ratio estimate
    log_volume_ratio: float
    worst_case_time: float = float("nan")   # s, width / worst-case exit speed over Theta_reach (§9.8)
    expected_time: float = float("nan")     # s, mean first-exit time of the rollouts of the played schedule
    quantile_time: float = float("nan")     # s, their upper risk.time_quantile
    #: entry facet -> outcomes from that entry (risk.entry_outcomes conditioned; empty when pooled)
    entries: dict = field(default_factory=dict)
    certified: ModelSet | None = None       # Theta_reach of the played inputs (``vertex_inputs``)
    volume_inputs: np.ndarray | None = None  # the volume-maximising inputs, when the played ones differ


@dataclass
class BuildStats:
    """What the last build computed (for status and benchmarks)."""

    wall_time_s: float = 0.0
    blind_solved: int = 0
    blind_cached: int = 0
    identified_tiles: int = 0
    predicted_tiles: int = 0
    details: dict = field(default_factory=dict)


def _same_tile(source: Abstraction | None, info: TileInfo) -> TileInfo | None:
    """The tile of ``source`` with ``info``'s id, box and kind (blind or not, unidentified), or None."""
    prev = None if source is None else source.tiles.get(info.tile_id)
    if prev is None or prev.blind != info.blind or prev.model is not None or not (
            np.array_equal(prev.box.lo, info.box.lo) and np.array_equal(prev.box.hi, info.box.hi)):
        return None
    return prev


def _copy_blind_actions(info: TileInfo, source: Abstraction | None, tiles: dict[int, TileInfo]) -> bool:
    """Give ``info`` the blind actions of the same tile in ``source`` whose outcomes all name tiles of
    ``tiles`` or FAILURE; True if any were copied."""
    prev = _same_tile(source, info)
    if prev is None:
        return False
    info.blind_actions = [b for b in prev.blind_actions
                          if b.successor in tiles and all(k == FAILURE or k in tiles for o in
                                                          (b.outcomes, *(b.entry_outcomes or {}).values()) for k in o)]
    return bool(info.blind_actions)


def _copy_predicted(info: TileInfo, source: Abstraction | None, tiles: dict[int, TileInfo]) -> bool:
    """Give an unidentified observed tile the actions and labels of the same tile in ``source`` when
    every successor is still a tile; True if copied."""
    prev = _same_tile(source, info)
    if prev is None or any(a.successor not in tiles for a in prev.observed_actions):
        return False
    info.observed_actions, info.facet_labels = list(prev.observed_actions), list(prev.facet_labels)
    return True


class AbstractionBuilder:
    """Holds the partition and identified models; ``build()`` returns a fresh abstraction."""

    def __init__(self, scenario: Scenario):
        self.s = scenario
        self.input_box = scenario.input_box
        self.L_df = float(scenario["lipschitz.L_df"])
        self.L_g = float(scenario["lipschitz.L_g"])
        self.h_min = float(scenario["partition.h_min"])
        self.blind_boxes = scenario.blind_regions
        self.partition = Partition.coarse(scenario.workspace, float(scenario["partition.coarse_size"]),
                                          self.blind_boxes)
        self.partition.refine_regions(self.blind_boxes, self.h_min)
        self.target = scenario.target   # the goal the partition is refined toward (set_target changes it)
        self.partition.refine_segment(scenario.start, self.target, self.h_min)
        self.models: dict[int, AffineModel] = {}
        #: identification error bounds of the tiles identified from noisy poses (docs/ARCHITECTURE.md §4.3)
        self.errors: dict[int, IdentificationError] = {}
        #: mean input (m/s) of each identified tile's fit, where its velocity is pinned (§4.7 "Sampling Theta")
        self.operating_inputs: dict[int, np.ndarray] = {}
        self.version = 0
        #: (tile, facet) -> (reference distance, result, reference tile id, reference model)
        self._blind_cache: dict[tuple[int, int], tuple] = {}
        self.stats = BuildStats()
        rp = scenario["reachability"]
        self.exit_margin = float(rp["exit_margin"])   # > 0: validation rejects 0 (strict '>')
        self.side_margin = float(rp["side_margin"])
        self.bounds_reference = rp["bounds_reference"]
        #: nominal: observed certified edges cost the model's closed-loop crossing time | bound (the paper's;
        #: docs/ARCHITECTURE.md §4.6)
        self.nominal_edge_time = rp["edge_time"] == "nominal"
        rk = scenario["risk"]
        self.estimator = rk["estimator"]
        #: conditioned: blind outcomes per entry facet too (docs/ARCHITECTURE.md §4.7) | pooled
        self.entry_outcomes = rk["entry_outcomes"]
        self.n_samples = int(rk["n_samples"])
        self.risk_seed = int(rk["seed"])
        self.blind_exit_margin = float(rk["blind_exit_margin"])
        self.robust_schedule = rk["schedule"] == "robust"
        #: identified: blind tiles' Theta inflated by the identification error and the within-tile remainder
        #: (docs/ARCHITECTURE.md §4.7 "Theta from identified models") | none: the paper's radii alone
        self.inflate_theta = rk["theta_inflation"] == "identified"
        #: empirical: the blind rollouts sample Theta with the law of the cross-tile errors (§4.7 "Sampling
        #: Theta", ModelSet.radius_law) | uniform: over the set
        self.empirical_sampling = rk["theta_sampling"] in ("empirical", "operating_point")
        #: operating_point: that law, with the samples pinned at the reference's operating input and
        #: corrected by the cross-tile error (ModelSet.operating_law)
        self.operating_point_sampling = rk["theta_sampling"] == "operating_point"
        #: central | facet: where the conditioned rollouts enter a facet (§4.7 "Entry-conditioned outcomes")
        self.entry_rule = str(rk["entry_states"])
        #: the cross-tile prediction error of the identified models, measured at the last full build
        self._prediction_error = PredictionError()
        #: nominal-model method of the blind facets (blind.nominal_model.METHODS; "alternating_reference"
        #: for the benchmark's baseline)
        self.blind_method = "alternating"
        ex = scenario["exploration"]
        self.C_u, self.beta_u, self.p_prior = float(ex["C_u"]), float(ex["beta_u"]), float(ex["p_prior"])
        self.explore_uncertified = ex["uncertified_facets"] == "explore"
        #: control.unidentified_tiles: cross_certified: predicted certificates keep their vertex controls
        self.cross_certified = scenario["control.unidentified_tiles"] == "cross_certified"
        self.dt = scenario.dt

    # ------------------------------------------------------------------ updates
    def set_target(self, goal, x) -> bool:
        """A new goal: refine along the segment from ``x`` (last known position) to it; True if tiles changed."""
        self.target = np.asarray(goal, dtype=float).copy()
        return self.refine_toward_target(x)

    def refine_toward_target(self, x) -> bool:
        """Refine along the segment from ``x`` to the target (paper §III-B); True if tiles changed.

        Children of an identified tile inherit its model, re-centred (no data are thrown away).
        """
        before = self.partition.version
        created = self.partition.refine_segment(np.asarray(x, dtype=float), self.target, self.h_min)
        for tid in created:
            parent = self.partition.parent_of(tid)
            while parent is not None and parent not in self.models:
                parent = self.partition.parent_of(parent)
            if parent is not None and parent in self.models:
                self.models[tid] = self.models[parent].recentered(self.partition.box(tid).center)
                if parent in self.errors:
                    self.errors[tid] = self.errors[parent]
                if parent in self.operating_inputs:
                    self.operating_inputs[tid] = self.operating_inputs[parent]
        for tid in list(self.models):
            if tid not in self.partition:
                del self.models[tid]
                self.errors.pop(tid, None)
                self.operating_inputs.pop(tid, None)
        return self.partition.version != before

    def add_identified(self, tile_id: int, model: AffineModel, error: IdentificationError | None = None,
                       operating_input=None) -> None:
        """Store a tile's model; ``error``: its identification error bound (None: noise-free fit);
        ``operating_input`` ``(m,)``: the mean input of its fit (None: unknown, taken as zero)."""
        self.models[tile_id] = model.recentered(self.partition.box(tile_id).center)
        if error is None:
            self.errors.pop(tile_id, None)
        else:
            self.errors[tile_id] = error
        if operating_input is None:
            self.operating_inputs.pop(tile_id, None)
        else:
            u = np.asarray(operating_input, dtype=float).reshape(-1)
            if u.shape != (self.input_box.n,) or not np.all(np.isfinite(u)):
                raise ShapeError(f"add_identified: operating_input of tile {tile_id} must be {self.input_box.n} "
                                 f"finite numbers, got {np.asarray(operating_input).tolist()}")
            self.operating_inputs[tile_id] = u

    def operating_input_near(self, x) -> np.ndarray | None:
        """The operating input of the identified tile nearest ``x`` (None: none, or not known)."""
        near = self.nearest_identified(x)
        return None if near is None else self.operating_inputs.get(near[0])

    def prior_radii_for(self, tile_id: int) -> tuple[float, float] | None:
        """``(eps_B, eps_c)`` within which :meth:`prior_for` lies of the tile's true ``(B, c)``.

        The nearest identified tile's identification error (unshifted, zero for a noise-free fit) plus
        the Lipschitz radii between the two centres (paper eq. dynamicsBounds, centred form, with the
        ``A`` error of the reference not bounded, docs/ARCHITECTURE.md §4.3); None without a reference.
        """
        center = self.partition.box(tile_id).center
        near = self.nearest_identified(center)
        if near is None:
            return None
        ref_id, ref = near
        _, eps_B, eps_c = lipschitz_radii(self.L_df, self.L_g, ref.x_ref, center)
        err = self.errors.get(ref_id)
        if err is not None:
            e_B, e_c = err.radii()
            eps_B, eps_c = eps_B + e_B, eps_c + e_c
        return float(eps_B), float(eps_c)

    def nearest_identified(self, x) -> tuple[int, AffineModel] | None:
        """The identified tile whose centre is nearest ``x`` (ties: lowest id)."""
        if not self.models:
            return None
        x = np.asarray(x, dtype=float)
        best = min(self.models, key=lambda t: (float(np.linalg.norm(self.models[t].x_ref - x)), t))
        return best, self.models[best]

    def prior_for(self, tile_id: int) -> AffineModel | None:
        """Prior model for identifying ``tile_id``: the nearest identified tile's model, re-centred."""
        box = self.partition.box(tile_id)
        near = self.nearest_identified(box.center)
        return None if near is None else near[1].recentered(box.center)

    def model_sets(self, center) -> list[ModelSet]:
        """Theta candidates for a tile centred at ``center`` (paper eq. dynamicsBounds, centred form)."""
        if not self.models:
            return []
        if self.bounds_reference == "nearest":
            return [predicted_model_set(self.nearest_identified(center)[1], center, self.L_df, self.L_g)]
        return [predicted_model_set(m, center, self.L_df, self.L_g) for _, m in sorted(self.models.items())]

    # ------------------------------------------------------------------ build
    def snapshot(self) -> AbstractionBuilder:
        """A copy whose :meth:`build` gives the abstraction this builder would build now, as the next
        version, while this one goes on changing (real time: built on a worker thread,
        docs/ARCHITECTURE.md §3 "Real time").

        The partition is copied and the model and error tables too (models themselves are never
        mutated); the blind-facet cache is shared, so only one thread may build at a time.
        """
        snap = copy.copy(self)
        snap.partition = copy.deepcopy(self.partition)
        snap.models, snap.errors = dict(self.models), dict(self.errors)
        snap.operating_inputs = dict(self.operating_inputs)
        snap.target = np.array(self.target, dtype=float)
        self.version += 1          # the snapshot's build takes this version number
        return snap

    def build(self, stamp_ns: int = 0, solve_blind: bool = True, blind_from: Abstraction | None = None) -> Abstraction:
        """The abstraction of the current partition and models, as the next version.

        ``solve_blind`` False (real time's quick build, docs/ARCHITECTURE.md §3 "Real time"): only
        the identified tiles (and unidentified tiles new since ``blind_from``, the newest fully built
        abstraction) are computed. The other unidentified tiles keep their actions from
        ``blind_from`` (same id and box, successors still tiles), and its blind tiles their blind
        actions whose outcomes all name current tiles (none otherwise, until the full build that
        follows). The Lipschitz predictions and blind solutions are thus those of the models the full
        build had: stale by up to one full build.
        """
        t0 = time.perf_counter()
        self.version += 1
        p = self.partition
        ids = p.tile_ids()
        infos = {tid: TileInfo(tid, p.box(tid), p.is_blind(tid), self.models.get(tid)) for tid in ids}
        stats = BuildStats()
        ident = [t for t in ids if not infos[t].blind and t in self.models]
        pred = [t for t in ids if not infos[t].blind and t not in self.models]
        if not solve_blind:   # quick build: unidentified tiles as in the newest full build where unchanged
            copied = {t for t in pred if _copy_predicted(infos[t], blind_from, infos)}
            pred = [t for t in pred if t not in copied]
            stats.details["predicted_copied"] = len(copied)
        blind = [t for t in ids if infos[t].blind]
        labels: dict[int, list[str]] = {}
        exit_time: dict[int, np.ndarray] = {}
        controls: dict[int, np.ndarray] = {}
        exact = [t for t in ident if t not in self.errors]
        if exact:
            lo = np.array([p.box(t).lo for t in exact])
            hi = np.array([p.box(t).hi for t in exact])
            batch = reachability.ModelBatch.from_models([self.models[t] for t in exact])
            rem = reachability.tile_remainder(lo, hi, batch.x_ref, self.input_box, self.L_df, self.L_g)
            fr = reachability.facet_reachability(lo, hi, batch, self.input_box, exit_margin=self.exit_margin,
                                                 side_margin=self.side_margin, remainder=rem)
            times = self._edge_times(lo, hi, batch, fr.vertex_controls, fr.exit_speed_guaranteed)
            for i, t in enumerate(exact):
                labels[t] = [CERTIFIED if fr.feasible[i, k] else EXCLUDED for k in range(2 * p.n)]
                controls[t] = fr.vertex_controls[i]
                exit_time[t] = np.where(fr.feasible[i], times[i], np.inf)
        for t in ident:
            if t in self.errors:
                feasible, controls[t], times = self._certify_with_error(p.box(t), self.models[t], self.errors[t])
                labels[t] = [CERTIFIED if feasible[k] else EXCLUDED for k in range(2 * p.n)]
                exit_time[t] = np.where(feasible, times, np.inf)
        uncertified = [t for t in ident
                       if any(label == EXCLUDED and p.neighbors(t, k) for k, label in enumerate(labels[t]))]
        explorable = self._explorable_facets(uncertified, labels, controls) if self.explore_uncertified else 0
        stats.identified_tiles = len(ident)
        if solve_blind:   # the identified models' cross-tile error: blind tiles' Theta and predicted crossings
            self._prediction_error = cross_tile_prediction_error(self.models, self.L_df, self.L_g, self.input_box) \
                if self.inflate_theta else PredictionError()
        if pred:
            lab, times, pred_controls = self._predicted_labels(pred)
            labels.update(lab)
            exit_time.update(times)
            controls.update(pred_controls)
        stats.predicted_tiles = len(pred)
        # Observed actions: one per (facet, neighbour); exploration weights need the graph first.
        edges = []   # (tile, facet, neighbour, label)
        for t in ident + pred:
            for k in range(2 * p.n):
                nbrs = p.neighbors(t, k)
                if not nbrs:
                    labels[t][k] = BOUNDARY
                    continue
                if labels[t][k] == EXCLUDED:
                    continue
                for nb in nbrs:
                    label = labels[t][k]
                    if label != EXPLORABLE and (len(nbrs) > 1 or self._facet_larger(t, k, nb.tile_id)):
                        label = UNCERTAIN   # paper §III-C: facet larger than the neighbour's entry facet
                    edges.append((t, k, nb.tile_id, label))
        if edges:
            e_from = np.array([e[0] for e in edges])
            e_to = np.array([e[2] for e in edges])
            unc = np.array([e[3] == UNCERTAIN for e in edges])
            length = np.array([p.box(e[0]).size[e[1] // 2] for e in edges])
            w_unc = edge_weights.uncertain_edge_weights(e_from, e_to, unc, length, self.C_u, self.beta_u,
                                                        self.p_prior)
            explore = np.array([e[3] == EXPLORABLE for e in edges])
            if explore.any():
                # EXPLORABLE edges weighed as uncertain ones (paper §III-C); computed apart so that the
                # weights of the other uncertain edges stay what they are without them
                w_exp = edge_weights.uncertain_edge_weights(e_from, e_to, unc | explore, length, self.C_u,
                                                            self.beta_u, self.p_prior)
                w_unc = np.where(explore, w_exp, w_unc)
            for i, (t, k, nb, label) in enumerate(edges):
                cost = float(exit_time[t][k]) if label == CERTIFIED else float(w_unc[i])
                vc = controls[t][k] if t in controls else None
                if vc is not None and not np.all(np.isfinite(vc)):
                    vc = None
                infos[t].observed_actions.append(ObservedAction(k, nb, label, cost, vc))
        for t in ident + pred:
            infos[t].facet_labels = labels[t]
        stats.details["explorable_facets"] = explorable
        if solve_blind:
            stats.details["prediction_error"] = self._prediction_error.to_dict()
            for t in blind:
                self._blind_tile(infos[t], stats)
        else:
            stats.details["blind_copied"] = sum(_copy_blind_actions(infos[t], blind_from, infos) for t in blind)
            stats.details["blind_pending"] = len(blind)
        stats.wall_time_s = time.perf_counter() - t0
        self.stats = stats
        target_tile = p.locate(self.target)
        return Abstraction(self.version, stamp_ns, infos, target_tile, p.version)

    def certified_exits(self, tile_id: int, model: AffineModel, error: IdentificationError | None = None) -> np.ndarray:
        """(2n,) bool: the facets of ``tile_id`` with a neighbour that ``model`` (with ``error``) would certify.

        Lets the identification core keep collecting samples while a noisy fit's bound still excludes
        every exit that the fit itself would allow (docs/ARCHITECTURE.md §4.3).
        """
        box = self.partition.box(tile_id)
        model = model.recentered(box.center)
        if error is None:
            rem = reachability.tile_remainder(box.lo[None], box.hi[None], model.x_ref[None], self.input_box,
                                              self.L_df, self.L_g)
            feasible = reachability.facet_reachability(
                box.lo[None], box.hi[None], reachability.ModelBatch.from_models([model]), self.input_box,
                exit_margin=self.exit_margin, side_margin=self.side_margin, remainder=rem).feasible[0]
        else:
            feasible = self._certify_with_error(box, model, error)[0]
        return np.array([bool(feasible[k]) and bool(self.partition.neighbors(tile_id, k))
                         for k in range(2 * self.partition.n)])

    def _certify_with_error(self, box: Box, model: AffineModel, error: IdentificationError):
        """Facet reachability of a noisily identified tile for every model within its error bound.

        Paper eqs. reachOriginal1-4 with the margins and the within-tile remainder as for any identified
        tile, plus the worst case of the identification error at each vertex control:
        ``eps_c + eps_B ||u_j - u_ref||`` (docs/ARCHITECTURE.md §4.4). Solved as the robust vertex
        conditions over Frobenius balls (:func:`reach.facet.robust_facet_reachability`) in the shifted input
        ``u - u_ref``, whose norm is bounded on cells split at the origin. Returns ``(feasible (2n,),
        vertex controls (2n, 2^n, m), exit-time bounds (2n,))``.
        """
        u_ref = np.asarray(error.u_ref, dtype=float)
        shifted = AffineModel(model.A, model.B, model.c + model.B @ u_ref, model.x_ref)
        ubox = Box(self.input_box.lo - u_ref, self.input_box.hi - u_ref)
        lo, hi = box.lo[None], box.hi[None]
        rem = reachability.tile_remainder(lo, hi, model.x_ref[None], self.input_box, self.L_df, self.L_g)
        fr = reachability.robust_facet_reachability(
            lo, hi, reachability.ModelBatch.from_models([shifted]), np.array([0.0, error.eps_B, error.eps_c]),
            ubox, exit_margin=self.exit_margin, side_margin=self.side_margin, remainder=rem,
            cells=reachability.input_cells_about_origin(ubox))
        controls = fr.vertex_controls[0] + u_ref
        times = self._edge_times(lo, hi, reachability.ModelBatch.from_models([model]), controls[None],
                                 fr.exit_speed_guaranteed)
        return fr.feasible[0], controls, times[0]

    def _edge_times(self, lo, hi, batch, vertex_controls, exit_speed_guaranteed) -> np.ndarray:
        """(T, 2n) time costs of certified observed edges: the paper's bound (§III-C), or with
        ``reachability.edge_time: nominal`` the model's closed-loop crossing time (docs/ARCHITECTURE.md §4.6)."""
        if not self.nominal_edge_time:
            return edge_weights.certified_time_bound(lo, hi, exit_speed_guaranteed)
        return edge_weights.nominal_crossing_time(lo, hi, batch.A, batch.B, batch.c, batch.x_ref, vertex_controls)

    def _explorable_facets(self, tiles: list[int], labels: dict, controls: dict) -> int:
        """Relabel EXCLUDED facets of identified ``tiles`` that the fit itself reaches as EXPLORABLE.

        The test is the fit's own: paper eqs. reachOriginal1-4 for the identified model alone, exit margin
        :data:`EXPLORE_EXIT_MARGIN`, without the identification error, and without the side margin and
        the within-tile remainder except in tiles at the workspace boundary, where a side exit ends the
        run. Such a facet fails certification only by the margins and bounds, which more samples or
        smaller tiles shrink. Its vertex controls become the fit's. Returns how many were relabelled.
        """
        if not tiles:
            return 0
        p = self.partition
        lo = np.array([p.box(t).lo for t in tiles])
        hi = np.array([p.box(t).hi for t in tiles])
        batch = reachability.ModelBatch.from_models([self.models[t] for t in tiles])
        ws = p.workspace
        at_wall = np.any(np.isclose(lo, ws.lo) | np.isclose(hi, ws.hi), axis=1)
        rem = reachability.tile_remainder(lo, hi, batch.x_ref, self.input_box, self.L_df, self.L_g)
        fr = reachability.facet_reachability(lo, hi, batch, self.input_box, exit_margin=EXPLORE_EXIT_MARGIN,
                                             side_margin=np.where(at_wall, self.side_margin, 0.0),
                                             remainder=np.where(at_wall, rem, 0.0))
        count = 0
        for i, t in enumerate(tiles):
            for k in range(2 * p.n):
                if labels[t][k] == EXCLUDED and fr.feasible[i, k] and p.neighbors(t, k):   # not a boundary facet
                    labels[t][k] = EXPLORABLE
                    controls[t] = np.array(controls[t], dtype=float, copy=True)
                    controls[t][k] = fr.vertex_controls[i, k]
                    count += 1
        return count

    def _facet_larger(self, tile: int, k: int, nbr: int) -> bool:
        mine = self.partition.box(tile)
        theirs = self.partition.box(nbr)
        axis = k // 2
        other = [d for d in range(self.partition.n) if d != axis]
        return bool(np.any(mine.size[other] > theirs.size[other] * (1 + SIZE_RTOL)))

    def _predicted_labels(self, tiles: list[int]):
        """Labels, worst-case exit-time bounds and vertex controls of unidentified observed tiles (paper
        §III-A). The controls (``(2n, 2^n, m)`` per tile, NaN where a facet is not certified, or certified
        from a reference with an identification error bound) hold for every model of the certifying Theta
        (eq. reachableCondition): the reach law a tile can be crossed with before it is identified, kept
        only with ``control.unidentified_tiles: cross_certified`` (docs/ARCHITECTURE.md §4.9; none otherwise,
        so the controller never plays them). With ``risk.theta_inflation: identified`` they must hold for
        the Theta widened by the identified models' cross-tile error (the newest full build's), as a blind
        tile's does: a facet certified only for the paper's radii is planned with but not crossed."""
        p = self.partition
        labels: dict[int, list[str]] = {}
        times: dict[int, np.ndarray] = {}
        controls: dict[int, np.ndarray] = {}
        if not self.models:
            for t in tiles:
                labels[t] = [UNCERTAIN] * (2 * p.n)
                times[t] = np.full(2 * p.n, np.inf)
            return labels, times, controls
        lo = np.array([p.box(t).lo for t in tiles])
        hi = np.array([p.box(t).hi for t in tiles])
        ref_ids = sorted(self.models)
        refs = reachability.ModelBatch.from_models([self.models[t] for t in ref_ids])
        rem = reachability.tile_remainder(lo, hi, 0.5 * (lo + hi), self.input_box, self.L_df, self.L_g)
        res = predicted_reachability.predicted_reachability(
            lo, hi, refs, self.input_box, self.L_df, self.L_g, reference=self.bounds_reference,
            exit_margin=self.exit_margin, side_margin=self.side_margin, remainder=rem)
        tb = edge_weights.certified_time_bound(lo, hi, res.exit_speed_worst - rem[:, None])
        names = {predicted_reachability.CERTIFIED: CERTIFIED, predicted_reachability.UNCERTAIN: UNCERTAIN,
                 predicted_reachability.EXCLUDED: EXCLUDED}
        for i, t in enumerate(tiles):
            labels[t] = [names[int(v)] for v in res.labels[i]]
            certified = res.labels[i] == predicted_reachability.CERTIFIED
            times[t] = np.where(certified, tb[i], np.inf)
            if self.cross_certified:
                # controls to cross with only from a noise-free reference: a noisy one's own bound is not in
                # the predicted Theta (docs/ARCHITECTURE.md §4.9 "Crossing on a prediction")
                exact = self._noise_free_reference(ref_ids, res.reference[i])
                controls[t] = np.where((certified & exact)[:, None, None], res.vertex_controls[i], np.nan)
        if self.cross_certified and controls:
            self._widen_crossing_controls(tiles, lo, hi, refs, ref_ids, rem, controls)
        return labels, times, controls

    def _widen_crossing_controls(self, tiles, lo, hi, refs, ref_ids, rem, controls) -> None:
        """Replace the crossing controls of ``_predicted_labels`` by those certified for the predicted Theta
        widened by the cross-tile error (docs/ARCHITECTURE.md §4.9); NaN where the widened Theta is not
        certified, or only from a noisy reference. No change while the error is zero."""
        err = self._prediction_error
        if err.e_0 <= 0.0 and err.e_A <= 0.0:
            return
        kept = {t: np.isfinite(controls[t]).all(axis=(1, 2)) for t in tiles}
        rows = [i for i, t in enumerate(tiles) if kept[t].any()]
        if not rows:
            return
        wide = predicted_reachability.predicted_reachability(
            lo[rows], hi[rows], refs, self.input_box, self.L_df, self.L_g, reference=self.bounds_reference,
            exit_margin=self.exit_margin, side_margin=self.side_margin, remainder=rem[rows],
            prediction_error=(err.e_0, err.e_A))
        for j, i in enumerate(rows):
            t = tiles[i]
            ok = kept[t] & (wide.labels[j] == predicted_reachability.CERTIFIED) \
                & self._noise_free_reference(ref_ids, wide.reference[j])
            controls[t] = np.where(ok[:, None, None], wide.vertex_controls[j], np.nan)

    def _noise_free_reference(self, ref_ids, reference_row) -> np.ndarray:
        """(2n,) bool: facets decided by a reference identified without an error bound; crossing controls come
        only from those (a noisy reference's own bound is not in the predicted Theta, docs/ARCHITECTURE.md §4.9)."""
        return np.array([r >= 0 and ref_ids[r] not in self.errors for r in reference_row])

    def _blind_tile(self, info: TileInfo, stats: BuildStats) -> None:
        """Nominal model, inputs, outcomes and time bound for every facet of a blind tile (paper §IV-A)."""
        p = self.partition
        box = info.box
        near = self.nearest_identified(box.center)
        labels = []
        # entry facets with a neighbour: where the tile can be entered from (conditioned outcomes only)
        entries = tuple(j for j in range(2 * p.n) if p.neighbors(info.tile_id, j)) \
            if self.entry_outcomes == "conditioned" else ()
        theta = None if near is None else self.blind_model_set(info.tile_id, near)   # the tile's, every facet's
        for k in range(2 * p.n):
            nbrs = p.neighbors(info.tile_id, k)
            if not nbrs or near is None:
                labels.append(BOUNDARY if not nbrs else UNCERTAIN)
                continue
            ref_id, ref_model = near
            dist = float(np.linalg.norm(ref_model.x_ref - box.center))
            cached = self._blind_cache.get((info.tile_id, k))
            # Re-solve when the reference got materially closer (Theta's radii halved) or the
            # reference tile's model was re-identified. The cache holds per-facet results;
            # successor tiles are looked up afresh every build, so a neighbour split by a later
            # refinement is never referred to by a stale id.
            # (A reference refined away lives on, re-centred, in its children: still the same model.)
            # (Theta's inflation, below, only grows a cached Theta's radii: re-solved when it grew by
            # more than INFLATION_REFRESH of them, so a cached result is never certified for much less.)
            same_reference_model = cached is not None and self.models.get(cached[2], cached[3]) is cached[3]
            covered = cached is not None and _radii_cover(cached[4], theta)
            closer = cached is not None and dist <= REFRESH_RATIO * cached[0] - REFRESH_TOL
            if cached is not None and same_reference_model and covered and not closer:
                solved = cached[1]
                stats.blind_cached += 1
            else:
                solved = self._solve_blind_facet(info.tile_id, box, k, theta)
                if solved is not None and entries:
                    solved = dataclasses.replace(solved, entries=self._solve_blind_entries(
                        info.tile_id, box, k, theta, [j for j in entries if j != k], solved))
                self._blind_cache[(info.tile_id, k)] = (dist, solved, ref_id, ref_model, theta)
                stats.blind_solved += 1
            if solved is None:
                labels.append(EXCLUDED)
                continue
            labels.append(CERTIFIED)
            intended = max(nbrs, key=lambda nb: (self._overlap(nb), -nb.tile_id)).tile_id
            # the intended tile is always an outcome (probability 0 when no sample reaches it: a risky
            # action, still one the SSP can weigh)
            outcomes = _with_intended(self._facet_outcomes(info.tile_id, solved.p_facets, solved.stuck), intended)
            paper = self._facet_outcomes(info.tile_id, solved.p_paper)
            entry_out = entry_T = None
            if entries:
                entry_out = {j: _with_intended(self._facet_outcomes(info.tile_id, e.p_facets, e.stuck), intended)
                             for j, e in solved.entries.items()}
                entry_T = {j: e.time_bound for j, e in solved.entries.items()}
            info.blind_actions.append(BlindAction(k, intended, solved.time_bound, solved.model, solved.vertex_inputs,
                                                  outcomes, paper, solved.log_volume_ratio, solved.worst_case_time,
                                                  solved.expected_time, solved.quantile_time, entry_out, entry_T,
                                                  played=True, certified=solved.certified,
                                                  volume_inputs=solved.volume_inputs))
        info.facet_labels = labels

    @staticmethod
    def _overlap(nb) -> float:
        extent = np.asarray(nb.overlap_hi) - np.asarray(nb.overlap_lo)
        return float(np.prod(extent[extent > 0])) if np.any(extent > 0) else 0.0

    def _blind_facet_key(self, tile_id: int, box: Box, k: int, theta: ModelSet, entry: int | None = None) -> bytes:
        """Everything a blind-facet result depends on: the seed's tile id, the box, the facet, Theta,
        the input box, the margins and the risk settings (see :data:`BLIND_FACET_CACHE_SIZE`); with
        ``entry``, the key of the outcomes entered through that facet (:meth:`_solve_blind_entry`)."""
        c = theta.center
        arrays = (box.lo, box.hi, c.A, c.B, c.c, c.x_ref, self.input_box.lo, self.input_box.hi,
                  np.array([theta.eps_A, theta.eps_B, theta.eps_c, self.side_margin, self.blind_exit_margin, self.dt],
                           dtype=float), np.asarray(theta.radius_law, dtype=float))
        law = theta.operating_law
        if law is not None:   # the operating-point law weighs the samples too
            arrays += (np.array([np.nan]), law.operating_input, law.correction_A, law.correction_c)
        head = repr((int(tile_id), int(k), self.blind_method, self.estimator, self.n_samples, self.risk_seed,
                     self.robust_schedule, *self._blind_time_rule()))
        if entry is not None:
            head += repr(("entry", int(entry), *entry_state_parameters(), self.entry_rule))
        return head.encode() + b"".join(np.ascontiguousarray(a, dtype=float).tobytes() for a in arrays)

    def _solve_blind_facet(self, tile_id: int, box: Box, k: int, theta: ModelSet) -> BlindFacetSolution | None:
        """The cached result for exactly these inputs, else :meth:`_solve_blind_facet_uncached`."""
        key = self._blind_facet_key(tile_id, box, k, theta)
        if key in _BLIND_FACET_CACHE:
            _BLIND_FACET_CACHE.move_to_end(key)
            return _BLIND_FACET_CACHE[key]
        solved = self._solve_blind_facet_uncached(tile_id, box, k, theta)
        _BLIND_FACET_CACHE[key] = solved
        while len(_BLIND_FACET_CACHE) > BLIND_FACET_CACHE_SIZE:
            _BLIND_FACET_CACHE.popitem(last=False)
        return solved

    def _solve_blind_entries(self, tile_id: int, box: Box, k: int, theta: ModelSet, js: list[int],
                             solved: BlindFacetSolution) -> dict[int, EntryOutcome]:
        """Outcomes and time of the action ``(tile, k)`` (pooled result ``solved``) entered through each
        facet of ``js`` (docs/ARCHITECTURE.md §4.7 "Entry-conditioned outcomes"), each cached by the facet's
        key plus its entry. Rollouts from :func:`~blind_planner.blind.exit_probability.entry_states_of`
        (seed :func:`blind_entry_seed`; the entries not cached are rolled out together) give the
        probabilities and the time; with ``risk.estimator: paper`` the probabilities are the paper's
        (they do not depend on the entry). An entry from which no rollout sample leaves the tile is left
        out (its state uses the pooled outcome)."""
        from types import SimpleNamespace

        from blind_planner.blind import exit_probability

        keys = {j: self._blind_facet_key(tile_id, box, k, theta, entry=j) for j in js}
        todo = [j for j in js if keys[j] not in _BLIND_FACET_CACHE]
        rule, q = self._blind_time_rule()
        if todo and self.estimator == "paper" and rule == "margin":   # nothing depends on the entry
            for j in todo:
                _BLIND_FACET_CACHE[keys[j]] = EntryOutcome(solved.p_facets, solved.stuck, solved.time_bound,
                                                           solved.expected_time, solved.quantile_time)
        elif todo:
            sol = SimpleNamespace(admissible=True, model=solved.model, vertex_inputs=solved.vertex_inputs)
            rolls = exit_probability.tile_entries_rollout_probabilities(
                box, k, todo, sol, theta, self.dt, n_samples=self.n_samples,
                seeds=[blind_entry_seed(self.risk_seed, tile_id, k, j) for j in todo], robust=False,
                input_box=self.input_box, entry_rule=self.entry_rule)
            for j, roll in rolls.items():
                t_mean, t_q = roll.mean_exit_time, roll.exit_time_quantile(q)
                T = {"margin": solved.worst_case_time, "mean": t_mean, "quantile": t_q}[rule]
                p_facets, stuck = (solved.p_facets, 0.0) if self.estimator == "paper" else (roll.p, roll.stuck)
                _BLIND_FACET_CACHE[keys[j]] = None if not np.isfinite(T) else EntryOutcome(
                    np.asarray(p_facets, dtype=float), float(stuck), float(T), float(t_mean), float(t_q))
        out = {}
        for j in js:
            _BLIND_FACET_CACHE.move_to_end(keys[j])
            if _BLIND_FACET_CACHE[keys[j]] is not None:
                out[j] = _BLIND_FACET_CACHE[keys[j]]
        while len(_BLIND_FACET_CACHE) > BLIND_FACET_CACHE_SIZE:
            _BLIND_FACET_CACHE.popitem(last=False)
        return out

    def _solve_blind_facet_uncached(self, tile_id: int, box: Box, k: int, theta: ModelSet) -> BlindFacetSolution | None:
        from blind_planner.blind import exit_probability
        from blind_planner.blind.nominal_model import select_nominal_model, worst_case_exit_time

        sol = select_nominal_model(box, k, theta, self.input_box, method=self.blind_method,
                                   side_margin=self.side_margin, exit_margin=self.blind_exit_margin)
        if not sol.admissible:
            return None
        played = self._played(box, k, theta, sol)
        T_worst = worst_case_exit_time(box, k, played)
        if not np.isfinite(T_worst):
            return None
        rule, q = self._blind_time_rule()
        seed = blind_facet_seed(self.risk_seed, tile_id, k)
        paper = exit_probability.paper_exit_probabilities(box, played.vertex_inputs, theta, n_samples=self.n_samples,
                                                          seed=seed)
        roll = None
        if self.estimator != "paper" or rule != "margin":
            # One set of rollouts of the schedule the controller plays gives the probabilities and the times.
            roll = exit_probability.tile_rollout_probabilities(box, k, played, theta, self.dt,
                                                               n_samples=self.n_samples, seed=seed,
                                                               robust=False, input_box=self.input_box)
        if self.estimator == "paper":
            p_facets, stuck = paper.p, 0.0
        else:
            p_facets, stuck = roll.p, roll.stuck
        t_mean = roll.mean_exit_time if roll is not None else float("nan")
        t_q = roll.exit_time_quantile(q) if roll is not None else float("nan")
        T = {"margin": T_worst, "mean": t_mean, "quantile": t_q}[rule]
        if not np.isfinite(T):   # no rollout sample leaves the tile: the action cannot be timed
            return None
        volume_inputs = None if played is sol else sol.vertex_inputs
        return BlindFacetSolution(float(T), sol.model, played.vertex_inputs, np.asarray(p_facets, dtype=float),
                                  float(stuck), np.asarray(paper.p, dtype=float), float(played.log_volume_ratio),
                                  float(T_worst), float(t_mean), float(t_q), certified=played.certified,
                                  volume_inputs=volume_inputs)

    def _played(self, box: Box, k: int, theta: ModelSet, sol):
        """The inputs the controller plays for this action and their certificate (docs/ARCHITECTURE.md
        §4.7 "Certify what is played"): the robust schedule's inputs (``risk.schedule: robust``) with the
        largest Theta_reach they certify (:func:`~blind_planner.blind.nominal_model.certify_inputs`), else
        the volume-maximising ``sol`` itself (paper schedule, no robust inputs, or robust inputs that
        certify nothing). The nominal model stays ``sol.model`` (it times the schedule's tile switches)."""
        from blind_planner.blind.nominal_model import certify_inputs
        from blind_planner.blind.schedule import robust_vertex_inputs

        if not self.robust_schedule:
            return sol
        U, _ = robust_vertex_inputs(box, k, sol.model, self.input_box)
        if U is None:
            return sol
        cert = certify_inputs(box, k, theta, self.input_box, U, self.side_margin, self.blind_exit_margin)
        if not cert.admissible:
            return sol
        return dataclasses.replace(cert, model=sol.model)

    def blind_model_set(self, tile_id: int, near: tuple[int, AffineModel] | None = None) -> ModelSet | None:
        """Theta of blind tile ``tile_id`` (docs/ARCHITECTURE.md §4.7): the nearest identified tile's model
        re-centred with the paper's Lipschitz radii (eq. dynamicsBounds), inflated with
        ``risk.theta_inflation: identified`` by the cross-tile prediction error of the last full build, the
        reference's noisy-fit error bound and the tile's within-tile remainder
        (:func:`~blind_planner.models.prediction_error.inflated_model_set`); with ``risk.theta_sampling:
        empirical`` it carries the rollouts' law (:func:`~blind_planner.models.prediction_error.radius_law`).
        None without an identified tile."""
        box = self.partition.box(tile_id)
        near = self.nearest_identified(box.center) if near is None else near
        if near is None:
            return None
        ref_id, ref_model = near
        theta = predicted_model_set(ref_model, box.center, self.L_df, self.L_g)
        if not self.inflate_theta:
            return theta
        err = self.errors.get(ref_id)
        fit_radii = err.radii() if err is not None else (0.0, 0.0)
        distance = float(np.linalg.norm(ref_model.x_ref - box.center))
        theta = inflated_model_set(theta, box, distance, self._prediction_error, self.L_df, self.L_g, fit_radii)
        if self.empirical_sampling:
            theta = dataclasses.replace(theta, radius_law=radius_law(self._prediction_error))
        if self.operating_point_sampling:
            E, shift = operating_point_correction(self.models, self.operating_inputs, ref_id, box.center)
            u_op = self.operating_inputs.get(ref_id, np.zeros(self.input_box.n))
            theta = dataclasses.replace(theta, operating_law=OperatingPointLaw(u_op, E, shift))
        return theta

    def _blind_time_rule(self) -> tuple[str, float]:
        """``(risk.blind_time, risk.time_quantile)``: which time is a blind action's cost T (§4.7)."""
        return str(self.s["risk.blind_time"]), float(self.s["risk.time_quantile"])

    def _facet_outcomes(self, tile_id: int, p_facets, stuck: float = 0.0) -> dict:
        """Facet probabilities -> successor tiles (split by shared area when a facet faces several);
        boundary facets -> FAILURE; 'stuck' (no exit within the time cap) -> stay in the tile."""
        out: dict = {}
        for k, pk in enumerate(np.asarray(p_facets, dtype=float)):
            if pk <= 0:
                continue
            nbrs = self.partition.neighbors(tile_id, k)
            if not nbrs:
                out[FAILURE] = out.get(FAILURE, 0.0) + float(pk)
                continue
            areas = np.array([self._overlap(nb) for nb in nbrs])
            weights = areas / areas.sum() if areas.sum() > 0 else np.full(len(nbrs), 1.0 / len(nbrs))
            for nb, w in zip(nbrs, weights):
                out[nb.tile_id] = out.get(nb.tile_id, 0.0) + float(pk) * float(w)
        if stuck > 0:
            out[tile_id] = out.get(tile_id, 0.0) + float(stuck)
        total = sum(out.values())
        return {d: v / total for d, v in out.items()} if total > 0 else {FAILURE: 1.0}


#: A cached blind result stays while the new Theta's radii exceed its own by at most this fraction (plus
#: INFLATION_REFRESH_TOL m/s): the cross-tile prediction error changes with every identified tile.
INFLATION_REFRESH = 0.1
INFLATION_REFRESH_TOL = 1e-3


#: A cached blind result stays while no point of the new radius law (a fraction of the radii) moved by more than this.
LAW_REFRESH = 0.1


def _radii_cover(cached: ModelSet | None, theta: ModelSet) -> bool:
    """True when ``theta``'s radii exceed the ``cached`` Theta's by at most INFLATION_REFRESH and its
    radius law (§4.7 "Sampling Theta") is the cached one's within LAW_REFRESH (both uniform, or laws of
    equal length whose points moved at most that much), as is its operating-point law (both absent, or
    :meth:`OperatingPointLaw.distance` at most LAW_REFRESH)."""
    if cached is None:
        return False
    old_law, new_law = cached.radius_law, theta.radius_law
    if len(old_law) != len(new_law) or (new_law and float(np.max(np.abs(np.subtract(new_law, old_law)))) > LAW_REFRESH):
        return False
    old_op, new_op = cached.operating_law, theta.operating_law
    if (old_op is None) != (new_op is None) or (new_op is not None and new_op.distance(
            old_op, float(theta.eps_A), float(theta.eps_B), float(theta.eps_c)) > LAW_REFRESH):
        return False
    return all(new <= old * (1 + INFLATION_REFRESH) + INFLATION_REFRESH_TOL
               for old, new in ((cached.eps_A, theta.eps_A), (cached.eps_B, theta.eps_B), (cached.eps_c, theta.eps_c)))


def entry_state_parameters() -> tuple[float, int]:
    """The entry-point spread of the conditioned rollouts' ``central`` states and the points per axis of
    their ``facet`` grid (part of their cache key)."""
    from blind_planner.blind.exit_probability import ENTRY_GRID, ENTRY_SPREAD
    return float(ENTRY_SPREAD), int(ENTRY_GRID)


def _with_intended(outcomes: dict, intended: int) -> dict:
    """``outcomes`` with the intended tile as a key (probability 0 appended when no sample reached it)."""
    if intended not in outcomes:
        outcomes[intended] = 0.0
    return outcomes


__all__ = ["AbstractionBuilder", "BuildStats", "blind_entry_seed", "blind_facet_seed", "entry_facet_index"]
