"""The package reads like SB3: a short ``stabilize()`` and constructor, and no function past 80 lines."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_speq"


def body_lengths() -> dict[str, int]:
    """Lines of each function's body, without its docstring, by ``file:name``."""
    lengths = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                body = node.body
                if isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant):
                    body = body[1:]
                if body:
                    lengths[f"{path.relative_to(PACKAGE)}:{node.name}"] = body[-1].end_lineno - body[0].lineno + 1  # type: ignore[operator]
    return lengths


def test_function_bodies_stay_short() -> None:
    lengths = body_lengths()
    assert lengths["speq/speq.py:stabilize"] <= 40
    assert lengths["speq/speq.py:__init__"] <= 60
    assert {name: n for name, n in lengths.items() if n > 80} == {}
