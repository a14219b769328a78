"""The scenario family (blind_planner.tools.scenario_family; docs/ARCHITECTURE.md §7.5)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from blind_planner.scenario.config import Scenario, read_yaml
from blind_planner.tools import scenario_family as sf
from blind_planner.tools.oracle import oracle

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "config" / "case_study.yaml"
CELLS = 60   # a coarser time-bound grid keeps the test short; the bound stays a valid lower bound
LP_CELLS = 16   # likewise the linear programme's grid (half a second a scenario instead of ten)


@pytest.fixture(scope="module")
def family():
    return sf.generate_family(read_yaml(BASE), 4, seed=3, cells=CELLS, lp_cells=LP_CELLS)


def test_generation_is_seeded_and_deterministic(family):
    again = sf.generate_family(read_yaml(BASE), 4, seed=3, cells=CELLS, lp_cells=LP_CELLS)
    assert [m.raw for m in again[0]] == [m.raw for m in family[0]]
    assert again[1] == family[1]
    other = sf.generate_family(read_yaml(BASE), 2, seed=4, cells=CELLS, lp_cells=LP_CELLS)[0]
    assert [m.start for m in other] != [m.start for m in family[0][:2]]
    # the time figures of the kept scenarios in two worker processes: the same members, figure for figure
    parallel = sf.generate_family(read_yaml(BASE), 4, seed=3, cells=CELLS, lp_cells=LP_CELLS, jobs=2)
    assert parallel == family


def test_every_scenario_validates_is_oracle_feasible_and_follows_the_rules(family):
    members, _ = family
    base = Scenario.load(BASE)
    drift = sf.mean_drift(base)
    ws, h = base.workspace, float(base["partition.h_min"])
    assert [m.direction for m in members] == ["against", "with", "against", "with"]
    for m in members:
        sc = Scenario.from_dict(m.raw)
        assert sc["dynamics"] == base["dynamics"] and sc["lipschitz"] == base["lipschitz"]
        rep = oracle(sc, cells=CELLS, lp_cells=LP_CELLS)
        assert rep["feasible"] and rep["start_learnability"]["learnable"]
        assert rep["min_time_lower_bound_s"] == pytest.approx(m.oracle_time_bound_s)
        assert rep["achievable_time_s"] == pytest.approx(m.oracle_achievable_s)
        assert m.oracle_time_bound_s <= m.oracle_achievable_s < np.inf     # the minimum time lies between
        start, target = np.array(m.start), np.array(m.target)
        lo, hi = np.array(m.blind_box).T
        assert np.all(start >= ws.lo + sf.START_MARGIN - 1e-9) and np.all(start <= ws.hi - sf.START_MARGIN + 1e-9)
        assert np.linalg.norm(target - start) >= sf.MIN_SEPARATION
        assert np.all(lo >= ws.lo + sf.BOX_MARGIN - 1e-9) and np.all(hi <= ws.hi - sf.BOX_MARGIN + 1e-9)
        assert np.allclose(np.round((lo - ws.lo) / h), (lo - ws.lo) / h)
        assert ((target - start) @ drift < 0) == (m.direction == "against")


def test_unlearnable_starts_are_refused(monkeypatch):
    # the first candidate starts 0.31 m above the lower wall (family scenario 016 before this screen): the
    # drift leaves the workspace within two periods, so the slot draws again and keeps the second
    lost = (np.array([-2.94, -7.692]), np.array([0.253, -1.905]), np.array([-1.0, -4.0]), np.array([0.0, -3.0]))
    kept = (np.array([-2.94, -6.5]), np.array([0.253, -1.905]), np.array([-1.0, -4.0]), np.array([0.0, -3.0]))
    draws = iter([lost, kept])
    monkeypatch.setattr(sf, "_draw", lambda rng, ws, h: next(draws))
    members, refused = sf.generate_family(read_yaml(BASE), 1, seed=0, cells=CELLS, lp_cells=LP_CELLS)
    assert refused == {"unlearnable_start": 1}
    assert members[0].start == [-2.94, -6.5] and members[0].attempts == 2


def test_summary_counts_successes_failures_and_ratios():
    rows = [{"scenario_id": "000", "lambda": 1.0, "direction": "with", "result": "succeeded", "failure_reason": "",
             "traversal_time_s": 4.0, "ratio": 2.0},
            {"scenario_id": "001", "lambda": 1.0, "direction": "against", "result": "succeeded", "failure_reason": "",
             "traversal_time_s": 8.0, "ratio": 4.0},
            {"scenario_id": "002", "lambda": 1.0, "direction": "against", "result": "failed_no_policy",
             "failure_reason": "no route", "traversal_time_s": None, "ratio": None}]
    s = sf.summarize(rows, [1.0, 300.0])
    assert s["1"]["successes"] == 2 and s["1"]["success_rate"] == pytest.approx(2 / 3)
    assert s["1"]["median_ratio"] == pytest.approx(3.0)
    assert s["1"]["failures"] == {"failed_no_policy": 1}
    assert s["1"]["failure_reasons"] == {"002": "failed_no_policy: no route"}
    assert s["1"]["by_direction"]["against"] == {"runs": 2, "successes": 1, "median_ratio": 4.0}
    assert s["300"]["runs"] == 0 and s["300"]["success_rate"] is None


def test_lambda_comparison_classifies_how_the_route_changes():
    def row(sid, lam, result, blind, trav):
        return {"scenario_id": sid, "lambda": lam, "result": result, "blind_time_s": blind,
                "traversal_time_s": trav}
    rows = [row("a", 1.0, "succeeded", 1.5, 5.0), row("a", 300.0, "succeeded", 0.0, 9.0),    # the paper's flip
            row("b", 1.0, "succeeded", 1.5, 5.0), row("b", 300.0, "succeeded", 0.5, 9.0),    # less blind, slower
            row("c", 1.0, "succeeded", 0.0, 7.0), row("c", 300.0, "succeeded", 0.0, 7.0),    # same
            row("d", 1.0, "succeeded", 0.0, 7.0), row("d", 300.0, "succeeded", 0.0, 6.0),    # other (faster)
            row("e", 1.0, "succeeded", 1.0, 5.0), row("e", 300.0, "succeeded", 0.0, 4.0),    # not blind and faster
            row("f", 1.0, "succeeded", 1.0, 5.0), row("f", 300.0, "failed_no_policy", None, None),
            row("g", 1.0, "timeout", None, None), row("g", 300.0, "timeout", None, None),
            row("h", 1.0, "succeeded", 1.0, 5.0)]                                            # one lambda only
    c = sf.lambda_comparison(rows, 1.0, 300.0)
    assert c["counts"] == {"flip": 1, "less_blind_slower": 1, "same": 1, "other": 2, "one_failed": 1}
    assert c["flip"] == {"a": {"1": [1.5, 5.0], "300": [0.0, 9.0]}}
    assert set(c["other"]) == {"d", "e"} and c["one_failed"] == {"f": {"1": "succeeded", "300": "failed_no_policy"}}
    assert "flip 1" in sf.format_summary({"lambda_comparison": c}) and "flip: a" in sf.format_summary(
        {"lambda_comparison": c})


def test_a_tiny_family_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "fam"
    rc = sf.main(["--base", str(BASE), "--count", "2", "--seed", "0", "--out", str(out), "--lambdas", "1",
                  "--jobs", "1", "--cells", str(CELLS), "--lp-cells", str(LP_CELLS), "--set", "sim.max_sim_time=30"])
    assert rc == 0
    with (out / "family.csv").open() as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == sf.CSV_COLUMNS
        rows = list(reader)
    assert len(rows) == 2 and {r["lambda"] for r in rows} == {"1.0"}
    for r in rows:
        assert r["result"]
        assert (r["result"] == "succeeded") == (r["failure_reason"] == "")
        if r["result"] == "succeeded":
            assert float(r["ratio"]) == pytest.approx(float(r["traversal_time_s"]) / float(r["oracle_time_bound_s"]),
                                                      rel=1e-2)
            assert float(r["traversal_time_s"]) >= float(r["oracle_time_bound_s"])
            assert float(r["ratio_achievable"]) == pytest.approx(
                float(r["traversal_time_s"]) / float(r["oracle_achievable_s"]), rel=1e-2)
            assert float(r["ratio_achievable"]) <= float(r["ratio"])
            assert float(r["blind_time_s"]) >= 0 and float(r["blind_tiles_entered"]) >= 0
    summary = json.loads((out / "family.json").read_text())["summary"]
    assert summary["1"]["runs"] == 2
    assert "median_ratio_achievable" in summary["1"]
    assert summary["1"]["successes"] == sum(r["result"] == "succeeded" for r in rows)
    assert len(json.loads((out / "scenarios.json").read_text())) == 2
    assert "lambda 1:" in capsys.readouterr().out
    assert sf.main(["--out", str(out), "--summary-only"]) == 0
    assert json.loads((out / "family.json").read_text())["summary"] == summary
    assert sf.main(["--base", str(BASE), "--count", "2", "--out", str(out), "--lp-cells", "-1"]) == 2
    assert "--lp-cells" in capsys.readouterr().err
