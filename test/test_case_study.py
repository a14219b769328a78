"""The paper's case study (section V) with this project's start/target/blind box: lambda flips the route.

Runs `blind-planner compare --in-process` (the nodes' per-step logic without ROS; test_end_to_end
shows it reproduces the ROS run bit for bit) and asserts the paper's qualitative result:
lambda = 1 crosses the blind region, lambda = 300 goes around it and takes longer. With the paper's
pooled blind outcomes (``risk.entry_outcomes: pooled``) and its rule that every visited tile is
identified (``control.unidentified_tiles: identify``): the conditioned default crosses at both lambdas,
and so does lambda = 300 with pooled outcomes alone (docs/ARCHITECTURE.md §7.3).
"""

import json

import pytest

from blind_planner.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("case_study")
    code = main(["compare", "--scenario", "config/case_study.yaml", "--lambdas", "1", "300", "--out", str(out),
                 "--in-process", "--set", "risk.entry_outcomes=pooled", "--set", "control.unidentified_tiles=identify"])
    entries = json.loads((out / "compare.json").read_text())
    return code, {e["lambda"]: e for e in entries}


def test_both_runs_reach_the_target(comparison):
    code, runs = comparison
    assert code == 0
    assert runs[1.0]["success"] and runs[300.0]["success"]
    assert runs[1.0]["final_error_m"] <= 0.2 and runs[300.0]["final_error_m"] <= 0.2


def test_lambda_1_goes_through_the_blind_region(comparison):
    _, runs = comparison
    assert runs[1.0]["blind_tiles_entered"] > 0 and runs[1.0]["blind_time_s"] > 0


def test_lambda_300_goes_around_and_takes_longer(comparison):
    _, runs = comparison
    assert runs[300.0]["blind_tiles_entered"] == 0 and runs[300.0]["blind_time_s"] == 0
    assert runs[300.0]["traversal_time_s"] > runs[1.0]["traversal_time_s"]
