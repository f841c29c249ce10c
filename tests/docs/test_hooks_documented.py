"""The hooks are documented, and the generated reference pages are up to date.

docs/hooks.md, docs/reference/graph.md and docs/reference/cli.md are generated from the
code by docs/gen_reference.py and committed; this test regenerates them in memory.
"""

from __future__ import annotations

import importlib.util
import inspect
import re
from pathlib import Path

import pytest

from imupipe import hookspecs

REPO = Path(__file__).resolve().parents[2]


def load_generator():
    spec = importlib.util.spec_from_file_location("gen_reference", REPO / "docs/gen_reference.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


gen = load_generator()


def test_every_hook_has_a_docstring():
    specs = gen.hookspecs()
    assert {f.__name__ for f in specs} >= {"imupipe_register_plugins", "imupipe_register_presets"}
    undocumented = [f.__name__ for f in specs if not inspect.getdoc(f)]
    assert not undocumented, f"hooks without a docstring in imupipe/hookspecs.py: {undocumented}"


def test_the_generator_sees_every_hookspec():
    marker = f"{hookspecs.PROJECT}_spec"
    declared = {n for n, f in vars(hookspecs).items() if callable(f) and hasattr(f, marker)}
    assert declared == {f.__name__ for f in gen.hookspecs()}


def test_every_hook_is_in_docs_hooks_md():
    text = (REPO / "docs/hooks.md").read_text(encoding="utf-8")
    missing = [f.__name__ for f in gen.hookspecs() if f"## {f.__name__}" not in text]
    assert not missing, (
        f"hooks missing from docs/hooks.md: {missing} (run python docs/gen_reference.py)"
    )


@pytest.mark.parametrize("name", ["hooks.md", "reference/graph.md", "reference/cli.md"])
def test_generated_page_is_up_to_date(name):
    path = REPO / "docs" / name
    expected = gen.outputs()[path]
    assert path.exists(), f"docs/{name} is missing: run python docs/gen_reference.py"
    if name == "reference/cli.md":
        recorded = re.search(r"help formatted by typer (\S+) -->", path.read_text())
        if recorded and recorded.group(1) != gen.typer_series():
            # Another Typer lays the same help out differently (metavars, wrapping), so
            # byte equality cannot hold here: check what the page says instead.
            assert_cli_page_covers_the_app(path.read_text(encoding="utf-8"))
            return
    assert path.read_text(encoding="utf-8") == expected, (
        f"docs/{name} is stale: run python docs/gen_reference.py and commit the result"
    )


def squash(text: str) -> str:
    return " ".join(text.split())


def assert_cli_page_covers_the_app(page: str) -> None:
    """Every command, its description, and every parameter's flags and help text of the
    installed app appear in ``page`` (whatever Typer's layout of them)."""
    flat = squash(page)
    missing = []
    for path, _, cmd in gen.commands():
        wanted = [f"## {path}", *(squash(par) for par in (cmd.help or "").split("\n\n"))]
        for param in cmd.params:
            if getattr(param, "hidden", False):
                continue
            if param.param_type_name == "option":  # an argument shows as its metavar
                wanted += [*param.opts, *param.secondary_opts]
            if getattr(param, "help", None):
                wanted.append(squash(param.help))
        missing += [f"{path}: {w!r}" for w in wanted if w not in flat and w not in page]
    assert not missing, (
        "docs/reference/cli.md does not say (run python docs/gen_reference.py):\n"
        + "\n".join(missing)
    )


def test_cli_reference_has_every_command_option_and_help_text():
    assert_cli_page_covers_the_app((REPO / "docs/reference/cli.md").read_text(encoding="utf-8"))


def test_the_content_check_can_fail():
    page = (REPO / "docs/reference/cli.md").read_text(encoding="utf-8")
    with pytest.raises(AssertionError, match="--batch-size"):
        assert_cli_page_covers_the_app(page.replace("--batch-size", "--batch"))


def test_graph_reference_lists_every_builtin_plugin_and_parameter():
    from imupipe.registry import load_registry

    text = (REPO / "docs/reference/graph.md").read_text(encoding="utf-8")
    for p in load_registry(entry_points=False).all():
        assert f"### {p.name} ({p.kind})" in text
        for name in p.cls.Params.model_fields:
            assert f"- `{name}` (" in text


def test_cli_reference_covers_every_command():
    text = (REPO / "docs/reference/cli.md").read_text(encoding="utf-8")
    for path, _ in gen.command_helps():
        assert f"## {path}\n" in text


def test_rst_is_turned_into_markdown():
    assert gen.rst_to_md("call ``register(cls)`` on :class:`~imupipe.api.Stage`") == (
        "call `register(cls)` on `Stage`"
    )
    assert gen.rst_to_md("written to <path>.part, *.bag") == r"written to &lt;path>.part, \*.bag"
    assert gen.type_text(int | list[float] | None) == "int | list[float] | None"


def test_nav_pruning_drops_missing_pages_only():
    nav = [{"Home": "index.md"}, {"Guides": [{"A": "a.md"}, {"Gone": "gone.md"}]}, {"X": "x.md"}]
    pruned = gen.prune_nav(nav, lambda p: p in {"index.md", "a.md"})
    assert pruned == [{"Home": "index.md"}, {"Guides": [{"A": "a.md"}]}]
