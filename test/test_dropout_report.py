"""The dropout report tool: counts come from the run's events and rows, one line per (seed, limit)."""

import numpy as np

from blind_planner.run.in_process import ClosedLoopResult, StepRecord
from blind_planner.run.results import RunResult
from blind_planner.tools import dropout_report


def test_report_counts_each_run(monkeypatch, capsys):
    seen = []

    def fake_run(scenario):
        seen.append((scenario["gate.seed"], scenario["control.max_dropout_steps"], scenario["gate.drop_probability"]))
        rows = [StepRecord(k, np.zeros(2), np.zeros(2), True, 1, m) for k, m in
                enumerate(["REACH", "RECOVER", "RECOVER"])]
        events = [{"event": "sight_lost"}, {"event": "dropout"}, {"event": "dropout"}, {"event": "sight_lost"}]
        metrics = {"traversal_time_s": 1.25, "blind_steps": 7}
        return ClosedLoopResult(RunResult.SUCCEEDED, None, rows, events, metrics)

    monkeypatch.setattr(dropout_report, "run_closed_loop", fake_run)
    assert dropout_report.main(["--seeds", "4", "5", "--limits", "2", "--drop-probability", "0.1"]) == 0
    assert seen == [(4, 2, 0.1), (5, 2, 0.1)]
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["p_drop", "seed", "limit", "result", "traversal_s", "missing", "sight_lost",
                                "dropouts", "recover"]
    assert lines[1].split() == ["0.1", "4", "2", "succeeded", "1.25", "7", "2", "2", "2"]
    assert lines[2].split() == ["0.1", "5", "2", "succeeded", "1.25", "7", "2", "2", "2"]
    # the summary per (drop probability, limit): both runs succeeded, traversal median [min, max]
    assert lines[5].split() == ["0.1", "2", "2/2", "1.25", "[1.25,", "1.25]", "-"]
    assert len(lines) == 6
