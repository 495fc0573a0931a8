"""Imports: a function-level import defers a heavy or optional dependency and says so in a
comment (the layers and cycles are lint-imports' contracts in pyproject.toml)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).parents[1]
PACKAGES = ("derive", "codegen", "sim")
# Being edited by others now (the robust design): their function-level imports get their
# comments there, and leave this list.
PENDING: set[str] = set()


def _deferred_groups(path: Path) -> list[tuple[int, bool]]:
    """(first line, commented) of every run of consecutive imports inside a function."""
    lines = path.read_text().splitlines()
    out = []
    for node in ast.walk(ast.parse("\n".join(lines))):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        for body in _bodies(node):
            group: list[ast.stmt] = []
            for stmt in [*body, None]:
                if isinstance(stmt, ast.Import | ast.ImportFrom):
                    group.append(stmt)
                    continue
                if group:
                    first, last = group[0].lineno, group[-1].end_lineno
                    text = lines[first - 2:last] if first > 1 else lines[:last]
                    out.append((first, any("#" in line for line in text)))
                group = []
    return sorted(set(out))


def _bodies(node: ast.AST) -> list[list[ast.stmt]]:
    """The statement lists directly inside a function (its body and its blocks'), not those
    of functions nested in it (they are walked on their own)."""
    found, todo = [], [node]
    while todo:
        current = todo.pop()
        for field in ("body", "orelse", "finalbody", "handlers"):
            stmts = getattr(current, field, None)
            if not isinstance(stmts, list):
                continue
            found.append([s for s in stmts if isinstance(s, ast.stmt)])
            todo += [s for s in stmts if not isinstance(s, ast.FunctionDef | ast.ClassDef
                                                       | ast.AsyncFunctionDef)]
    return found


def test_every_function_level_import_says_why():
    missing = [f"{path.relative_to(ROOT)}:{line}"
               for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))
               if str(path.relative_to(ROOT)) not in PENDING
               for line, commented in _deferred_groups(path) if not commented]
    assert not missing, ("function-level imports without a comment saying what they defer "
                         "(move them to the top, or say why not): " + ", ".join(missing))
