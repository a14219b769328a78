"""The abstraction: tiles, their facets' labels and weights, identified and nominal models.

This is the document the identification node publishes on ``blind_planner/abstraction`` and the
planner and controller read (JSON via :meth:`Abstraction.to_dict`). It is the planner-facing
summary of paper §III (observed tiles: certified / uncertain / excluded facets with weights and
vertex controls) and §IV-A (blind tiles: nominal model, vertex inputs, exit-facet probabilities,
time bound).

Actions are ``(tile, facet, successor)``: a facet that faces several smaller neighbours gives one
action per neighbour (and those are uncertain, paper §III-C).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from blind_planner.errors import MessageError
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel, ModelSet

FAILURE = "failure"

#: Facet labels. EXPLORABLE: a facet of an identified tile that the fit reaches but its certification
#: (margins, within-tile remainder, identification error) does not; planned as an uncertain transition
#: (docs/ARCHITECTURE.md §4.11).
CERTIFIED, UNCERTAIN, EXCLUDED, BOUNDARY = "certified", "uncertain", "excluded", "boundary"
EXPLORABLE = "explorable"


def _finite_or_none(v: float | None) -> float | None:
    """``v`` as a float for JSON, or None when it is missing or not finite (documents are finite JSON)."""
    return None if v is None or not np.isfinite(v) else float(v)


@dataclass
class ObservedAction:
    """A deterministic transition of an observed tile (paper §IV-B, Remark 1)."""

    facet: int
    successor: int
    label: str                      # CERTIFIED, UNCERTAIN or EXPLORABLE
    cost: float                     # s (time bound) or exploration weight (paper eq. uncertainWeights)
    #: (2^n, m): certified (and explorable) facets of identified tiles; with control.unidentified_tiles:
    #: cross_certified also the predicted certificates of unidentified tiles (docs/ARCHITECTURE.md §4.9)
    vertex_controls: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {"facet": self.facet, "successor": self.successor, "label": self.label, "cost": float(self.cost),
                "vertex_controls": None if self.vertex_controls is None else np.asarray(self.vertex_controls).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> ObservedAction:
        vc = d.get("vertex_controls")
        return cls(int(d["facet"]), int(d["successor"]), d["label"], float(d["cost"]),
                   None if vc is None else np.asarray(vc, dtype=float))


@dataclass
class BlindAction:
    """A stochastic transition of a blind tile (paper §IV-A/B): nominal model, inputs, outcomes."""

    facet: int
    successor: int                  # intended successor tile
    time_bound: float               # s, the time cost T the planner uses (risk.blind_time, docs/ARCHITECTURE.md §4.7)
    nominal: AffineModel
    vertex_inputs: np.ndarray       # (2^n, m)
    outcomes: dict                  # successor tile id (int) or FAILURE -> probability (sums to 1)
    paper_outcomes: dict | None = None   # the paper's volume-ratio estimate, for comparison
    log_volume_ratio: float = 0.0
    #: s, width / worst-case exit speed over the certified set (docs/ARCHITECTURE.md §9.8; NaN: unknown)
    worst_case_time: float = float("nan")
    #: s, mean and upper risk.time_quantile of the first-exit times of the rollouts of the played schedule
    #: (NaN when no rollout was run: risk.estimator paper with risk.blind_time margin)
    expected_time: float = float("nan")
    quantile_time: float = float("nan")
    #: entry facet -> outcomes (as ``outcomes``) and time cost T (s) of the action entered through that
    #: facet (``risk.entry_outcomes: conditioned``, docs/ARCHITECTURE.md §4.7); None: pooled only. An
    #: entry not listed (the exit facet itself, or one no rollout sample left from) uses ``outcomes``.
    entry_outcomes: dict | None = None
    entry_time_bounds: dict | None = None
    #: True: ``vertex_inputs`` are the inputs the controller plays, chosen and certified by the builder
    #: (docs/ARCHITECTURE.md §4.7 "Certify what is played"); False (older documents): the controller
    #: re-chooses them as ``risk.schedule`` says
    played: bool = False
    #: Theta_reach of the played inputs (the set ``log_volume_ratio`` and ``worst_case_time`` describe)
    certified: ModelSet | None = None
    #: the volume-maximising inputs of paper eq. bigOptimization when the played ones differ (for comparison)
    volume_inputs: np.ndarray | None = None

    def to_dict(self) -> dict:
        def enc(o: dict | None):
            return None if o is None else {str(k): float(v) for k, v in o.items()}
        d = {"facet": self.facet, "successor": self.successor, "time_bound": float(self.time_bound),
             "nominal": self.nominal.to_dict(), "vertex_inputs": np.asarray(self.vertex_inputs).tolist(),
             "outcomes": enc(self.outcomes), "paper_outcomes": enc(self.paper_outcomes),
             "log_volume_ratio": float(self.log_volume_ratio),
             "worst_case_time": _finite_or_none(self.worst_case_time),
             "expected_time": _finite_or_none(self.expected_time),
             "quantile_time": _finite_or_none(self.quantile_time)}
        if self.played:
            d["played"] = True
            d["certified"] = None if self.certified is None else self.certified.to_dict()
            d["volume_inputs"] = None if self.volume_inputs is None else np.asarray(self.volume_inputs).tolist()
        if self.entry_outcomes is not None:   # absent when pooled: the document is the one before issue 14
            d["entry_outcomes"] = {str(j): enc(o) for j, o in sorted(self.entry_outcomes.items())}
            d["entry_time_bounds"] = {str(j): float(t) for j, t in sorted((self.entry_time_bounds or {}).items())}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> BlindAction:
        def dec(o: dict | None):
            return None if o is None else {(k if k == FAILURE else int(k)): float(v) for k, v in o.items()}

        def time(key: str) -> float:
            v = d.get(key)
            return float("nan") if v is None else float(v)
        action = cls(int(d["facet"]), int(d["successor"]), float(d["time_bound"]),
                     AffineModel.from_dict(d["nominal"]), np.asarray(d["vertex_inputs"], dtype=float),
                     dec(d["outcomes"]), dec(d.get("paper_outcomes")), float(d.get("log_volume_ratio", 0.0)),
                     time("worst_case_time"), time("expected_time"), time("quantile_time"))
        if d.get("played"):
            action.played = True
            action.certified = None if d.get("certified") is None else ModelSet.from_dict(d["certified"])
            vi = d.get("volume_inputs")
            action.volume_inputs = None if vi is None else np.asarray(vi, dtype=float)
            if action.volume_inputs is not None and action.volume_inputs.shape != action.vertex_inputs.shape:
                raise ValueError(f"volume_inputs: expected shape {action.vertex_inputs.shape} (as vertex_inputs), "
                                 f"got {action.volume_inputs.shape}")
        if d.get("entry_outcomes") is not None:
            n_facets = 2 * action.nominal.n   # the state dimension of the nominal model
            eo = {_facet_key(j, n_facets, action.facet): dec(o) for j, o in d["entry_outcomes"].items()}
            et = {_facet_key(j, n_facets, action.facet): float(t) for j, t in d.get("entry_time_bounds", {}).items()}
            if set(eo) != set(et) or any(o is None or not o for o in eo.values()):
                raise ValueError("entry_outcomes and entry_time_bounds must name the same entry facets, "
                                 "each with outcomes")
            action.entry_outcomes, action.entry_time_bounds = eo, et
        return action


def _facet_key(text, n_facets: int, exit_facet: int) -> int:
    """An entry-facet key of a document (a decimal string): an int in [0, n_facets), not ``exit_facet``."""
    if not isinstance(text, str) or not re.fullmatch("[0-9]+", text) or not 0 <= int(text) < n_facets \
            or int(text) == exit_facet:
        raise ValueError(f"entry facet key {text!r}: expected a facet index in [0, {n_facets}) other than "
                         f"the exit facet {exit_facet}")
    return int(text)


@dataclass
class TileInfo:
    tile_id: int
    box: Box
    blind: bool
    model: AffineModel | None = None          # identified model (observed tiles only)
    observed_actions: list[ObservedAction] = field(default_factory=list)
    blind_actions: list[BlindAction] = field(default_factory=list)
    facet_labels: list[str] = field(default_factory=list)   # (2n,) label per facet, for display

    @property
    def identified(self) -> bool:
        return self.model is not None

    def to_dict(self) -> dict:
        return {"id": self.tile_id, "lo": self.box.lo.tolist(), "hi": self.box.hi.tolist(), "blind": self.blind,
                "model": None if self.model is None else self.model.to_dict(),
                "observed_actions": [a.to_dict() for a in self.observed_actions],
                "blind_actions": [a.to_dict() for a in self.blind_actions],
                "facet_labels": list(self.facet_labels)}

    @classmethod
    def from_dict(cls, d: dict) -> TileInfo:
        return cls(int(d["id"]), Box(np.asarray(d["lo"]), np.asarray(d["hi"])), bool(d["blind"]),
                   None if d.get("model") is None else AffineModel.from_dict(d["model"]),
                   [ObservedAction.from_dict(a) for a in d.get("observed_actions", [])],
                   [BlindAction.from_dict(a) for a in d.get("blind_actions", [])],
                   list(d.get("facet_labels", [])))


@dataclass
class Abstraction:
    """Everything the planner and controller need about the tiles, versioned."""

    version: int
    stamp_ns: int
    tiles: dict[int, TileInfo]
    target_tile: int
    partition_version: int = 0

    def observed_tiles(self) -> list[int]:
        return [i for i, t in self.tiles.items() if not t.blind]

    def locate(self, x) -> int | None:
        """Tile containing ``x`` (half-open boxes, ties to the lowest id); None outside every tile."""
        x = np.asarray(x, dtype=float)
        best = None
        for tid in sorted(self.tiles):
            box = self.tiles[tid].box
            if np.all(x >= box.lo) and np.all(x < box.hi):
                return tid
            if best is None and box.contains(x):
                best = tid
        return best

    def facing_facet(self, tile: int, other: int) -> int | None:
        """The facet of ``tile`` across which ``other`` lies (their boxes share an (n-1)-dimensional
        face there), or None when they are not face neighbours."""
        a, b = self.tiles[tile].box, self.tiles[other].box
        tol = 1e-9 * float(max(np.max(a.size), np.max(b.size)))
        overlap = np.minimum(a.hi, b.hi) - np.maximum(a.lo, b.lo)
        for axis in range(a.n):
            if np.all(np.delete(overlap, axis) > tol):
                if abs(a.hi[axis] - b.lo[axis]) <= tol:
                    return 2 * axis + 1
                if abs(a.lo[axis] - b.hi[axis]) <= tol:
                    return 2 * axis
        return None

    def to_dict(self) -> dict:
        return {"version": self.version, "stamp_ns": self.stamp_ns, "target_tile": self.target_tile,
                "partition_version": self.partition_version,
                "tiles": [self.tiles[k].to_dict() for k in sorted(self.tiles)]}

    @classmethod
    def from_dict(cls, d: dict) -> Abstraction:
        tiles = {int(t["id"]): TileInfo.from_dict(t) for t in d["tiles"]}
        return cls(int(d["version"]), int(d["stamp_ns"]), tiles, int(d["target_tile"]),
                   int(d.get("partition_version", 0)))


@dataclass
class Policy:
    """The planner's output (paper §IV-C): one action per tile, with values and the nominal route."""

    version: int
    abstraction_version: int
    stamp_ns: int
    start_tile: int
    actions: dict[int, tuple[int, int]]       # tile -> (facet, intended successor)
    values: dict[int, float]                  # expected cost to go (inf where no proper policy)
    route: list[int]                          # nominal tile sequence from start_tile to the target
    lam: float = 1.0
    goal: list[float] | None = None           # the goal this policy leads to (None: the scenario target)
    #: probability that the policy reaches the goal tile, not FAILURE, from start_tile (docs/ARCHITECTURE.md §4.8)
    success_probability: float | None = None
    #: expected time (s) from start_tile to a terminal under the time cost (lambda and failure_cost left out, §4.8)
    expected_time_s: float | None = None
    #: the blind actions the policy may take whose boundary exits carry its failure probability, largest
    #: share first: {"tile", "facet", "successor", "entry" (the facet the tile is entered through: its entry
    #: state, None: unknown entry), "p_failure" (FAILURE outcome when taken), "share"}
    risky_actions: list[dict] = field(default_factory=list)
    #: (blind tile, entry facet) -> (facet, intended successor): the action of the SSP state of a blind tile
    #: entered through that facet (``risk.entry_outcomes: conditioned``, docs/ARCHITECTURE.md §4.8); ``actions``
    #: holds a blind tile's unknown-entry action. Serialised with "tile:facet" keys.
    entry_actions: dict[tuple[int, int], tuple[int, int]] = field(default_factory=dict)

    def route_facets(self) -> list[int | None]:
        """The facet by which each tile of ``route`` but the last is left: of the action (the tile's, or one
        of its entry actions) whose intended successor is the next route tile; None where there is none."""
        out: list[int | None] = []
        for tile, nxt in zip(self.route, self.route[1:]):
            candidates = [self.actions[tile]] if tile in self.actions else []
            candidates += [a for (t, _), a in sorted(self.entry_actions.items()) if t == tile]
            out.append(next((int(f) for f, s in candidates if s == nxt), None))
        return out

    def to_dict(self) -> dict:
        d = self._to_dict()
        if self.entry_actions:   # absent when empty: a pooled policy's document is the one before issue 14
            d["entry_actions"] = {f"{int(t)}:{int(j)}": [int(f), int(s)]
                                  for (t, j), (f, s) in sorted(self.entry_actions.items())}
        return d

    def _to_dict(self) -> dict:
        return {"version": self.version, "abstraction_version": self.abstraction_version, "stamp_ns": self.stamp_ns,
                "start_tile": self.start_tile, "lambda": self.lam,
                "actions": {str(k): [int(f), int(s)] for k, (f, s) in sorted(self.actions.items())},
                "values": {str(k): (None if not np.isfinite(v) else float(v)) for k, v in sorted(self.values.items())},
                "route": [int(r) for r in self.route],
                "goal": None if self.goal is None else [float(v) for v in self.goal],
                "success_probability": _finite_or_none(self.success_probability),
                "expected_time_s": _finite_or_none(self.expected_time_s),
                "risky_actions": [_risky_row(r) for r in self.risky_actions]}

    @classmethod
    def from_dict(cls, d: dict) -> Policy:
        def opt(key: str) -> float | None:
            return None if d.get(key) is None else float(d[key])
        return cls(int(d["version"]), int(d["abstraction_version"]), int(d["stamp_ns"]), int(d["start_tile"]),
                   {int(k): (int(v[0]), int(v[1])) for k, v in d["actions"].items()},
                   {int(k): (float("inf") if v is None else float(v)) for k, v in d["values"].items()},
                   [int(r) for r in d["route"]], float(d.get("lambda", 1.0)),
                   None if d.get("goal") is None else [float(v) for v in d["goal"]],
                   opt("success_probability"), opt("expected_time_s"),
                   [_risky_row(r) for r in d.get("risky_actions", [])],
                   {_entry_key(k): _action_pair(v) for k, v in (d.get("entry_actions") or {}).items()})


