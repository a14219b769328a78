"""The calibration study (blind_planner/tools/calibration.py, issue 14 item 8): its arithmetic, the recorder's
choice of prediction, a replay with a known true outcome, and the files of a --quick run."""

import csv
import json

import numpy as np
import pytest
import yaml

from blind_planner import cli
from blind_planner.abstraction.document import Abstraction, BlindAction, Policy, TileInfo
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from blind_planner.tools import calibration as cal


def test_bins_brier_gap_and_target_on_hand_computed_inputs():
    p = [0.05, 0.15, 0.15, 0.95, 1.0, 0.95]
    hit = [0, 1, 0, 1, 1, 0]
    assert cal.bin_index([0.0, 0.1, 0.3, 0.7, 0.99, 1.0]).tolist() == [0, 1, 3, 7, 9, 9]
    table = cal.reliability_table(p, hit)
    assert [(r["bin"], r["count"]) for r in table] == [(0, 1), (1, 2), (9, 3)]
    got = [(r["mean_predicted"], r["observed"], r["gap"]) for r in table]
    np.testing.assert_allclose(got, [(0.05, 0.0, 0.05), (0.15, 0.5, 0.35), (2.9 / 3, 2 / 3, 0.3)])
    assert cal.brier(p, hit) == pytest.approx((0.05**2 + 0.85**2 + 0.15**2 + 0.05**2 + 0 + 0.95**2) / 6)
    assert cal.target_check(table, min_count=2, max_gap=0.3) == {
        "met": False, "bins_checked": 2, "failing": [1], "min_count": 2, "max_gap": 0.3}
    assert cal.target_check(table, min_count=3, max_gap=0.3)["met"]
    assert not cal.target_check(table, min_count=4)["met"]          # no bin has enough traversals: not met
    # one cluster: every resample is the sample itself; one per traversal: an interval around the estimate
    one = cal.bootstrap_brier(p, [1.0] * 6, hit, ["a"] * 6, n_boot=50)
    assert one["ours"] == pytest.approx([cal.brier(p, hit)] * 2)
    assert one["diff"] == pytest.approx([cal.brier(p, hit) - cal.brier([1.0] * 6, hit)] * 2)
    many = cal.bootstrap_brier(p, [1.0] * 6, hit, list("abcdef"), n_boot=500)
    assert many["ours"][0] < cal.brier(p, hit) < many["ours"][1] and many["clusters"] == 6


def _action(facet, successor, outcomes, paper, entry_outcomes=None):
    model = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), np.array([1.5, 0.5]))
    return BlindAction(facet, successor, 1.0, model, np.zeros((4, 2)), outcomes, paper, entry_outcomes=entry_outcomes,
                       entry_time_bounds=None if entry_outcomes is None else {j: 1.0 for j in entry_outcomes})


def _world():
    """Blind tile 1 = [1,2]x[0,1]: west of it two observed tiles (0 below x2 = 0.5, 5 above), east 2,
    north 3; south a second blind tile 4 over observed 7. The policy goes west when 1 is entered from
    the east (entry action), north when the entry is unknown; 4 goes south."""
    west = _action(0, 0, {0: 0.5, 5: 0.3, 3: 0.1, 4: 0.1}, {0: 1.0},
                   {1: {0: 0.6, 5: 0.35, 4: 0.05}, 3: {0: 0.2, 5: 0.2, 4: 0.6}})
    north = _action(3, 3, {3: 0.6, 0: 0.4}, {3: 0.9, 0: 0.1})
    south = _action(2, 7, {7: 0.7, 4: 0.3}, {7: 1.0}, {3: {7: 0.9, 4: 0.1}})
    boxes = {0: ([0, 0], [1, 0.5]), 5: ([0, 0.5], [1, 1]), 1: ([1, 0], [2, 1]), 2: ([2, 0], [3, 1]),
             3: ([1, 1], [2, 2]), 4: ([1, -1], [2, 0]), 7: ([1, -2], [2, -1])}
    acts = {1: [west, north], 4: [south]}
    tiles = {t: TileInfo(t, Box(lo, hi), t in acts, blind_actions=acts.get(t, [])) for t, (lo, hi) in boxes.items()}
    a = Abstraction(1, 0, tiles, target_tile=0)
    p = Policy(1, 1, 0, 2, {1: (3, 3), 4: (2, 7)}, {t: 1.0 for t in boxes}, [2, 1, 0], entry_actions={(1, 1): (0, 0)})
    return a, p


