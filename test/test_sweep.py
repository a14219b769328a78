"""``blind-planner sweep``: grid expansion, resume, bad input, a real in-process sweep, a Dask cluster."""

from __future__ import annotations

import csv
import json
import os
from concurrent.futures import Executor, Future
from pathlib import Path

import pytest

from blind_planner import cli
from blind_planner.errors import ConfigError
from blind_planner.run import sweep
from blind_planner.scenario.config import Scenario
from blind_planner.views.sweep_plot import PANELS, X_LABEL, sweep_figure

ROOT = Path(__file__).resolve().parents[1]
CI_SMALL = ROOT / "config" / "ci_small.yaml"
#: Keep real runs short (about 4 s each in process) but meaningful: they cross a 1 x 2 m blind
#: region (two blind tiles) and reach the target.
CHEAP = ["--set", "risk.estimator=paper", "--set", "risk.schedule=paper", "--set", "risk.n_samples=200",
         "--set", "blind_regions=[[[0, 1], [-1, 1]]]"]


def read_csv(path: Path) -> tuple[list[str], list[dict]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


# -- the grid, without running anything ---------------------------------------------------------

def test_grid_is_lambdas_by_seeds_with_every_seed_key():
    specs = sweep.expand_grid([0.1, 1.0, 300.0], [0, 1], ["risk.n_samples=200"])
    assert [s.rel_dir for s in specs] == ["lam_0.1/seed_0", "lam_0.1/seed_1", "lam_1/seed_0", "lam_1/seed_1",
                                          "lam_300/seed_0", "lam_300/seed_1"]
    s = specs[3]
    assert (s.lam, s.seed) == (1.0, 1)
    assert s.overrides == ("risk.n_samples=200", "risk.lambda=1.0", "risk.seed=1", "sim.seed=1", "gate.seed=1")
    data = Scenario.load(CI_SMALL, list(s.overrides)).data
    assert (data["risk"]["lambda"], data["risk"]["seed"], data["sim"]["seed"], data["gate"]["seed"]) == (1.0, 1, 1, 1)
    assert sweep.value_label(1e-05) == "1e-05" and sweep.value_label(0.1234567) == "0.1234567"


def test_vary_is_a_product_with_its_own_folder_level():
    vary = sweep.parse_vary(["gate.noise_std=0,0.01", "start=[0.5, 3.0],[-0.5, 3.0]"])
    assert vary == [("gate.noise_std", ["0", "0.01"]), ("start", ["[0.5, 3.0]", "[-0.5, 3.0]"])]
    specs = sweep.expand_grid([1.0], [0], [], vary)
    assert len(specs) == 4
    assert specs[1].rel_dir == "lam_1/gate.noise_std_0/start__-0.5__3.0_/seed_0"
    assert specs[1].vary == (("gate.noise_std", "0"), ("start", "[-0.5, 3.0]"))
    assert "gate.noise_std=0" in specs[1].overrides and "start=[-0.5, 3.0]" in specs[1].overrides
    data = Scenario.load(CI_SMALL, list(specs[1].overrides)).data
    assert data["start"] == [-0.5, 3.0]


@pytest.mark.parametrize(("call", "message"), [
    (lambda: sweep.expand_grid([], [0]), "--lambdas: give at least one value"),
    (lambda: sweep.expand_grid([1, 1.0], [0]), "--lambdas: value given twice: 1"),
    (lambda: sweep.expand_grid([1], [-1]), "--seeds: seeds must be distinct non-negative"),
    (lambda: sweep.expand_grid([1], [0], ["risk.lambda=3"]), "--set: risk.lambda is set by the sweep"),
    (lambda: sweep.expand_grid([1], [0], ["gate.seed=3"]), "--set: gate.seed is set by the sweep"),
    (lambda: sweep.parse_vary(["risk.seed=1,2"]), "--vary: risk.seed is set by the sweep"),
    (lambda: sweep.parse_vary(["gate.noise_std"]), "--vary: expected key.path=value1,value2"),
    (lambda: sweep.parse_vary(["gate.noise_std=0,,1"]), "--vary: gate.noise_std: empty value"),
    (lambda: sweep.parse_vary(["gate.noise_std=0,0"]), "a value is given twice"),
    (lambda: sweep.expand_grid([1], [0], [], [("name", ["a/b", "a_b"])]), "share the folder"),
])
def test_bad_grids_name_what_is_wrong(call, message):
    with pytest.raises(ConfigError) as err:
        call()
    assert message in str(err.value)


def test_bad_input_is_exit_2_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "sweep"
    base = ["sweep", "--scenario", str(CI_SMALL), "--in-process", "--out", str(out)]
    cases = [
        (["--lambdas", "1", "--set", "risk.bogus=1"], "risk.bogus: unknown key"),
        (["--lambdas", "1", "--vary", "gate.noise_std=0,-1"], "gate.noise_std: must be a non-negative number"),
        (["--lambdas", "1", "--seeds", "-2"], "--seeds: must be a positive number of seeds, got -2"),
        (["--lambdas", "1", "--seeds", "0"], "--seeds: must be a positive number"),
        (["--lambdas", "1", "--first-seed", "-1"], "--first-seed: must be non-negative"),
        (["--lambdas", "1", "--jobs", "0"], "--jobs: must be at least 1"),
        (["--lambdas", "-1"], "risk.lambda: must be a non-negative number"),
        (["--lambdas"], "--lambdas: expected at least one argument"),
    ]
    for extra, message in cases:
        assert cli.main(base + extra) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert not out.exists()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert cli.main(["sweep", "--scenario", str(CI_SMALL), "--lambdas", "1", "--out", str(a_file)]) == 2
    assert "--out: " in capsys.readouterr().err and a_file.read_text() == "x"


class InlineExecutor(Executor):
    """A fake executor: runs each submitted call at once in this process; counts the calls."""

    def __init__(self):
        self.submitted: list[dict] = []

    def submit(self, fn, /, *args, **kwargs):
        self.submitted.append(args[0])
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as exc:   # noqa: BLE001
            fut.set_exception(exc)
        return fut


def fake_worker(outcomes: dict[str, str]):
    """A worker that writes a metrics.json like a run's, with the result ``outcomes`` names for its
    folder (default succeeded); ``raise`` makes it raise, as a worker that died."""
    def work(task: dict) -> dict:
        run_dir = Path(task["run_dir"])
        what = next((v for k, v in outcomes.items() if task["run_dir"].endswith(k)), "succeeded")
        if what == "raise":
            raise RuntimeError("worker lost")
        data = Scenario.load(task["scenario"], task["overrides"]).data
        run_dir.mkdir(parents=True, exist_ok=True)
        ok = what == "succeeded"
        metrics = {"result": what, "success": ok, "failure_reason": None if ok else what, "scenario": data,
                   "traversal_time_s": 2.0 + data["risk"]["lambda"] / 100 if ok else None,
                   "blind_time_s": 0.2, "blind_tiles_entered": 2, "unintended_transitions": data["sim"]["seed"],
                   "predicted_time_s": 2.5, "replans": 1, "final_error_m": 0.1, "wall_time_s": 1.0}
        (run_dir / "metrics.json").write_text(json.dumps(metrics))
        info = {"pid": 1000 + data["sim"]["seed"], "host": "fake", "result": what, "success": ok,
                "failure_reason": metrics["failure_reason"], "error": None, "wall_s": 1.0}
        (run_dir / sweep.RUN_INFO).write_text(json.dumps(info))
        return info
    return work


def test_resume_reruns_only_what_is_not_final(tmp_path, capsys):
    out = tmp_path / "sweep"
    plan = sweep.plan_sweep(CI_SMALL, [1.0, 300.0], 2, out, overrides=["risk.n_samples=200"])
    ex = InlineExecutor()
    worker = fake_worker({"lam_1/seed_1": "raise", "lam_300/seed_0": "interrupted", "lam_300/seed_1": "timeout"})
    first = sweep.run_sweep(plan, sweep.RunOptions(in_process=True), jobs=2, executor=ex, worker=worker)
    assert len(ex.submitted) == 4 and not first.complete
    cols, rows = read_csv(out / sweep.SWEEP_CSV)
    assert cols == ["lambda", "seed", *sweep.METRIC_COLUMNS]
    by_dir = {r["run_dir"]: r for r in rows}
    assert [r["run_dir"] for r in rows] == ["lam_1/seed_0", "lam_1/seed_1", "lam_300/seed_0", "lam_300/seed_1"]
    assert by_dir["lam_1/seed_0"]["success"] == "true" and by_dir["lam_1/seed_0"]["traversal_time_s"] == "2.01"
    assert by_dir["lam_1/seed_0"]["predicted_time_s"] == "2.5" and by_dir["lam_1/seed_0"]["prediction_error_s"] == \
        repr(2.01 - 2.5)
    assert by_dir["lam_1/seed_1"]["result"] == "error" and "worker lost" in by_dir["lam_1/seed_1"]["failure_reason"]
    assert by_dir["lam_300/seed_0"]["result"] == "interrupted"
    assert by_dir["lam_300/seed_1"]["success"] == "false" and by_dir["lam_300/seed_1"]["result"] == "timeout"
    assert by_dir["lam_300/seed_1"]["traversal_time_s"] == "" and by_dir["lam_300/seed_1"]["unintended_transitions"] \
        == "1"
    assert "[4/4]" in capsys.readouterr().out

    # a resumed sweep runs the errored and the interrupted run again, nothing else
    ex2 = InlineExecutor()
    second = sweep.run_sweep(plan, sweep.RunOptions(in_process=True), jobs=2, executor=ex2, worker=fake_worker({}))
    assert sorted(Path(t["run_dir"]).relative_to(out).as_posix() for t in ex2.submitted) == \
        ["lam_1/seed_1", "lam_300/seed_0"]
    assert second.complete and second.skipped == 2
    doc = json.loads((out / sweep.SWEEP_JSON).read_text())
    assert [r["state"] for r in doc["runs"]] == ["skipped", "ran", "ran", "skipped"]
    assert doc["complete"] and doc["seed_keys"] == list(sweep.SEED_KEYS) and doc["lambdas"] == [1.0, 300.0]
    assert [r["result"] for r in read_csv(out / sweep.SWEEP_CSV)[1]] == ["succeeded"] * 3 + ["timeout"]

    # nothing left: nothing is submitted, the csv is rebuilt the same
    ex3 = InlineExecutor()
    before = (out / sweep.SWEEP_CSV).read_text()
    sweep.run_sweep(plan, sweep.RunOptions(in_process=True), jobs=2, executor=ex3, worker=fake_worker({}))
    assert ex3.submitted == [] and (out / sweep.SWEEP_CSV).read_text() == before

    # another --set: every folder holds another scenario's run, so all run again
    changed = sweep.plan_sweep(CI_SMALL, [1.0, 300.0], 2, out, overrides=["risk.n_samples=300"])
    assert {sweep.run_state(changed.run_dir(s), changed.expected[s.rel_dir]) for s in changed.specs} == {sweep.STALE}
    ex4 = InlineExecutor()
    sweep.run_sweep(changed, sweep.RunOptions(in_process=True), jobs=2, executor=ex4, worker=fake_worker({}))
    assert len(ex4.submitted) == 4


def test_a_varied_key_is_a_csv_column_and_a_line_per_value(tmp_path):
    plan = sweep.plan_sweep(CI_SMALL, [1.0, 10.0], 2, tmp_path / "s", first_seed=3,
                            vary_texts=["gate.noise_std=0,0.01"])
    assert plan.seeds == [3, 4] and len(plan.specs) == 8
    sweep.run_sweep(plan, sweep.RunOptions(in_process=True), jobs=1, executor=InlineExecutor(), worker=fake_worker({}))
    cols, rows = read_csv(plan.out / sweep.SWEEP_CSV)
    assert cols[:3] == ["lambda", "seed", "gate.noise_std"]
    assert [(r["gate.noise_std"], r["seed"]) for r in rows[:4]] == [("0", "3"), ("0", "4"), ("0.01", "3"),
                                                                     ("0.01", "4")]
    assert rows[2]["run_dir"] == "lam_1/gate.noise_std_0.01/seed_3"
    fig = sweep_figure(sweep.collect_rows(plan), plan.vary_keys)
    assert len(fig.axes) == 3 and len(fig.axes[1].get_lines()) == 2   # one median line per value
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["gate.noise_std=0", "gate.noise_std=0.01"]


def test_an_interrupted_sweep_still_writes_its_files(tmp_path, capsys):
    plan = sweep.plan_sweep(CI_SMALL, [1.0, 3.0, 10.0], 1, tmp_path / "s")
    done = fake_worker({})

    def worker(task):
        if "lam_3" in task["run_dir"]:
            raise KeyboardInterrupt
        return done(task)

    outcome = sweep.run_sweep(plan, sweep.RunOptions(in_process=True), jobs=1, executor=InlineExecutor(),
                              worker=worker)
    assert outcome.interrupted and not outcome.complete
    assert [r["result"] for r in read_csv(plan.out / sweep.SWEEP_CSV)[1]] == ["succeeded", "not_run", "not_run"]
    doc = json.loads((plan.out / sweep.SWEEP_JSON).read_text())
    assert doc["interrupted"] and [r["state"] for r in doc["runs"]] == ["ran", "not_run", "not_run"]
    assert "sweep interrupted" in capsys.readouterr().err


def test_worker_tasks_are_plain_data_and_the_pool_size_is_bounded(tmp_path):
    import pickle

    plan = sweep.plan_sweep(CI_SMALL, [1.0], 1, tmp_path / "s")
    task = sweep.run_task(plan, plan.specs[0], sweep.RunOptions(in_process=True))
    assert pickle.loads(pickle.dumps(task)) == task and Path(task["run_dir"]).is_absolute()
    assert pickle.loads(pickle.dumps(sweep.execute_run)) is sweep.execute_run   # importable by reference
    cores = os.cpu_count() or 1
    assert sweep.local_workers(64, 1000) == cores and sweep.local_workers(64, 1) == 1 and sweep.local_workers(1, 9) == 1


def test_the_worker_records_a_failing_run_and_never_raises(tmp_path):
    plan = sweep.plan_sweep(CI_SMALL, [1.0], 1, tmp_path / "s")
    task = sweep.run_task(plan, plan.specs[0], sweep.RunOptions(in_process=True))
    task["overrides"] = ["risk.bogus=1"]   # as if the scenario changed after planning
    info = sweep.execute_run(task)
    assert info["result"] == "error" and not info["success"] and "unknown key" in info["failure_reason"]
    assert info["pid"] == os.getpid()
    row = sweep.collect_rows(plan)[0]
    assert row["result"] == "error" and row["success"] is False and "unknown key" in row["failure_reason"]


def test_the_plot_has_three_panels_over_lambda():
    rows = [{"lambda": lam, "seed": s, "success": s == 0 or lam < 100, "traversal_time_s": 3.0 + s,
             "blind_time_s": 0.2 * s, "unintended_transitions": s} for lam in (0.0, 1.0, 300.0) for s in (0, 1)]
    fig = sweep_figure(rows)
    assert [(a.get_xlabel(), a.get_ylabel()) for a in fig.axes] == [(X_LABEL, p[1]) for p in PANELS]
    assert {a.get_xscale() for a in fig.axes} == {"symlog"}   # lambda 0 is on the axis
    assert sweep_figure([r for r in rows if r["lambda"] > 0]).axes[0].get_xscale() == "log"


# -- real runs --------------------------------------------------------------------------------

def check_figure_of(rows: list[dict]) -> None:
    fig = sweep_figure(rows)
    assert len(fig.axes) == 3
    assert [a.get_xlabel() for a in fig.axes] == [X_LABEL] * 3
    assert [a.get_ylabel() for a in fig.axes] == ["traversal time [s]", "blind time [s]", "unintended transitions"]
    assert all(a.get_xscale() == "log" for a in fig.axes)


@pytest.mark.slow
def test_sweep_on_ci_small_in_process(tmp_path, capsys):
    """The "done when": three lambdas x two seeds in process on two workers; csv, json, plot; resume."""
    out = tmp_path / "tmp"
    argv = ["sweep", "--scenario", str(CI_SMALL), "--lambdas", "1", "10", "300", "--seeds", "2", "--in-process",
            "--jobs", "2", "--out", str(out), *CHEAP]
    assert cli.main(argv) == 0, capsys.readouterr().err
    cols, rows = read_csv(out / "sweep.csv")
    assert cols == ["lambda", "seed", "success", "result", "failure_reason", "traversal_time_s", "blind_time_s",
                    "blind_tiles_entered", "unintended_transitions", "predicted_time_s", "prediction_error_s",
                    "replans", "final_error_m", "wall_time_s", "pid", "host", "run_dir"]
    assert len(rows) == 6
    assert [(float(r["lambda"]), int(r["seed"])) for r in rows] == [(lam, s) for lam in (1, 10, 300) for s in (0, 1)]
    for r in rows:
        assert r["success"] == "true" and r["result"] == "succeeded", r
        assert float(r["traversal_time_s"]) > 0 and float(r["blind_time_s"]) > 0 and int(r["blind_tiles_entered"]) > 0
        # the planner's prediction at the start (metrics.json predicted_time_s) fills its column
        predicted = json.loads((out / r["run_dir"] / "metrics.json").read_text())["predicted_time_s"]
        assert float(r["predicted_time_s"]) == predicted > 0
        assert float(r["prediction_error_s"]) == pytest.approx(float(r["traversal_time_s"]) - predicted)
        assert (out / r["run_dir"] / "metrics.json").is_file() and (out / r["run_dir"] / "trajectory.csv").is_file()
        assert int(r["pid"]) != os.getpid()   # each run in a worker process
    assert len({r["pid"] for r in rows}) == 6   # a fresh process per run
    assert (out / "sweep.png").stat().st_size > 10_000
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["mode"] == "in_process" and doc["jobs"] == min(2, os.cpu_count() or 1) and doc["complete"]
    assert doc["overrides"] == [a for a in CHEAP if a != "--set"]
    sc = json.loads((out / "lam_10" / "seed_1" / "metrics.json").read_text())["scenario"]
    assert (sc["risk"]["lambda"], sc["risk"]["seed"], sc["sim"]["seed"], sc["gate"]["seed"]) == (10.0, 1, 1, 1)
    check_figure_of(sweep.collect_rows(sweep.plan_sweep(CI_SMALL, [1, 10, 300], 2, out,
                                                        overrides=doc["overrides"])))
    printed = capsys.readouterr().out
    assert "6 to run" in printed and "[6/6]" in printed and "succeeded" in printed

    # a partly finished sweep: one run lost its metrics, only it runs again
    (out / "lam_10" / "seed_1" / "metrics.json").unlink()
    assert cli.main(argv) == 0
    doc = json.loads((out / "sweep.json").read_text())
    assert [r["state"] for r in doc["runs"]].count("skipped") == 5
    assert [r["run_dir"] for r in doc["runs"] if r["state"] == "ran"] == ["lam_10/seed_1"]
    assert len(read_csv(out / "sweep.csv")[1]) == 6
    assert "1 to run" in capsys.readouterr().out


@pytest.mark.slow
def test_sweep_on_a_dask_cluster_of_two_worker_processes(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None,
                                  host="127.0.0.1") as cluster, distributed.Client(cluster) as client:
        worker_pids = set(client.run(os.getpid).values())
        out = tmp_path / "dask"
        argv = ["sweep", "--scenario", str(CI_SMALL), "--lambdas", "1", "300", "--seeds", "1", "--in-process",
                "--scheduler", cluster.scheduler_address, "--out", str(out), *CHEAP, "--set", "sim.max_sim_time=1.0"]
        assert cli.main(argv) == 0, capsys.readouterr().err
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["scheduler"] == cluster.scheduler_address and doc["jobs"] is None
    pids = [r["pid"] for r in doc["runs"]]
    assert len(pids) == 2 and len(set(pids)) == 2, pids   # one run on each worker process
    assert set(pids) <= worker_pids and os.getpid() not in pids
    rows = read_csv(out / "sweep.csv")[1]
    assert [r["result"] for r in rows] == ["timeout", "timeout"]   # sim.max_sim_time = 1 s: short runs
    assert (out / "sweep.png").is_file()
