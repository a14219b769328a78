"""The repository stands on its own: no reference to documents or paths outside it.

Code, tests and docs cite docs/ARCHITECTURE.md sections (``docs/ARCHITECTURE.md §x.y``) or the paper's
equation labels (eq. bigOptimization, ...), never a design document or a file that lives outside the
repository; and the requirements files only name files that exist.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve()

#: Folders and top-level files whose text is checked.
SCOPES = ("blind_planner/", "msg_adapters/", "test/", "docs/", "config/")
TOP_FILES = ("README.md", "CHANGELOG.md")
REQUIREMENTS_GLOB = "requirements*.txt"

#: What a self-contained repository must not mention (the patterns are split so that this file's own
#: source would not match them; it is excluded anyway).
FORBIDDEN = {
    "a design-document section": re.compile(r"DESIGN" + r"(\.md)?\s*§"),
    "the design document": re.compile(r"DESIGN" + r"\.md"),
    "a path into ../shared": re.compile(r"(\.\./)+" + r"shared\b|/work/" + r"shared\b|\bshared/(DESIGN|reference)"),
    "the paper's source by path": re.compile(r"reference/" + r"paper\.tex"),
}


def _candidate_paths() -> list[Path]:
    """Files git knows about (tracked, or new and not ignored); every file on disk without git."""
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True, timeout=60).stdout
        names = [line for line in out.splitlines() if line]
    except (OSError, subprocess.SubprocessError):
        names = [p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*")
                 if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"]
    return [ROOT / n for n in sorted(set(names))]


def _checked_files() -> list[Path]:
    files = []
    for p in _candidate_paths():
        rel = p.relative_to(ROOT).as_posix()
        in_scope = (rel.startswith(SCOPES) or rel in TOP_FILES
                    or ("/" not in rel and p.match(REQUIREMENTS_GLOB)))
        if in_scope and p.is_file() and p.resolve() != THIS:
            files.append(p)
    return files


def _text(path: Path) -> str | None:
    data = path.read_bytes()
    if b"\0" in data:
        return None                    # binary (e.g. docs/reachability_map.png)
    return data.decode("utf-8", errors="replace")


def test_scope_is_not_empty():
    rels = {p.relative_to(ROOT).as_posix() for p in _checked_files()}
    for expected in ("docs/ARCHITECTURE.md", "README.md", "CHANGELOG.md", "requirements.txt",
                     "blind_planner/__init__.py", "msg_adapters/__init__.py"):
        assert expected in rels, expected
    assert THIS.relative_to(ROOT).as_posix() not in rels


def test_no_reference_leaves_the_repository():
    problems = []
    for path in _checked_files():
        text = _text(path)
        if text is None:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            for what, pattern in FORBIDDEN.items():
                if pattern.search(line):
                    problems.append(f"{path.relative_to(ROOT)}:{lineno}: cites {what}: {line.strip()}")
    assert not problems, "cite docs/ARCHITECTURE.md sections or paper equation labels instead:\n" + "\n".join(problems)


def test_requirements_name_only_existing_files():
    problems = []
    for req in sorted(ROOT.glob(REQUIREMENTS_GLOB)):
        text = req.read_text()
        if "constraints.txt" in text and not (ROOT / "constraints.txt").exists():
            problems.append(f"{req.name} mentions constraints.txt, which does not exist")
        for lineno, line in enumerate(text.splitlines(), 1):
            m = re.match(r"\s*(-r|-c|--requirement|--constraint)\s*=?\s*(\S+)", line)
            if m and not (req.parent / m.group(2)).exists():
                problems.append(f"{req.name}:{lineno}: {m.group(1)} {m.group(2)} does not exist")
    assert not problems, "\n".join(problems)