def _record(points):
    a, p = _world()
    rec = cal.BlindExitRecorder()
    for k, x in enumerate(points):
        rec(k, np.array(x, dtype=float), True, a, p)
    return rec.records


def test_recorder_predicts_with_the_entry_facets_outcome_of_the_action_played_for_that_entry():
    (r,) = _record([[2.5, 0.5], [1.5, 0.5], [0.5, 0.7]])    # east -> blind 1 -> west (upper tile 5)
    assert (r["tile"], r["entry_facet"], r["exit_facet"], r["intended"]) == (1, 1, 0, 0)   # the entry action
    assert r["basis"] == "entry" and r["p_ours"] == pytest.approx(0.95)   # 0.6 + 0.35: both tiles across -x1
    assert r["p_paper"] == 1.0
    assert (r["observed_facet"], r["actual"], r["hit"], r["on_schedule"]) == (0, 5, True, True)
    (r,) = _record([[1.5, 0.5], [1.5, 1.5]])                 # starts inside: unknown entry, pooled
    assert (r["entry_facet"], r["exit_facet"], r["basis"], r["hit"]) == (None, 3, "pooled", True)
    assert (r["p_ours"], r["p_paper"]) == (pytest.approx(0.6), pytest.approx(0.9))
    first, second = _record([[2.5, 0.5], [1.5, 0.5], [1.5, -0.5], [1.5, -1.5]])   # leaks south into blind 4
    assert (first["observed_facet"], first["actual"], first["hit"]) == (2, 4, False)
    assert (second["tile"], second["entry_facet"], second["basis"], second["p_ours"]) == (4, 3, "entry", 0.9)
    assert second["hit"] and not second["on_schedule"]       # the schedule was playing tile 1's leg, not 4's
    assert cal.crossed_facet(Box([0, 0], [1, 1]), [0.9, 0.8], [1.1, 1.4]) == 3   # +x2 reached before +x1


#: Affine truth x' = u + (0, 0.5) on a 1 m blind tile [0,1]^2, the paper's schedule (no re-chosen inputs).
AFFINE = {"name": "affine", "workspace": [[-4, 4], [-4, 4]], "input_bounds": [[-2, 2], [-2, 2]],
          "dynamics": {"f": ["0", "0.5"], "g": [["1", "0"], ["0", "1"]]}, "lipschitz": {"L_df": 0.0, "L_g": 0.0},
          "blind_regions": [[[0, 1], [0, 1]]], "start": [-2.5, 3.0], "target": [-2.5, -3.0],
          "risk": {"schedule": "paper"}}


def test_replay_under_the_true_dynamics_gives_the_analytic_exit(tmp_path):
    """The action drives west at 1 m/s with a nominal model without drift; entered on the east facet at
    height y0 the truth reaches x1 = 0 at t = 1 if y0 < 0.5, else the top at t = 2 (1 - y0)."""
    path = tmp_path / "affine.yaml"
    path.write_text(yaml.safe_dump(AFFINE))
    act = BlindAction(0, 9, 1.0, AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), np.array([0.5, 0.5])),
                      np.tile([-1.0, 0.0], (4, 1)), {9: 1.0}, {9: 1.0})
    group = {"key": "0123456789abcdef" * 2, "scenario": "affine", "path": str(path), "overrides": (), "seed": 0,
             "lambda": 1.0, "start": [0, 0], "run": "r", "version": 1, "tile": 1, "box": Box([0, 0], [1, 1]),
             "action": act, "entry_facet": 1, "basis": "entry", "p_ours": 0.5, "p_paper": 1.0}
    rows = cal.replay_task((group, 20))
    assert rows[:4] == cal.replay_task((group, 4))           # seeded: the same first entry points
    y0 = np.array([r["entry_point"][1] for r in rows])
    assert np.allclose([r["entry_point"][0] for r in rows], 1.0) and 0 < y0.min() and y0.max() < 1
    assert [r["observed_facet"] for r in rows] == [0 if y < 0.5 else 3 for y in y0]
    assert [r["hit"] for r in rows] == [bool(y < 0.5) for y in y0] and 2 < sum(y0 < 0.5) < 18
    np.testing.assert_allclose([r["exit_time_s"] for r in rows], np.where(y0 < 0.5, 1.0, 2 * (1 - y0)), atol=1e-6)
    assert {(r["source"], r["exit_facet"], r["scored"]) for r in rows} == {("replay", 0, True)}


