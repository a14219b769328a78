"""docs/RELIABILITY.md: every fault and bad input we try, how many cases, and the outcome (``make reliability``).

``python -m blind_planner.tools.reliability_report [--out docs/RELIABILITY.md] [--seeds 10] [--quick]``

Three kinds of evidence, all rerun by this one command:

1. **Test groups** (pytest, JUnit XML): each row names a fault class, the tests that exercise it,
   how many test cases ran (parametrised cases and hypothesis-driven tests each count once; the
   hypothesis example counts are in the description) and how many passed.
2. **Pose loss** (``tools.dropout_report``): the in-process closed loop on ci_small at 20 % and 40 %
   gate drops, ``control.max_dropout_steps`` at 0 and at the default, over ``--seeds`` gate seeds.
3. **Clean shutdown**: ROS runs of the case study (both lambda, ``--shutdown-runs`` each) whose
   every node must exit 0 (``metrics.json`` ``node_exit_codes``).

4. **Measurement noise** (``tools.noise_report``): the in-process closed loop on ci_small and the
   case study at 1 cm and 5 cm Gaussian pose noise, over ``--seeds`` gate / simulator seeds.

``--quick`` runs the test groups only (for a smoke check).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Group:
    """A fault class and the tests that exercise it."""

    fault: str
    tried: str
    tests: tuple[str, ...]
    repeated: bool = False   #: run ``--e2e-repeats`` times in a row (flakiness shows as a failed repeat)


GROUPS = (
    Group("Scenario expressions that try to run code, hang or overflow",
          "29 code payloads (attribute access, calls, lambdas, strings...), 14 resource bounds "
          "(9**9**9**9, huge literals, deep nesting, x1/0, log(0), sqrt(-1)), 2,000 fuzzed token strings",
          ("test/test_expressions.py",)),
    Group("Scenario files: malformed, hostile or out of range",
          "10,000 random values at random keys, 10,000 random YAML texts, 10,000 random --set overrides; "
          "non-UTF-8, 5000-deep nesting, alias bomb, 2 MiB file; tiny h_min, extreme rates, 10^12 samples, "
          "4-D workspace, dynamic tracking with n = 3, non-finite dynamics",
          ("test/test_fuzz_scenario.py", "test/test_config.py")),
    Group("CLI arguments and exit status 2", "every subcommand that loads a scenario, bad files and bad --set",
          ("test/test_cli.py",)),
    Group("Hostile or malformed messages (decoders)",
          "hypothesis: 10,000 strings and envelopes per JSON decoder, 10,000 geometry messages, "
          "10,000 damaged documents; '[' * 100000, 1e999",
          ("test/test_fuzz_decoders.py", "test/test_msg_adapters.py")),
    Group("Hostile messages sent to live nodes", "bad ticks, documents, poses, commands and goals per node topic",
          ("test/test_step_nodes_robustness.py",)),
    Group("A second publisher on pose (impostor poses)",
          "conflicting poses before, after and for future steps; a live impostor during a ROS run",
          ("test/test_lockstep_core.py",
           "test/test_end_to_end.py::test_a_second_pose_publisher_cannot_replace_the_gates_poses")),
    Group("Rejections in the run record", "per node and topic counts, goal rejections and pose conflicts as events",
          ("test/test_run_monitor.py",)),
    Group("Killed nodes and orchestrator, signals, stuck or missing nodes",
          "SIGKILL of a node, SIGTERM/SIGKILL of the orchestrator, a node that never joins or dies at start-up",
          ("test/test_orchestrator.py",)),
    Group("Shutdown races", "an exception racing the shutdown (take_message) vs one while running",
          ("test/test_node_shutdown.py",)),
    Group("Determinism under ROS (goal changes, dropouts, repeated runs)",
          "lockstep ROS runs vs the in-process loop, byte for byte, the whole file repeated in a row",
          ("test/test_end_to_end.py",), repeated=True),
)


def run_group(group: Group, workdir: Path, repeats: int = 1) -> dict:
    """Run a group's tests (``repeats`` times in a row for a repeated group); count cases and passes
    from pytest's JUnit XML."""
    t0 = time.monotonic()
    cases = passed = skipped = 0
    failed: list[str] = []
    exit_code = 0
    for r in range(repeats if group.repeated else 1):
        xml = workdir / f"group_{abs(hash(group.fault))}_{r}.xml"
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
                               *group.tests], cwd=ROOT, capture_output=True, text=True)
        exit_code = exit_code or proc.returncode
        if not xml.exists():
            failed.append(f"pytest exited {proc.returncode} without results (repeat {r + 1})")
            continue
        for case in ET.parse(xml).getroot().iter("testcase"):
            cases += 1
            if case.find("skipped") is not None:
                skipped += 1
            elif case.find("failure") is not None or case.find("error") is not None:
                failed.append(f"{case.get('name', '?')} (repeat {r + 1})")
            else:
                passed += 1
    tried = group.tried + (f" ({repeats} times)" if group.repeated and repeats > 1 else "")
    return {"fault": group.fault, "tried": tried, "tests": list(group.tests), "cases": cases,
            "passed": passed, "skipped": skipped, "failed": failed, "exit_code": exit_code,
            "wall_s": round(time.monotonic() - t0, 1)}


