"""Safe parsing of the scalar expressions in a scenario's ``dynamics`` (docs/ARCHITECTURE.md §5.1).

A scenario file is data shared between labs, never a program. The text of an expression is parsed
by Python's :mod:`ast` (which only builds a tree and runs nothing), every node of the tree is checked
against a whitelist, and the sympy expression is built from the tree by this module: no string ever
reaches ``sympify``, ``S``, ``parse_expr`` or ``eval``. Allowed:

* numbers (int or float literals, ``|value| <= MAX_CONSTANT``), the state symbols ``x1..xn``, ``pi``;
* ``+ - * / **`` and unary ``+``/``-``;
* calls with one positional argument of the functions in :data:`FUNCTIONS`.

Resource bounds, so that no expression can hang validation or exhaust memory: at most
:data:`MAX_TEXT_LENGTH` characters, :data:`MAX_NODES` tree nodes and :data:`MAX_DEPTH` nesting levels,
and an exponent must be a number with ``|p| <= MAX_EXPONENT`` (``9**9**9**9`` is refused before
anything is computed). A result that is not finite (``x1/0``, ``log(0)``: sympy's ``zoo``, ``nan``,
``oo``) is refused too.
"""

from __future__ import annotations

import ast

import sympy

from blind_planner.errors import ConfigError

#: Functions allowed in expressions: name -> sympy function.
FUNCTIONS = {
    "sin": sympy.sin, "cos": sympy.cos, "tan": sympy.tan, "exp": sympy.exp, "log": sympy.log,
    "sqrt": sympy.sqrt, "tanh": sympy.tanh, "atan": sympy.atan, "Abs": sympy.Abs, "abs": sympy.Abs,
}
#: Named constants allowed in expressions.
CONSTANTS = {"pi": sympy.pi}

#: Longest expression text accepted (characters); the case study's longest is 31.
MAX_TEXT_LENGTH = 2000
#: Most tree nodes in one expression.
MAX_NODES = 400
#: Deepest nesting of the syntax tree (a chain ``a + b + c`` nests one level per operator); keeps
#: the recursive build far from Python's recursion limit.
MAX_DEPTH = 200
#: Largest |exponent| of ``**`` (the exponent must be a number): keeps exact powers small.
MAX_EXPONENT = 16
#: Largest |number| written in an expression (SI units; dynamics are m/s and 1/s scale).
MAX_CONSTANT = 1e9

_BINARY = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}


def _refuse(key_path: str, text: str, why: str) -> ConfigError:
    shown = text if len(text) <= 80 else text[:77] + "..."
    return ConfigError(key_path, f"unparsable expression {shown!r}: {why}")


def _depth(node: ast.AST, limit: int) -> int:
    """Nesting depth of ``node`` (iterative, stops counting past ``limit``)."""
    deepest, stack = 0, [(node, 1)]
    while stack:
        current, d = stack.pop()
        deepest = max(deepest, d)
        if deepest > limit:
            return deepest
        stack.extend((child, d + 1) for child in ast.iter_child_nodes(current))
    return deepest


def _number(value: object, key_path: str, text: str) -> sympy.Expr:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _refuse(key_path, text, f"only int and float literals are allowed, got {type(value).__name__}")
    if not abs(value) <= MAX_CONSTANT:  # also refuses nan
        raise _refuse(key_path, text, f"number {value!r} is beyond +-{MAX_CONSTANT:g}")
    return sympy.Integer(value) if isinstance(value, int) else sympy.Float(value)


def _constant_value(node: ast.AST) -> float | None:
    """The value of a number literal, optionally signed (``2``, ``-0.5``), else None."""
    sign = 1.0
    while isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        sign = -sign if isinstance(node.op, ast.USub) else sign
        node = node.operand
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        return sign * float(node.value)
    return None


