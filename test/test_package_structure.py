"""The package map of docs/ARCHITECTURE.md §0 holds: rclpy only in nodes/ and run/, a one-way import
order between subpackages, msg_adapters independent, and validate / --in-process without rclpy."""

import ast
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "blind_planner"
ROS_ONLY = ("rclpy", "rosidl_runtime_py")


def _imports(path: Path) -> set[str]:
    """Every module name ``path`` imports (absolute names; relative ones resolved)."""
    tree = ast.parse(path.read_text())
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    package = parts[:-1] if parts[-1] != "__init__" else parts[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            out.add(module)
            out.update(f"{module}.{a.name}" for a in node.names)
    return out


def _unit(path: Path) -> str:
    """The subpackage (or top-level module) of blind_planner that ``path`` belongs to."""
    rel = path.relative_to(PACKAGE).with_suffix("").parts
    return rel[0]


def test_rclpy_is_imported_only_in_nodes_and_run():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        if _unit(path) in ("nodes", "run"):
            continue
        if any(name.split(".")[0] in ROS_ONLY for name in _imports(path)):
            offenders.append(str(path.relative_to(ROOT)))
    assert not offenders, offenders


def test_the_subpackages_import_each_other_one_way():
    edges: dict[str, set[str]] = defaultdict(set)
    for path in PACKAGE.rglob("*.py"):
        src = _unit(path)
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] == "blind_planner" and len(parts) > 1 and parts[1] != src:
                dst = parts[1]
                if (PACKAGE / dst).is_dir() or (PACKAGE / f"{dst}.py").exists():
                    edges[src].add(dst)

    def reachable(start: str) -> set[str]:
        seen, stack = set(), [start]
        while stack:
            for nxt in edges[stack.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append(nxt)
        return seen

    cycles = sorted(unit for unit in list(edges) if unit in reachable(unit))
    assert not cycles, {u: sorted(edges[u]) for u in cycles}
    # the algorithm layers never reach the runtime layers
    for low in ("geometry", "models", "reach", "blind", "planning", "scenario", "abstraction", "cores"):
        assert not reachable(low) & {"nodes", "run", "cli", "tools", "views"}, (low, sorted(reachable(low)))


def test_msg_adapters_imports_nothing_of_blind_planner():
    bad = [str(p.relative_to(ROOT)) for p in (ROOT / "msg_adapters").rglob("*.py")
           if any(name.split(".")[0] == "blind_planner" for name in _imports(p))]
    assert not bad, bad


def _without_rclpy(code: str) -> subprocess.CompletedProcess:
    check = ("bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosidl_runtime_py')); "
             "print('ROS modules:', bad); sys.exit(3 if bad else code)")
    return subprocess.run([sys.executable, "-c", f"import sys\n{code}\n{check}"], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def test_validate_runs_without_rclpy():
    proc = _without_rclpy("import blind_planner.cli as cli\n"
                          "code = cli.main(['validate', '--scenario', 'config/case_study.yaml'])")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "ROS modules: []" in proc.stdout


def test_an_in_process_run_runs_without_rclpy(tmp_path):
    out = tmp_path / "run"
    proc = _without_rclpy("import blind_planner.cli as cli\n"
                          f"code = cli.main(['run', '--scenario', 'config/ci_small.yaml', '--in-process', "
                          f"'--no-progress', '--set', 'sim.max_sim_time=0.5', '--out', {str(out)!r}])")
    # a 0.5 s run ends as a timeout (exit 1); what matters is that it ran without ROS
    assert proc.returncode in (0, 1), proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "ROS modules: []" in proc.stdout and (out / "metrics.json").exists()
