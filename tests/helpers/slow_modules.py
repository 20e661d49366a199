"""Which test modules are marked slow as a whole (read from their source, without importing
them): tests/conftest.py skips those under ``-m "not slow"``."""

from __future__ import annotations

import ast
from pathlib import Path


def _is_slow_mark(node: ast.expr) -> bool:
    """``pytest.mark.slow`` written as such."""
    return (
        isinstance(node, ast.Attribute)
        and node.attr == "slow"
        and isinstance(node.value, ast.Attribute)
        and node.value.attr == "mark"
        and isinstance(node.value.value, ast.Name)
        and node.value.value.id == "pytest"
    )


def module_is_slow(source: str | bytes, filename: str = "<test module>") -> bool:
    """Whether the module's own top-level ``pytestmark`` (one mark, or a list or tuple of
    marks) includes ``pytest.mark.slow``, so that every test in it is slow."""
    for stmt in ast.parse(source, filename=filename).body:
        if not (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1):
            continue
        target = stmt.targets[0]
        if not (isinstance(target, ast.Name) and target.id == "pytestmark"):
            continue
        marks = stmt.value.elts if isinstance(stmt.value, ast.List | ast.Tuple) else [stmt.value]
        return any(_is_slow_mark(m) for m in marks)
    return False


def path_is_slow_module(path: Path) -> bool:
    """``module_is_slow`` for a ``test_*.py`` file; False for any other path."""
    if path.suffix != ".py" or not path.name.startswith("test_") or not path.is_file():
        return False
    return module_is_slow(path.read_bytes(), str(path))
