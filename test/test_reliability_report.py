"""The reliability report counts what pytest ran and renders every group, loss and shutdown row."""

from blind_planner.tools.reliability_report import Group, render, run_group


def test_run_group_counts_cases_passes_and_failures_over_repeats(tmp_path):
    t = tmp_path / "test_sample.py"
    t.write_text("import pytest\n\n@pytest.mark.parametrize('v', [1, 2, 3])\ndef test_p(v):\n    assert v < 3\n\n"
                 "def test_ok():\n    pass\n")
    g = run_group(Group("sample fault", "three values", (str(t),), repeated=True), tmp_path, repeats=2)
    assert g["cases"] == 8 and g["passed"] == 6 and g["exit_code"] != 0
    assert g["failed"] == ["test_p[3] (repeat 1)", "test_p[3] (repeat 2)"] and "(2 times)" in g["tried"]


def test_render_has_a_row_per_group_and_figure(tmp_path):
    groups = [{"fault": "A", "tried": "x", "tests": ["t1"], "cases": 2, "passed": 2, "failed": [], "exit_code": 0},
              {"fault": "B", "tried": "y", "tests": ["t2"], "cases": 1, "passed": 0, "failed": ["t"], "exit_code": 1}]
    loss = [{"drop_probability": 0.4, "limit": 3, "runs": 10, "succeeded": 9, "failures": ["timeout"],
             "traversal_median_s": 7.5, "traversal_min_s": 6.0, "traversal_max_s": 9.25}]
    shutdown = [{"lambda": 1, "runs": 5, "all_nodes_exit_0": 5, "results": ["succeeded"] * 5}]
    noise = [{"scenario": "config/ci_small.yaml", "noise": 0.05, "runs": 10, "succeeded": 9,
              "failures": {"failed_no_policy: no route": 1}, "traversal_mean_s": 12.0, "traversal_std_s": 1.5,
              "traversal_min_s": 9.7, "traversal_max_s": 14.6}]
    text = render(groups, loss, shutdown, ["--seeds", "10"], noise)
    assert "| config/ci_small.yaml | 5 cm | 9/10 | 12.00 ± 1.50 [9.70, 14.60] | failed_no_policy: no route (1) |" \
        in text
    assert "| A | x | `t1` | 2 | 2 | all pass |" in text and "| B | y | `t2` | 1 | 0 | FAILED: t |" in text
    assert "| 0.4 | 3 | 9/10 | 7.50 [6.00, 9.25] | timeout |" in text
    assert "| 1 | 5 | 5 | succeeded, succeeded" in text and "--seeds 10" in text