def loss_figures(seeds: int, jobs: int) -> list[dict]:
    """Success over seeds at 20 % and 40 % pose loss, with and without bridging."""
    from concurrent.futures import ProcessPoolExecutor

    from blind_planner.scenario.config import DEFAULTS
    from blind_planner.tools import dropout_report

    limits = sorted({0, int(DEFAULTS["control"]["max_dropout_steps"])})
    grid = [("config/ci_small.yaml", s, limit, p) for p in (0.2, 0.4) for s in range(seeds) for limit in limits]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        rows = list(pool.map(dropout_report.run_one, *zip(*grid, strict=True)))
    return dropout_report.summary(rows)


def noise_figures(seeds: int, jobs: int) -> list[dict]:
    """Success over seeds at 1 cm and 5 cm pose noise, on ci_small and the case study."""
    from concurrent.futures import ProcessPoolExecutor

    from blind_planner.tools import noise_report

    out = []
    for scenario in ("config/ci_small.yaml", "config/case_study.yaml"):
        grid = [(scenario, noise, s) for noise in (0.01, 0.05) for s in range(seeds)]
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            rows = list(pool.map(noise_report.run_one, *zip(*grid, strict=True)))
        out += [{"scenario": scenario, **row} for row in noise_report.summary(rows)]
    return out


def shutdown_figures(runs: int, workdir: Path) -> list[dict]:
    """ROS runs of the case study: every node's exit code, per lambda."""
    out = []
    for lam in (1, 300):
        codes, results = [], []
        for i in range(runs):
            run_dir = workdir / f"shutdown_l{lam}_{i}"
            subprocess.run([sys.executable, "-m", "blind_planner.cli", "run", "--scenario", "config/case_study.yaml",
                            "--set", f"risk.lambda={lam}", "--out", str(run_dir), "--no-progress"],
                           cwd=ROOT, capture_output=True, text=True)
            try:
                m = json.loads((run_dir / "metrics.json").read_text())
            except (OSError, ValueError):
                m = {}
            results.append(m.get("result", "no metrics.json"))
            codes.append(m.get("node_exit_codes", {}))
        clean = sum(bool(c) and all(v == 0 for v in c.values()) for c in codes)
        out.append({"lambda": lam, "runs": runs, "all_nodes_exit_0": clean, "results": results,
                    "nonzero": [c for c in codes if not c or any(v != 0 for v in c.values())]})
    return out