_ENTRY_KEY = re.compile(r"([0-9]+):([0-9]+)")


def _risky_row(r: Mapping) -> dict:
    """One ``Policy.risky_actions`` row with its types checked (``entry`` None: unknown entry)."""
    entry = r.get("entry")
    return {"tile": int(r["tile"]), "facet": int(r["facet"]), "successor": int(r["successor"]),
            "entry": None if entry is None else int(entry), "p_failure": float(r["p_failure"]),
            "share": float(r["share"])}


def _entry_key(text) -> tuple[int, int]:
    """``"tile:facet"`` -> ``(tile, facet)``; ValueError for anything else (signs, spaces, extra parts)."""
    m = _ENTRY_KEY.fullmatch(text) if isinstance(text, str) else None
    if m is None:
        raise ValueError(f"entry_actions key {str(text)[:40]!r}: expected 'tile:facet' (two non-negative integers)")
    return int(m.group(1)), int(m.group(2))


def _action_pair(v) -> tuple[int, int]:
    """``[facet, successor]`` -> ``(facet, successor)`` (two integers)."""
    if not isinstance(v, (list, tuple)) or len(v) != 2 or not all(isinstance(x, int) and not isinstance(x, bool)
                                                                  for x in v):
        raise ValueError(f"entry_actions value {str(v)[:40]!r}: expected [facet, successor] (two integers)")
    return int(v[0]), int(v[1])


#: What ``from_dict`` raises on a structurally wrong document (missing keys, wrong types or shapes).
_MALFORMED = (LookupError, TypeError, ValueError, AttributeError, ArithmeticError, RecursionError)


def decode_document(cls: type[Abstraction] | type[Policy], data, topic: str = "") -> Abstraction | Policy:
    """``cls.from_dict(data)`` for a document received on ``topic``: MessageError when it is malformed,
    so that a node logs and drops it instead of dying on a KeyError or TypeError.

    What is accepted must encode again as finite JSON (as every published document does): this
    rejects numbers sent as strings such as ``"nan"``, which ``float()`` would take.
    """
    try:
        doc = cls.from_dict(data)
        json.dumps(doc.to_dict(), allow_nan=False)
        return doc
    except _MALFORMED as exc:
        raise MessageError(f"malformed {cls.__name__} document: {type(exc).__name__}: {str(exc)[:200]}",
                           topic) from None
