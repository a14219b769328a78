"""The run folder's views: views.jsonl (through the tracker, both feeds), the paper's Fig. 1
(`blind-planner plot`), report.md for runs and folders, and the batch progress line."""

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.quiver import Quiver

from blind_planner.cli import main
from blind_planner.run.in_process import run_to_folder
from blind_planner.run.progress import RunsProgress
from blind_planner.run.recording import read_events
from blind_planner.run.results import RunResult
from blind_planner.run.tracker import RunTracker
from blind_planner.scenario.config import Scenario
from blind_planner.views import figure as fig_mod
from blind_planner.views.history import ViewHistory, abstraction_view, policy_view, read_views
from blind_planner.views.report import compare_report, run_markdown, summary_report
from blind_planner.views.run_folder import RunData, load_run
from msg_adapters import decode_json, encode_json

SCENARIO = "config/ci_small.yaml"


@pytest.fixture(scope="session")
def ci_run(tmp_path_factory):
    """A real in-process ci_small run (through the blind region)."""
    out = tmp_path_factory.mktemp("views") / "ci"
    outcome = run_to_folder(Scenario.load(SCENARIO), out)
    assert outcome.success
    return out


@pytest.fixture(scope="session")
def failed_run(tmp_path_factory):
    """A run that times out before it gets anywhere."""
    out = tmp_path_factory.mktemp("views") / "timeout"
    outcome = run_to_folder(Scenario.load(SCENARIO, ["sim.max_sim_time=0.3"]), out)
    assert not outcome.success
    return out


# -- views.jsonl ---------------------------------------------------------------------------------

def test_views_file_holds_every_version_before_the_end_in_order(ci_run):
    metrics = json.loads((ci_run / "metrics.json").read_text())
    lines = [json.loads(t) for t in (ci_run / "views.jsonl").read_text().splitlines()]
    end_ns = round(metrics["sim_time_s"] * 1e9)
    keys = [(r["stamp_ns"], r["kind"] != "abstraction", r["version"]) for r in lines]
    assert keys == sorted(keys) and all(r["stamp_ns"] < end_ns for r in lines)
    hist = read_views(ci_run / "views.jsonl")
    assert hist.abstractions and hist.policies and hist.abstractions[0]["stamp_ns"] == 0
    assert len(hist.policies) <= metrics["replans"]
    replans = {e["version"]: e["stamp_ns"] for e in read_events(ci_run / "events.jsonl") if e["event"] == "replanned"}
    for p in hist.policies:   # each policy line is the replan the planner reported
        assert replans[p["version"]] == p["stamp_ns"]
        assert len(p["route_facets"]) == len(p["route"]) - 1
    labels = {lab for a in hist.abstractions for t in a["tiles"] for lab in t["facets"]}
    assert "certified" in labels and labels <= {"certified", "excluded", "uncertain", "boundary"}
    tile = hist.abstractions[-1]["tiles"][0]
    assert set(tile) == {"id", "lo", "hi", "blind", "identified", "facets"}
    assert len(tile["facets"]) == 2 * len(tile["lo"])


