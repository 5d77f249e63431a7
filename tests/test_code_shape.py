"""The shape of the package's code: no function (or method) of ``raumvo_jax/`` over 80 lines.

A function's length is counted as Python's ``ast`` sees it: from its ``def`` line to the last line
of its body (``end_lineno - lineno + 1``), docstring, comments and blank lines inside included,
decorators not. A nested function counts towards the one it is in, and is checked on its own too.
"""

from __future__ import annotations

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "raumvo_jax"
MAX_LINES = 80


def _long_functions(root: pathlib.Path, limit: int) -> list[str]:
    """``path:line name (N lines)`` of every function under ``root`` longer than ``limit`` lines."""
    out = []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    out.append(f"{path.relative_to(root.parent).as_posix()}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_no_function_over_80_lines():
    long = _long_functions(PACKAGE, MAX_LINES)
    assert not long, "functions over 80 lines (split them into named steps):\n" + "\n".join(long)


def test_the_count_sees_a_long_function(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    body = "".join(f"x{i} = {i}\n" for i in range(MAX_LINES - 1))  # with its def line: 80 lines
    indented = "".join("    " + line for line in body.splitlines(keepends=True))
    method = "".join("        " + line for line in body.splitlines(keepends=True))
    (pkg / "a.py").write_text(f"def ok():\n{indented}\n\nclass C:\n    def too_long(self):\n{method}        return 1\n")
    assert _long_functions(pkg, MAX_LINES) == ["pkg/a.py:84 too_long (81 lines)"]