class _Builder:
    """Builds the sympy expression from a checked tree, node by node."""

    def __init__(self, symbols: dict[str, sympy.Symbol], key_path: str, text: str) -> None:
        self.names = {**CONSTANTS, **symbols}
        self.key_path, self.text = key_path, text

    def build(self, node: ast.AST) -> sympy.Expr:
        if isinstance(node, ast.Expression):
            return self.build(node.body)
        if isinstance(node, ast.Constant):
            return _number(node.value, self.key_path, self.text)
        if isinstance(node, ast.Name):
            if node.id not in self.names:
                symbols = [k for k in self.names if k not in CONSTANTS]
                raise _refuse(self.key_path, self.text, f"unknown symbols [{node.id!r}]; allowed are "
                                                        f"{symbols[0]}..{symbols[-1]}, {', '.join(CONSTANTS)} and the "
                                                        f"functions {sorted(FUNCTIONS)}")
            return self.names[node.id]
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            operand = self.build(node.operand)
            return -operand if isinstance(node.op, ast.USub) else operand
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return self._binary(node)
        if isinstance(node, ast.Call):
            return self._call(node)
        raise _refuse(self.key_path, self.text, f"{type(node).__name__} is not allowed (numbers, x1..xn, pi, "
                                                f"+ - * / **, and calls of {sorted(FUNCTIONS)} only)")

    def _binary(self, node: ast.BinOp) -> sympy.Expr:
        if isinstance(node.op, ast.Pow):
            p = _constant_value(node.right)
            if p is None:
                raise _refuse(self.key_path, self.text, "an exponent must be a number")
            if abs(p) > MAX_EXPONENT:
                raise _refuse(self.key_path, self.text, f"exponent {p:g} is beyond +-{MAX_EXPONENT}")
        left, right = self.build(node.left), self.build(node.right)
        if isinstance(node.op, ast.Add):
            return left + right
        if isinstance(node.op, ast.Sub):
            return left - right
        if isinstance(node.op, ast.Mult):
            return left * right
        if isinstance(node.op, ast.Div):
            return left / right
        return left ** right

    def _call(self, node: ast.Call) -> sympy.Expr:
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            what = node.func.id if isinstance(node.func, ast.Name) else type(node.func).__name__
            raise _refuse(self.key_path, self.text, f"call of {what!r} is not allowed; functions: {sorted(FUNCTIONS)}")
        if node.keywords or len(node.args) != 1 or isinstance(node.args[0], ast.Starred):
            raise _refuse(self.key_path, self.text, f"{node.func.id}() takes exactly one positional argument")
        return FUNCTIONS[node.func.id](self.build(node.args[0]))


def parse_expression(text: object, n: int, key_path: str) -> sympy.Expr:
    """Parse one expression in ``x1..xn`` under the whitelist; raise ConfigError naming ``key_path``."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return _number(text, key_path, repr(text))
    if not isinstance(text, str):
        raise ConfigError(key_path, f"expected an expression string, got {type(text).__name__}")
    if len(text) > MAX_TEXT_LENGTH:
        raise _refuse(key_path, text, f"longer than {MAX_TEXT_LENGTH} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError) as exc:
        raise _refuse(key_path, text, f"not an expression ({type(exc).__name__})") from None
    if _depth(tree, MAX_DEPTH) > MAX_DEPTH:
        raise _refuse(key_path, text, f"nested deeper than {MAX_DEPTH} levels")
    if sum(1 for _ in ast.walk(tree)) > MAX_NODES:
        raise _refuse(key_path, text, f"more than {MAX_NODES} terms")
    symbols = {f"x{i + 1}": sympy.Symbol(f"x{i + 1}", real=True) for i in range(n)}
    try:
        expr = _Builder(symbols, key_path, text).build(tree)
    except ConfigError:
        raise
    except Exception as exc:  # sympy arithmetic on checked, bounded operands; anything else is refused
        raise _refuse(key_path, text, f"{type(exc).__name__}: {exc}") from None
    if expr.has(sympy.zoo, sympy.nan, sympy.oo, -sympy.oo):
        raise _refuse(key_path, text, "not finite (division by zero, log(0) or similar)")
    if expr.has(sympy.I):
        raise _refuse(key_path, text, "not real (e.g. the square root of a negative number)")
    return expr