def test_the_tracker_writes_the_same_file_from_the_monitors_feed(oracle_world, tmp_path):
    """The monitor decodes the published JSON, the in-process loop passes to_dict(): one line each;
    arrival order, resends and versions stamped at or after the end do not change the closed file."""
    scenario, abstraction, policy = oracle_world
    docs = [("a", abstraction.to_dict()), ("p", policy.to_dict())]
    later = abstraction.to_dict() | {"version": abstraction.version + 1, "stamp_ns": 2 * scenario.period_ns}
    late_policy = policy.to_dict() | {"version": policy.version + 1, "stamp_ns": 5 * scenario.period_ns}

    def feed(tracker, items, via_json):
        for kind, doc in items:
            if via_json:
                schema = "blind_planner/abstraction" if kind == "a" else "blind_planner/policy"
                doc = decode_json(encode_json(schema, doc), schema)
            (tracker.on_abstraction if kind == "a" else tracker.on_policy)(doc)

    files = []
    for name, items, via_json in (("local", docs + [("a", later), ("p", late_policy)], False),
                                  ("ros", [("p", late_policy), ("a", later)] + docs[::-1] + docs, True)):
        tracker = RunTracker(scenario, tmp_path / name)
        feed(tracker, items, via_json)
        tracker.end(RunResult.TIMEOUT, "test", 5 * scenario.period_ns)
        tracker.close()
        files.append((tmp_path / name / "views.jsonl").read_bytes())
    assert files[0] == files[1]
    kinds = [json.loads(t)["kind"] for t in files[0].decode().splitlines()]
    assert kinds == ["abstraction", "policy", "abstraction"]    # the policy stamped at the end is dropped
    assert abstraction_view(abstraction.to_dict())["tiles"][0]["facets"] == \
        abstraction.tiles[min(abstraction.tiles)].facet_labels
    assert policy_view(policy.to_dict())["route"] == list(policy.route)


# -- the figure ----------------------------------------------------------------------------------

def _gids(ax, prefix):
    return [a for a in ax.get_children() if isinstance(a.get_gid(), str) and a.get_gid().startswith(prefix)]


def _line(ax, gid):
    lines = [ln for ln in ax.get_lines() if ln.get_gid() == gid]
    return lines[0] if lines else None


def test_figure_has_a_row_per_run_and_the_papers_artists(ci_run, failed_run):
    runs = [load_run(ci_run), load_run(failed_run)]
    fig = fig_mod.run_figure(runs)
    axes = fig.get_axes()
    assert len(axes) == 6
    ci = runs[0]
    times = fig_mod.default_times(ci)
    sight_lost = ci.first_event("sight_lost")["t"]
    assert [t for t, _ in times] == [ci.t[0], sight_lost, ci.end_time]
    for col, ax in enumerate(axes[:3]):
        title = ax.get_title()
        assert "λ = 1" in title and f"t = {times[col][0]:.2f} s" in title
        tiles = _gids(ax, "tile:")
        roles = [p.get_gid().split(":")[1] for p in tiles]
        assert roles.count("start") == 1 and roles.count("target") == 1 and "blind" in roles
        colours = {p.get_gid().split(":")[1]: p.get_facecolor() for p in tiles}
        assert colours["start"] == to_rgba(fig_mod.START_COLOR) and colours["target"] == to_rgba(fig_mod.TARGET_COLOR)
        assert colours["blind"] == to_rgba(fig_mod.BLIND_COLOR)
        start = next(p for p in tiles if ":start:" in p.get_gid())
        x0, y0 = start.get_xy()
        assert x0 <= ci.start[0] <= x0 + start.get_width() and y0 <= ci.start[1] <= y0 + start.get_height()
        traj = _line(ax, "trajectory")
        assert traj is not None and to_rgba(traj.get_color()) == to_rgba("black")
        np.testing.assert_allclose(traj.get_xydata()[-1], ci.x[ci.t <= times[col][0] + 1e-9][-1])
    mid = axes[1]
    route = _line(mid, "route")
    assert route is not None and to_rgba(route.get_color()) == to_rgba("red") and len(route.get_xdata()) >= 2
    arrows = [c for c in mid.collections if isinstance(c, Quiver)]
    assert any(q.get_gid() == "certified" and tuple(q.get_facecolor()[0]) == to_rgba(fig_mod.CERTIFIED_COLOR)
               for q in arrows)
    assert "λ = 1" in axes[3].get_title() and "decision point" in axes[4].get_title()


