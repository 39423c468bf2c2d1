"""The package's code stays readable: no function or method longer than 120 lines.

Generated code (``symslide/model/generated``) is exempt: it is written by the derivations and
read by nobody. The count is of source lines from ``def`` to the last line of the body,
docstring included.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "symslide"
GENERATED = PACKAGE / "model" / "generated"
LIMIT = 120


def long_functions(root: Path = PACKAGE, limit: int = LIMIT) -> list[str]:
    """Return ``file:line name (N lines)`` for each function over `limit` lines below `root`."""
    found = []
    for path in sorted(root.rglob("*.py")):
        if GENERATED in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > limit:
                    found.append(f"{path.relative_to(root.parent)}:{node.lineno} {node.name} ({length} lines)")
    return found


def test_no_function_over_the_limit():
    too_long = long_functions()
    assert not too_long, f"functions over {LIMIT} lines (split them into named steps): {too_long}"


@pytest.mark.parametrize("body_lines, flagged", [(LIMIT - 1, False), (LIMIT, True)])
def test_the_count_itself(tmp_path, body_lines, flagged):
    (tmp_path / "m.py").write_text("def f():\n" + "    x = 1\n" * body_lines)
    assert bool(long_functions(tmp_path)) is flagged