def render(groups: list[dict], loss: list[dict] | None, shutdown: list[dict] | None, argv: list[str],
           noise: list[dict] | None = None) -> str:
    command = " ".join(["python -m blind_planner.tools.reliability_report", *argv])
    lines = ["# Reliability", "",
             f"Every fault and bad input we try, how many cases, and the outcome. Produced by `make reliability` "
             f"(`{command}`) on {time.strftime('%Y-%m-%d')}; rerun it to refresh this file.", "",
             "## Faults and bad inputs (test groups)", "",
             "| fault | what is tried | tests | cases | passed | outcome |", "|---|---|---|---|---|---|"]
    for g in groups:
        outcome = "all pass" if not g["failed"] and g["exit_code"] == 0 else f"FAILED: {', '.join(g['failed'])}"
        tests = "<br>".join(f"`{t}`" for t in g["tests"])
        lines.append(f"| {g['fault']} | {g['tried']} | {tests} | {g['cases']} | {g['passed']} | {outcome} |")
    if loss is not None:
        lines += ["", "## Pose loss (ci_small, in-process, gate seeds 0..N-1)", "",
                  "| drop probability | control.max_dropout_steps | succeeded | traversal median [min, max] s | "
                  "failures |", "|---|---|---|---|---|"]
        for r in loss:
            t = "-" if r["traversal_median_s"] is None else (
                f"{r['traversal_median_s']:.2f} [{r['traversal_min_s']:.2f}, {r['traversal_max_s']:.2f}]")
            lines.append(f"| {r['drop_probability']:g} | {r['limit']} | {r['succeeded']}/{r['runs']} | {t} | "
                         f"{', '.join(r['failures']) or '-'} |")
    if noise is not None:
        lines += ["", "## Measurement noise (in-process, gate and simulator seeds 0..N-1)", "",
                  "| scenario | noise std | succeeded | traversal mean ± std [min, max] s | failures |",
                  "|---|---|---|---|---|"]
        for r in noise:
            t = "-" if "traversal_mean_s" not in r else (
                f"{r['traversal_mean_s']:.2f} ± {r['traversal_std_s']:.2f} "
                f"[{r['traversal_min_s']:.2f}, {r['traversal_max_s']:.2f}]")
            fails = "; ".join(f"{k} ({n})" for k, n in r["failures"].items()) or "-"
            lines.append(f"| {r['scenario']} | {r['noise'] * 100:g} cm | {r['succeeded']}/{r['runs']} | {t} | "
                         f"{fails} |")
    if shutdown is not None:
        lines += ["", "## Clean shutdown (case study under ROS)", "",
                  "| lambda | runs | every node exited 0 | results |", "|---|---|---|---|"]
        for r in shutdown:
            lines.append(f"| {r['lambda']} | {r['runs']} | {r['all_nodes_exit_0']} | {', '.join(r['results'])} |")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/RELIABILITY.md")
    ap.add_argument("--seeds", type=int, default=10, help="gate seeds for the loss figures")
    ap.add_argument("--shutdown-runs", type=int, default=5, help="case-study ROS runs per lambda")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--e2e-repeats", type=int, default=20, help="runs in a row of the end-to-end tests")
    ap.add_argument("--quick", action="store_true", help="test groups only")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="blind_planner_reliability_") as tmp:
        work = Path(tmp)
        groups = []
        for g in GROUPS:
            groups.append(run_group(g, work, 1 if args.quick else args.e2e_repeats))
            print(f"{g.fault}: {groups[-1]['passed']}/{groups[-1]['cases']} passed", flush=True)
        loss = None if args.quick else loss_figures(args.seeds, args.jobs)
        noise = None if args.quick else noise_figures(args.seeds, args.jobs)
        shutdown = None if args.quick else shutdown_figures(args.shutdown_runs, work)
    text = render(groups, loss, shutdown, list(argv if argv is not None else sys.argv[1:]), noise)
    Path(args.out).write_text(text)
    (Path(args.out).with_suffix(".json")).write_text(json.dumps({"groups": groups, "loss": loss, "noise": noise,
                                                                 "shutdown": shutdown}, indent=1))
    print(f"wrote {args.out}")
    ok = all(not g["failed"] and g["exit_code"] == 0 for g in groups)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