def test_excluded_facets_are_red_arrows_and_blind_tiles_shaded():
    tiles = [{"id": 1, "lo": [0.0, 0.0], "hi": [1.0, 1.0], "blind": False, "identified": True,
              "facets": ["excluded", "certified", "boundary", "uncertain"]},
             {"id": 2, "lo": [1.0, 0.0], "hi": [2.0, 1.0], "blind": True, "identified": False,
              "facets": ["certified", "excluded", "boundary", "boundary"]},
             {"id": 3, "lo": [2.0, 0.0], "hi": [3.0, 1.0], "blind": False, "identified": False,
              "facets": ["explorable", "uncertain", "uncertain", "uncertain"]}]
    hist = ViewHistory([{"kind": "abstraction", "stamp_ns": 0, "version": 1, "target_tile": 3, "tiles": tiles}],
                       [{"kind": "policy", "stamp_ns": 0, "version": 1, "abstraction_version": 1, "start_tile": 1,
                         "route": [1, 2, 3], "route_facets": [1, 1], "goal": None}])
    run = RunData(path=Path("synthetic"),
                  scenario={"workspace": [[0, 3], [0, 1]], "start": [0.5, 0.5], "target": [2.5, 0.5],
                            "blind_regions": [[[1, 2], [0, 1]]], "risk": {"lambda": 300}},
                  metrics=None, t=np.array([0.0, 1.0]), x=np.array([[0.5, 0.5], [1.2, 0.5]]),
                  observed=np.array([True, False]), views=hist)
    fig = fig_mod.run_figure([run], times=[0.0, 0.5, 1.0], whole_workspace=True)
    ax = fig.get_axes()[0]
    quivers = {q.get_gid(): q for q in ax.collections if isinstance(q, Quiver)}
    assert quivers["excluded"].N == 2 and quivers["certified"].N == 2
    assert tuple(quivers["excluded"].get_facecolor()[0]) == to_rgba(fig_mod.EXCLUDED_COLOR)
    assert quivers["explorable"].N == 1
    assert tuple(quivers["explorable"].get_facecolor()[0]) == to_rgba(fig_mod.EXPLORABLE_COLOR)
    blind = _gids(ax, "tile:blind:")
    assert len(blind) == 1 and blind[0].get_facecolor() == to_rgba(fig_mod.BLIND_COLOR)
    route = _line(ax, "route").get_xydata()
    np.testing.assert_allclose(route, [[0.5, 0.5], [1.0, 0.5], [1.5, 0.5], [2.0, 0.5], [2.5, 0.5]])
    assert "λ = 300" in ax.get_title()


