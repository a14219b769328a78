"""config/uphill.yaml is the paper's case study with the route tools.uphill_search picks (docs/ARCHITECTURE.md §7.6)."""

from __future__ import annotations

from pathlib import Path

from blind_planner.scenario.config import Scenario, read_yaml
from blind_planner.tools import uphill_search

ROOT = Path(__file__).resolve().parents[1]
ROUTE = ("name", "start", "target", "blind_regions")


def test_uphill_keeps_the_case_study_dynamics_and_constants():
    uphill, case = Scenario.load(ROOT / "config" / "uphill.yaml"), Scenario.load(ROOT / "config" / "case_study.yaml")
    assert {k: v for k, v in uphill.data.items() if k not in ROUTE} == \
        {k: v for k, v in case.data.items() if k not in ROUTE}


def test_uphill_route_is_the_oracle_pick_against_the_drift():
    raw = read_yaml(ROOT / "config" / "uphill.yaml")
    cands = uphill_search.candidates(read_yaml(ROOT / "config" / "case_study.yaml"))
    best = uphill_search.pick(cands)
    assert best is not None and best["through"] and best["around"]
    assert (best["start"], best["target"], [best["blind_box"]]) == (raw["start"], raw["target"], raw["blind_regions"])
    assert best["length_m"] == max(c["length_m"] for c in cands if c["through"] and c["around"])
    assert raw["target"][1] - raw["start"][1] >= 12.0     # most of the workspace, up (against the drift)
