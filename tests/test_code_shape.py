"""The package's shape: no function over 80 lines (the project's rule: small, pure functions),
and the training loop short enough to read in one sitting."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "graspformer_jax"
MAX_LINES = 80
MAX_LOOP_LINES = 450  # training/loop.py: one run's set-up, steps and finish, nothing else


def function_lengths() -> list[tuple[int, str]]:
    """(lines, "path:line name") of every function and method in graspformer_jax/, counted from
    the ``def`` (decorators excluded) to its last line, docstring included."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                out.append((lines, f"{path.relative_to(PACKAGE.parent)}:{node.lineno} "
                                   f"{node.name}"))
    return sorted(out, reverse=True)


def test_no_function_is_longer_than_80_lines():
    lengths = function_lengths()
    assert len(lengths) > 100  # the walk found the package's functions
    too_long = [f"{where} ({n} lines)" for n, where in lengths if n >= MAX_LINES]
    assert not too_long, "functions of 80 lines or more: " + ", ".join(too_long)


def test_training_loop_stays_one_run_in_at_most_450_lines():
    lines = (PACKAGE / "training" / "loop.py").read_text().splitlines()
    assert len(lines) <= MAX_LOOP_LINES, f"graspformer_jax/training/loop.py has {len(lines)} lines"
