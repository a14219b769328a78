"""``blind-planner`` command line: exit statuses, validation before any process, compare's outputs."""

import argparse
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from blind_planner import cli
from blind_planner.run.orchestrator import RunOutcome
from blind_planner.run.progress import ProgressLine, format_progress
from blind_planner.run.results import RunResult

ROOT = Path(__file__).resolve().parents[1]


def write_yaml(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture
def bad_scenario(tmp_path) -> Path:
    return write_yaml(tmp_path / "bad.yaml", {
        "workspace": [[-8, 8], [-8, 8]], "input_bounds": [[-5, 5], [-5, 5]], "start": [-9, 0],
        "target": [6.5, 6.5], "partition": {"h_min": -1}, "colour": "blue"})


def test_validate_prints_the_resolved_scenario(case_study_path, capsys):
    assert cli.main(["validate", "--scenario", str(case_study_path), "--set", "risk.lambda=300"]) == 0
    out = yaml.safe_load(capsys.readouterr().out)
    assert out["risk"]["lambda"] == 300 and out["risk"]["cost_model"] == "recovery"  # override and a default
    assert out["target"] == [-1.5, 1.5]


def test_validate_lists_every_problem_with_its_key_path(bad_scenario, capsys):
    assert cli.main(["validate", "--scenario", str(bad_scenario)]) == 2
    err = capsys.readouterr().err
    for key in ("colour: unknown key", "partition.h_min: must be a positive number", "start: [-9.0, 0.0] is outside"):
        assert key in err, err


def test_bad_override_and_missing_file_exit_2(case_study_path, tmp_path, capsys):
    assert cli.main(["validate", "--scenario", str(case_study_path), "--set", "risk.lambda=-1"]) == 2
    assert "risk.lambda: must be a non-negative number" in capsys.readouterr().err
    assert cli.main(["validate", "--scenario", str(case_study_path), "--set", "novalue"]) == 2
    assert "expected key.path=value" in capsys.readouterr().err
    assert cli.main(["validate", "--scenario", str(tmp_path / "nope.yaml")]) == 2
    assert "cannot read scenario file" in capsys.readouterr().err


def test_run_validates_before_starting_anything(bad_scenario, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["run", "--scenario", str(bad_scenario), "--out", str(out)]) == 2
    assert "invalid scenario" in capsys.readouterr().err
    assert not out.exists()  # no params files, no logs: nothing was started


def _scenario_commands() -> dict[str, list[str]]:
    """Every subcommand that takes ``--scenario``, with the other arguments it requires."""
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    out = {}
    for name, p in sub.choices.items():
        options = {o for a in p._actions for o in a.option_strings}
        if "--scenario" in options:
            out[name] = (["--out", "OUT"] if "--out" in options else []) + (["--lambdas", "1"] if "--lambdas" in options
                                                                            else [])
    return out


def test_every_scenario_command_is_covered():
    assert set(_scenario_commands()) == {"validate", "run", "compare", "sweep"}


@pytest.mark.parametrize("command", sorted(_scenario_commands()))
@pytest.mark.parametrize("in_process", [False, True])
@pytest.mark.parametrize("bad", ["file", "override"])
def test_a_bad_scenario_exits_2_in_every_command(command, in_process, bad, bad_scenario, case_study_path, tmp_path,
                                                 monkeypatch, capsys):
    """One place (``cli.main``) turns a configuration error into status 2, before anything runs."""
    extra = _scenario_commands()[command]
    if in_process and "--out" not in extra:
        pytest.skip(f"{command} does not run anything")
    calls = []
    monkeypatch.setattr(cli, "_run_one", lambda *a: calls.append(a))
    out = tmp_path / "out"
    argv = [command, "--scenario", str(bad_scenario if bad == "file" else case_study_path)]
    argv += [str(out) if a == "OUT" else a for a in extra] + (["--in-process"] if in_process else [])
    if bad == "override":
        argv += ["--set", "risk.blind_exit_margin=0"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert ("colour: unknown key" if bad == "file" else "risk.blind_exit_margin: must be a positive number") in err
    assert calls == [] and not out.exists()


def test_argument_errors_exit_2_and_help_exits_0(case_study_path, capsys):
    assert cli.main(["run", "--scenario", str(case_study_path)]) == 2  # --out missing
    assert "--out" in capsys.readouterr().err
    assert cli.main(["compare", "--scenario", str(case_study_path), "--lambdas", "x", "--out", "o"]) == 2
    assert cli.main(["frobnicate"]) == 2
    assert cli.main(["topics", "echo"]) == 2
    assert cli.main(["--help"]) == 0
    assert "validate" in capsys.readouterr().out


def test_module_entry_point_exit_status(bad_scenario):
    proc = subprocess.run([sys.executable, "-m", "blind_planner.cli", "validate", "--scenario", str(bad_scenario)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "colour: unknown key" in proc.stderr


def _fake_runs(monkeypatch, results: dict[float, dict]):
    """Replace the orchestrator call by canned metrics keyed by risk.lambda; record the calls."""
    calls = []

    def fake(scenario, out, args):
        lam = scenario["risk.lambda"]
        calls.append((lam, out, args.record, args.launcher))
        metrics = {"scenario": scenario.data, "result": "succeeded", "success": True, **results[lam]}
        return RunOutcome(RunResult(metrics["result"]), metrics, out)

    monkeypatch.setattr(cli, "_run_one", fake)
    return calls


def test_compare_runs_each_lambda_and_writes_the_table(case_study_path, tmp_path, monkeypatch, capsys):
    calls = _fake_runs(monkeypatch, {
        1.0: {"blind_tiles_entered": 3, "traversal_time_s": 361.04, "blind_time_s": 12.5},
        300.0: {"blind_tiles_entered": 0, "traversal_time_s": 411.0, "blind_time_s": 0.0}})
    out = tmp_path / "cmp"
    assert cli.main(["compare", "--scenario", str(case_study_path), "--lambdas", "1", "300", "--out", str(out),
                     "--no-record"]) == 0
    assert calls == [(1.0, out / "lambda_1", False, "auto"), (300.0, out / "lambda_300", False, "auto")]
    entries = json.loads((out / "compare.json").read_text())
    assert [e["lambda"] for e in entries] == [1.0, 300.0]
    assert entries[0]["run_dir"] == str(out / "lambda_1") and "scenario" not in entries[0]
    assert entries[1]["traversal_time_s"] == 411.0
    text = capsys.readouterr().out
    table = text[text.index("lambda  "):].splitlines()
    assert table[0].split() == ["lambda", "route", "traversal", "[s]", "blind", "[s]", "blind", "tiles", "result"]
    assert table[2].split() == ["1", "through", "blind", "region", "361.04", "12.50", "3", "succeeded"]
    assert table[3].split() == ["300", "around", "blind", "region", "411.00", "0.00", "0", "succeeded"]


def test_compare_fails_if_any_run_fails(case_study_path, tmp_path, monkeypatch):
    _fake_runs(monkeypatch, {
        1.0: {"blind_tiles_entered": 1},
        2.5: {"result": "failed_no_policy", "success": False, "blind_tiles_entered": 0}})
    out = tmp_path / "cmp"
    assert cli.main(["compare", "--scenario", str(case_study_path), "--lambdas", "1", "2.5", "--out", str(out)]) == 1
    assert (out / "compare.json").exists()
    assert [e["result"] for e in json.loads((out / "compare.json").read_text())] == ["succeeded", "failed_no_policy"]


def test_compare_validates_every_lambda_first(case_study_path, tmp_path, monkeypatch, capsys):
    calls = _fake_runs(monkeypatch, {1.0: {}})
    out = tmp_path / "cmp"
    assert cli.main(["compare", "--scenario", str(case_study_path), "--lambdas", "1", "-3", "--out", str(out)]) == 2
    assert calls == [] and not out.exists()
    assert "risk.lambda" in capsys.readouterr().err


def test_yaml_float_round_trips():
    for v in (1.0, 300.0, 1e-05, 2.5e16, 0.1):
        assert yaml.safe_load(cli.yaml_float(v)) == v
    assert cli.lambda_label(300.0) == "300" and cli.lambda_label(0.5) == "0.5"


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_line_only_on_a_terminal():
    tty = _Tty()
    line = ProgressLine(tty, enabled=True, max_rate_hz=1e6)
    assert line.update(format_progress(12.345, 7, "reach", False))
    assert line.update(format_progress(12.5, 8, "open_loop", True))
    line.close()
    assert tty.getvalue() == ("\rsim    12.35 s | tile 7 | mode reach | observed\x1b[K"
                              "\rsim    12.50 s | tile 8 | mode open_loop | BLIND\x1b[K\n")
    pipe = io.StringIO()
    quiet = ProgressLine(pipe, enabled=True)
    assert not quiet.update("x")
    disabled = ProgressLine(_Tty(), enabled=False)
    assert not disabled.update("x")
    quiet.close()
    assert pipe.getvalue() == ""


@pytest.mark.parametrize("command", [["run", "--in-process"], ["compare", "--lambdas", "1", "--in-process"]])
def test_out_naming_an_existing_file_exits_2_naming_it(command, case_study_path, tmp_path, capsys):
    existing = tmp_path / "a_file"
    existing.write_text("keep me")
    code = cli.main([command[0], "--scenario", str(case_study_path), "--out", str(existing), *command[1:]])
    assert code == 2
    err = capsys.readouterr().err
    assert "--out" in err and "is not a folder" in err and existing.read_text() == "keep me"
