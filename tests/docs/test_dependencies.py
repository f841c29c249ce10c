"""Every third-party module imupipe imports is declared in pyproject.toml.

The test environment has many more packages than ``pip install -e .`` gives a user
(the test, docs and bench extras pull in click, matplotlib, ...), so a module that is
imported but not declared works in the tests and fails on a user's fresh machine: typer
0.29 stopped depending on click, which the CLI imports, and `imupipe run` then failed
with ``No module named 'click'``. Modules imported at the top of a module must come
from the core dependencies; modules imported inside functions may come from an extra.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def _declared() -> tuple[set[str], set[str]]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core = {_name(r) for r in project["dependencies"]}
    extras = {_name(r) for reqs in project["optional-dependencies"].values() for r in reqs}
    return core, extras


def _imports() -> dict[str, set[str]]:
    """Top-level third-party module -> 'top' if any module imports it at module level
    (outside functions and ``try`` blocks), else 'lazy'."""
    found: dict[str, set[str]] = {}
    for path in sorted((REPO / "imupipe").rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        guarded = {
            id(n)
            for t in ast.walk(tree)
            if isinstance(t, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Try, ast.If))
            for n in ast.walk(t)
        }
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top == "imupipe" or top in sys.stdlib_module_names or top == "__future__":
                    continue
                found.setdefault(top, set()).add("lazy" if id(node) in guarded else "top")
    return found


def test_every_imported_module_is_declared():
    core, extras = _declared()
    dists = packages_distributions()
    missing, not_core = [], []
    for module, where in sorted(_imports().items()):
        names = {d.lower().replace("_", "-") for d in dists.get(module, [module])}
        if not names & (core | extras):
            missing.append(f"{module} (from {', '.join(sorted(names))})")
        elif "top" in where and not names & core:
            not_core.append(module)
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
    assert not not_core, f"imported at module level but only in an extra: {not_core}"


def test_the_check_sees_the_cli_import_of_click():
    assert "top" in _imports()["click"]
    assert "click" in _declared()[0]