def test_replay_plays_a_played_actions_own_inputs_even_with_the_robust_schedule(tmp_path):
    """An action the builder marks ``played`` carries the inputs the controller plays (blind_route keeps
    them fixed): its replay under ``risk.schedule: robust`` is the replay of exactly those inputs, while an
    older unplayed action gets the robust inputs re-chosen (another exit time)."""
    nominal = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), np.array([0.5, 0.5]))
    inputs = np.tile([-1.0, 0.0], (4, 1))
    rows = {}
    for schedule, played in (("paper", False), ("robust", True), ("robust", False)):
        path = tmp_path / f"affine_{schedule}_{played}.yaml"
        path.write_text(yaml.safe_dump({**AFFINE, "risk": {"schedule": schedule}}))
        act = BlindAction(0, 9, 1.0, nominal, inputs, {9: 1.0}, {9: 1.0}, played=played)
        group = {"key": "0123456789abcdef" * 2, "scenario": "affine", "path": str(path), "overrides": (), "seed": 0,
                 "lambda": 1.0, "start": [0, 0], "run": "r", "version": 1, "tile": 1, "box": Box([0, 0], [1, 1]),
                 "action": act, "entry_facet": 1, "basis": "entry", "p_ours": 0.5, "p_paper": 1.0}
        rows[schedule, played] = cal.replay_task((group, 8))
    times = {k: [r["exit_time_s"] for r in v] for k, v in rows.items()}
    assert times["robust", True] == times["paper", False]
    assert not np.allclose(times["robust", False], times["paper", False])


def test_quick_run_writes_every_file_with_consistent_counts(tmp_path):
    out = tmp_path / "cal"
    assert cal.main(["--out", str(out), "--quick", "--scenarios", "config/ci_small.yaml",
                     "--set", "risk.n_samples=200"]) == 0
    doc = json.loads((out / "calibration.json").read_text())
    with open(out / "traversals.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == cal.COLUMNS and len(rows) == doc["traversals"]
    replays = [r for r in rows if r["source"] == "replay"]
    assert len(replays) == doc["replay_groups"] > 0                                 # --quick: one per group
    assert {r["source"] for r in rows} == {"closed_loop", "replay"}
    scored = [r for r in rows if r["scored"] == "1"]
    assert doc["all"]["count"] == len(scored) == len(rows) - doc["unscored"]
    for name in ("ours", "paper"):
        assert sum(b["count"] for b in doc["all"]["bins"][name]) == len(scored)
    hits = sum(r["hit"] == "1" for r in scored)
    assert doc["all"]["observed"] == pytest.approx(hits / len(scored))
    p = np.array([float(r["p_ours"]) for r in scored])
    assert doc["all"]["brier"]["ours"] == pytest.approx(np.mean((p - np.array([r["hit"] == "1" for r in scored])) ** 2),
                                                        abs=1e-5)
    assert sum(e["count"] for e in doc["by_direction"]) == len(rows)
    assert (out / "reliability.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert doc["command"] in report and "## Target: " in report
    assert f"| ours | {doc['all']['brier']['ours']:.4f}" in report


def test_calibrate_subcommand_runs_the_tool_and_bad_arguments_exit_2(tmp_path, capfd):
    assert cli.main(["--help"]) == 0 and "calibrate" in capfd.readouterr().out
    assert cli.main(["calibrate", "--out", str(tmp_path / "x"), "--seeds", "0"]) == 2   # the tool, a child process
    assert "--seeds: must be at least 1, got 0" in capfd.readouterr().err
    assert not (tmp_path / "x").exists()
    assert cli.main(["validate", "--scenario", "config/ci_small.yaml", "--seeds", "1"]) == 2   # only calibrate's
    assert "unrecognized arguments: --seeds 1" in capfd.readouterr().err
