"""Scenario expressions are data: the whitelisting ast walker refuses code, huge powers and non-finite values."""

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sympy
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blind_planner.errors import ConfigError
from blind_planner.models.expressions import MAX_DEPTH, parse_expression
from blind_planner.scenario.config import Scenario

ROOT = Path(__file__).resolve().parents[1]

CODE_PAYLOADS = [
    "__import__('os').system('true')",
    "x1.subs(x1, 1)",
    "(x1).func.__globals__",
    "sin.__call__(x1)",
    "pi.evalf(100000000)",
    "lambda: 1",
    "[x1 for x1 in range(3)]",
    "'x1'",
    "x1[0]",
    "x1 if x1 else x2",
    "x1 < 1",
    "x1 and x2",
    "sin(x=x1)",
    "sin(*[x1])",
    "sin(x1, x2)",
    "exec('1')",
    "eval('x1')",
    "Symbol('x1')",
    "S('x1')",
    "sympify('x1')",
    "(yield)",
    "x1 @ x2",
    "x1 // 2",
    "x1 % 2",
    "True",
    "1j",
    "None",
    "x1; x2",
    "x1 := 1",
]


@pytest.mark.parametrize("payload", CODE_PAYLOADS)
def test_code_is_refused_with_the_key(payload):
    with pytest.raises(ConfigError, match=r"dynamics\.f\[0\].*unparsable"):
        parse_expression(payload, 2, "dynamics.f[0]")


def test_a_payload_never_runs_during_validate(tmp_path):
    """The attack from the reliability probe: a method call reaching a string evaluator. The marker
    file must not appear, and validate must exit 2 naming the key."""
    marker = tmp_path / "pwned"
    raw = yaml.safe_load((ROOT / "config" / "ci_small.yaml").read_text())
    raw["dynamics"] = {"f": [f"x1.subs(x1, S(\"__import__('os').system('touch {marker}')\"))", "0"],
                       "g": [["1", "0"], ["0", "1"]]}
    path = tmp_path / "evil.yaml"
    path.write_text(yaml.safe_dump(raw))
    r = subprocess.run([sys.executable, "-m", "blind_planner.cli", "validate", "--scenario", str(path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "dynamics.f[0]" in r.stderr
    assert not marker.exists()


@pytest.mark.parametrize("text, reason", [
    ("9**9**9**9", "exponent"),
    ("x1**x2", "exponent must be a number"),
    ("x1**1000", "exponent"),
    ("2**(3**4)", "exponent"),
    ("1e999 * x1", "beyond"),
    ("123456789012 * x1", "beyond"),
    ("x1/0", "not finite"),
    ("log(0)", "not finite"),
    ("1/(x1 - x1)", "not finite"),
    ("sqrt(-1)", "not real"),
    ("sin(" * 250 + "x1" + ")" * 250, "not an expression"),  # Python's parser: too many nested parentheses
    ("+".join(["x1"] * 300), "nested deeper"),
    ("-" * 1990 + "x1", "nested deeper|not an expression"),
    ("(" * 100000 + "x1" + ")" * 100000, "longer than"),
    ("+".join(["x1*x2"] * 90), "more than"),
])
def test_resource_bounds_refuse_quickly(text, reason):
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=reason):
        parse_expression(text, 2, "dynamics.g[1][0]")
    assert time.monotonic() - t0 < 5.0  # generous: the point is "does not hang", not a speed target


def test_nesting_just_within_the_bound_is_accepted():
    depth = (MAX_DEPTH - 2) // 2
    expr = parse_expression("sin(" * depth + "x1" + ")" * depth, 2, "k")
    assert expr.free_symbols == {sympy.Symbol("x1", real=True)}


def test_allowed_expressions_build_the_same_tree_as_plain_sympy():
    x1, x2 = sympy.symbols("x1 x2", real=True)
    assert parse_expression("-0.5*sin(0.1*x1 - 0.2*x2) - 4.5", 2, "k") == \
        sympy.Float(-0.5) * sympy.sin(sympy.Float(0.1) * x1 - sympy.Float(0.2) * x2) - sympy.Float(4.5)
    assert parse_expression("x1**2 - 3*x2/2 + pi", 2, "k") == x1 ** 2 - sympy.Integer(3) * x2 / 2 + sympy.pi
    assert parse_expression("abs(x1) + Abs(x2) + x1**-0.5", 2, "k") == sympy.Abs(x1) + sympy.Abs(x2) + x1 ** -0.5
    assert parse_expression(2.5, 2, "k") == sympy.Float(2.5)


def test_unknown_symbol_names_the_allowed_ones():
    with pytest.raises(ConfigError, match=r"unknown symbols \['x3'\].*x1\.\.x2"):
        parse_expression("x3", 2, "dynamics.f[1]")


@pytest.mark.parametrize("f0, where", [("sqrt(x1 - 100)", "dynamics.f[0]"), ("1/(x2 - 0.5)", "dynamics.f[0]"),
                                       ("1/x1", "dynamics.f[0]")])
def test_dynamics_that_are_not_finite_on_the_workspace_are_refused(f0, where):
    raw = yaml.safe_load((ROOT / "config" / "ci_small.yaml").read_text())
    raw["dynamics"] = {"f": [f0, "0"], "g": [["1", "0"], ["0", "1"]]}
    with pytest.raises(ConfigError, match=re.escape(where) + ".*not finite"):
        Scenario.from_dict(raw)


_TOKENS = st.sampled_from(["x1", "x2", "x3", "pi", "1", "0", "2.5", "1e999", "sin", "log", "sqrt", "exp", "(", ")",
                           "+", "-", "*", "/", "**", ",", ".", "__class__", "'", "[", "]", "lambda", ":", "=", " "])


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_TOKENS, max_size=25).map("".join))
def test_fuzzed_expressions_only_ever_raise_config_error(text):
    try:
        expr = parse_expression(text, 2, "dynamics.f[0]")
    except ConfigError:
        return
    assert isinstance(expr, sympy.Expr)
    assert not expr.has(sympy.zoo, sympy.nan, sympy.oo, sympy.I)


def test_no_string_ever_reaches_sympys_parsers(monkeypatch):
    """The old parser handed the text to sympy's parse_expr (whose eval reached code through methods
    such as subs); the walker builds the tree itself, so those entry points are never called."""
    import importlib

    core_sympify = importlib.import_module("sympy.core.sympify")
    sympy_parser = importlib.import_module("sympy.parsing.sympy_parser")

    def forbidden(*args, **kwargs):
        if any(isinstance(a, str) for a in args):
            raise AssertionError(f"a string reached sympy's parser: {args!r}")
        return original(*args, **kwargs)

    original = core_sympify.sympify
    monkeypatch.setattr(sympy_parser, "parse_expr", forbidden)
    monkeypatch.setattr(core_sympify, "sympify", forbidden)
    monkeypatch.setattr(sympy, "sympify", forbidden)
    monkeypatch.setattr(sympy, "S", forbidden)
    expr = parse_expression("-0.5*sin(0.1*x1 - 0.2*x2) - 4.5 + sqrt(abs(x2)) / 3 + x1**2", 2, "dynamics.f[0]")
    assert expr.free_symbols == {sympy.Symbol("x1", real=True), sympy.Symbol("x2", real=True)}
