"""views.jsonl: the planner's view of the world, one compact line per abstraction and policy version.

Written by :class:`~blind_planner.run.tracker.RunTracker` for both kinds of run (the ROS monitor
feeds it the documents received on ``blind_planner/abstraction`` and ``blind_planner/policy``, the
in-process loop the same documents' ``to_dict()``), read by the figure (:mod:`blind_planner.views.figure`)
to show what was known at a given sim time. Lines (``kind`` tells them apart)::

    {"kind": "abstraction", "stamp_ns": 350000000, "version": 2, "partition_version": 1, "target_tile": 38,
     "tiles": [{"id": 5, "lo": [..], "hi": [..], "blind": false, "identified": true,
                "facets": ["certified", "excluded", "uncertain", "boundary"]}, ...]}
    {"kind": "policy", "stamp_ns": 350000000, "version": 3, "abstraction_version": 2, "start_tile": 40,
     "route": [40, 34, 32, 38], "route_facets": [3, 1, 1], "goal": null}

``stamp_ns`` is the document's own stamp (the step it was computed at), the same in both kinds of
run. ``facets`` holds one label per facet in facet-index order (``geometry.boxes.facet_index``);
``route_facets[i]`` is the facet by which ``route[i]`` is left. The closed file is in
(stamp, abstraction before policy, version) order and holds only versions stamped before the run's
end step (the ones that steered the run), so a lockstep run's file is a function of its scenario.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from blind_planner.abstraction.document import Policy
from blind_planner.files import write_text_atomic

VIEWS_FILE = "views.jsonl"
ABSTRACTION, POLICY = "abstraction", "policy"
_KIND_ORDER = {ABSTRACTION: 0, POLICY: 1}


def abstraction_view(doc: dict) -> dict:
    """The views.jsonl line of an abstraction document (``Abstraction.to_dict()`` or its JSON)."""
    tiles = [{"id": int(t["id"]), "lo": [float(v) for v in t["lo"]], "hi": [float(v) for v in t["hi"]],
              "blind": bool(t["blind"]), "identified": t.get("model") is not None,
              "facets": [str(label) for label in t.get("facet_labels", [])]}
             for t in doc["tiles"]]
    return {"kind": ABSTRACTION, "stamp_ns": int(doc["stamp_ns"]), "version": int(doc["version"]),
            "partition_version": int(doc.get("partition_version", 0)), "target_tile": int(doc["target_tile"]),
            "tiles": sorted(tiles, key=lambda t: t["id"])}


def policy_view(doc: dict) -> dict:
    """The views.jsonl line of a policy document (``Policy.to_dict()`` or its JSON)."""
    route = [int(r) for r in doc["route"]]
    facets = Policy.from_dict(doc).route_facets()   # they follow the blind tiles' entry actions
    goal = doc.get("goal")
    return {"kind": POLICY, "stamp_ns": int(doc["stamp_ns"]), "version": int(doc["version"]),
            "abstraction_version": int(doc["abstraction_version"]), "start_tile": int(doc["start_tile"]),
            "route": route, "route_facets": facets, "goal": None if goal is None else [float(v) for v in goal]}


def _line(record: dict) -> str:
    return json.dumps(record, sort_keys=True, separators=(",", ":")) + "\n"


def _key(record: dict) -> tuple:
    return (record["stamp_ns"], _KIND_ORDER[record["kind"]], record["version"])


class ViewsLog:
    """views.jsonl: appended and flushed as versions arrive, rewritten in order by :meth:`close`.

    A version seen twice (a re-sent latched document) is kept once.
    """

    def __init__(self, path: str | Path | None):
        self.path = None if path is None else Path(path)   # None: in memory only
        self._fh = None if self.path is None else open(self.path, "w", encoding="utf-8")
        self._records: dict[tuple[str, int], dict] = {}
        self._open = True

    def add(self, record: dict) -> bool:
        """Add one line (from :func:`abstraction_view` or :func:`policy_view`); False if already known."""
        ident = (record["kind"], record["version"])
        if not self._open or ident in self._records:
            return False
        self._records[ident] = record
        if self._fh is not None:
            self._fh.write(_line(record))
            self._fh.flush()
        return True

    def records(self, end_stamp: int | None = None) -> list[dict]:
        """The lines in the closed file's order; with ``end_stamp`` only those stamped before it."""
        recs = [r for r in self._records.values() if end_stamp is None or r["stamp_ns"] < end_stamp]
        return sorted(recs, key=_key)

    def close(self, end_stamp: int | None = None) -> None:
        """Rewrite the file in order (temporary file and rename), keeping versions stamped before ``end_stamp``."""
        if not self._open:
            return
        self._open = False
        if self._fh is None:
            return
        self._fh.close()
        self._fh = None
        write_text_atomic(self.path, "".join(_line(r) for r in self.records(end_stamp)))


@dataclass
class ViewHistory:
    """The parsed views.jsonl of a run: abstraction and policy versions in stamp order."""

    abstractions: list[dict] = field(default_factory=list)
    policies: list[dict] = field(default_factory=list)

    @staticmethod
    def _at(records: list[dict], stamp_ns: int) -> dict | None:
        best = None
        for r in records:
            if r["stamp_ns"] <= stamp_ns:
                best = r
            else:
                break
        return best

    def abstraction_at(self, stamp_ns: int) -> dict | None:
        """The latest abstraction version stamped at or before ``stamp_ns`` (None before the first)."""
        return self._at(self.abstractions, stamp_ns)

    def policy_at(self, stamp_ns: int) -> dict | None:
        """The latest policy version stamped at or before ``stamp_ns`` (None before the first)."""
        return self._at(self.policies, stamp_ns)

    def abstraction_version(self, version: int) -> dict | None:
        """The abstraction with that version number, if recorded."""
        return next((a for a in self.abstractions if a["version"] == version), None)


def read_views(path: str | Path) -> ViewHistory:
    """Parse a views.jsonl file (lines of unknown kind are skipped; a torn last line is ignored)."""
    hist = ViewHistory()
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    for i, text in enumerate(lines):
        if not text.strip():
            continue
        try:
            record: Any = json.loads(text)
        except json.JSONDecodeError as exc:
            if i == len(lines) - 1:   # a run killed mid-write
                break
            from blind_planner.views.run_folder import RunFolderError

            raise RunFolderError(f"{path}: line {i + 1} is not JSON ({exc.msg})") from None
        if isinstance(record, dict) and record.get("kind") == ABSTRACTION:
            hist.abstractions.append(record)
        elif isinstance(record, dict) and record.get("kind") == POLICY:
            hist.policies.append(record)
    hist.abstractions.sort(key=_key)
    hist.policies.sort(key=_key)
    return hist