def test_plot_command_writes_png_svg_pdf_and_respects_times(ci_run, tmp_path, capsys):
    folder = tmp_path / "copy"
    shutil.copytree(ci_run, folder)
    assert main(["plot", str(folder)]) == 0
    assert (folder / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "[figure.png](figure.png)" in (folder / "report.md").read_text()
    assert main(["plot", str(folder), "--out", str(tmp_path / "f.svg"), "--times", "0", "1", "2"]) == 0
    svg = (tmp_path / "f.svg").read_text()
    assert "<svg" in svg and "t = 1.00 s" in svg
    assert main(["plot", str(folder), "--out", str(tmp_path / "f.pdf")]) == 0
    assert (tmp_path / "f.pdf").read_bytes()[:5] == b"%PDF-"
    run = load_run(folder)
    fig = fig_mod.run_figure([run], times=[0.0, 1.0, 2.0])
    for ax, t in zip(fig.get_axes(), (0.0, 1.0, 2.0)):
        assert f"t = {t:.2f} s" in ax.get_title()
        np.testing.assert_allclose(_line(ax, "trajectory").get_xydata()[-1], run.x[run.t <= t + 1e-9][-1])


@pytest.mark.parametrize("argv, needle", [
    (["plot", "{tmp}/missing"], "{tmp}/missing"),
    (["plot", "{tmp}/empty"], "{tmp}/empty: no trajectory.csv"),
    (["plot", "{run}", "--times", "0", "nan", "1"], "--times"),
    (["plot", "{run}", "--times", "0", "-1", "1"], "--times"),
    (["plot", "{run}", "--out", "{tmp}/f.jpg"], "{tmp}/f.jpg"),
])
def test_plot_bad_input_is_exit_2_naming_it(argv, needle, ci_run, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    fill = {"tmp": str(tmp_path), "run": str(ci_run)}
    assert main([a.format(**fill) for a in argv]) == 2
    assert needle.format(**fill) in capsys.readouterr().err


def test_plot_needs_three_times(ci_run, capsys):
    assert main(["plot", str(ci_run), "--times", "0", "1"]) == 2


# -- report.md -----------------------------------------------------------------------------------

def test_run_report_has_the_metrics_and_key_events(ci_run):
    text = (ci_run / "report.md").read_text()
    metrics = json.loads((ci_run / "metrics.json").read_text())
    events = read_events(ci_run / "events.jsonl")
    assert f"— {metrics['result']}" in text.splitlines()[0]
    assert f"| replans | {metrics['replans']} |" in text
    assert f"| blind tiles entered | {metrics['blind_tiles_entered']} |" in text
    assert f"{metrics['traversal_time_s']:.2f}".rstrip("0") in text
    for name in ("sight_lost", "sight_regained", "target_reached", "run_end_decided"):
        e = next(e for e in events if e["event"] == name)
        assert f"| {e['t']:.2f} | {name} |" in text
    assert "mode_changed" in text and "BLIND_OPEN_LOOP" in text
    assert "| 0.00 | tile_entered | blind=False" not in text      # routine events are left out
    assert "bag: none (in-process run)" in text and "[views.jsonl](views.jsonl)" in text
    assert "blind regions: [-1, 2] × [-1, 1]" in text


def test_failed_and_unfinished_runs_get_a_report(failed_run, tmp_path):
    text = (failed_run / "report.md").read_text()
    metrics = json.loads((failed_run / "metrics.json").read_text())
    assert metrics["result"] == "timeout" and "— timeout" in text
    assert metrics["failure_reason"] in text and "run_end_decided" in text
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    shutil.copy(failed_run / "events.jsonl", unfinished)
    shutil.copy(failed_run / "scenario.resolved.yaml", unfinished)
    text = run_markdown(unfinished)
    assert "unfinished" in text and "metrics.json is missing" in text and "ci_small" in text


def test_summary_report_of_runs(ci_run, failed_run, tmp_path):
    path = summary_report(tmp_path, [ci_run, failed_run])
    text = path.read_text()
    assert path == tmp_path / "report.md" and "2 runs, 2 finished, 1 succeeded." in text
    assert "`sim.max_sim_time`" in text                         # what differs between the runs
    assert "| succeeded |" in text and "| timeout |" in text and "Failures:" in text
    assert "ci/report.md" in text and "timeout/report.md" in text


def test_compare_writes_a_folder_report_and_progress(tmp_path, capsys):
    out = tmp_path / "cmp"
    code = main(["compare", "--scenario", SCENARIO, "--lambdas", "1", "300", "--set", "sim.max_sim_time=0.1",
                 "--out", str(out), "--in-process"])
    assert code == 1                                             # both time out
    text = (out / "report.md").read_text()
    assert "[lambda_1](lambda_1/report.md)" in text and "[lambda_300](lambda_300/report.md)" in text
    assert "`risk.lambda`" in text and (out / "lambda_300" / "report.md").exists()
    assert "runs 1/2" not in capsys.readouterr().out             # not a terminal: no progress line
    assert compare_report(out) == out / "report.md"


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_runs_progress_prints_runs_done_and_eta_on_a_terminal():
    stream = _Tty()
    progress = RunsProgress(4, stream=stream)
    progress.done(1)
    progress.done(4)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("runs 1/4 [") and "ETA" in lines[0] and "25%" in lines[0]
    assert lines[1].startswith("runs 4/4 [") and "100%" in lines[1]
    quiet = io.StringIO()
    RunsProgress(2, stream=quiet).done(1)
    RunsProgress(2, stream=_Tty(), enabled=False).done(1)
    assert quiet.getvalue() == ""
