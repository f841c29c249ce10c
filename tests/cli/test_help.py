"""Every command's --help shows an example, and shell completion is available.

The commands are taken from the Typer app itself, so commands added later are covered.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from imupipe.cli.app import command_tree

#: (path, click command, context), as the other tests here take them
COMMANDS = [(path, cmd, ctx) for path, ctx, cmd in command_tree()]


def plain_help(cmd, ctx) -> str:
    cmd.rich_markup_mode = None  # the text click would print, without terminal styling
    return cmd.get_help(ctx)


def test_the_known_commands_are_found():
    paths = {p for p, _, _ in COMMANDS}
    assert {"imupipe", "imupipe run", "imupipe validate", "imupipe plot"} <= paths
    assert {"imupipe plugins", "imupipe plugins show"} <= paths


@pytest.mark.parametrize("path", [p for p, _, _ in COMMANDS])
def test_help_has_an_example(path):
    _, cmd, ctx = next(c for c in COMMANDS if c[0] == path)
    text = plain_help(cmd, ctx)
    assert "Example:" in text, f"`{path} --help` has no 'Example:' line:\n{text}"


@pytest.mark.parametrize("path", [p for p, _, _ in COMMANDS])
def test_help_survives_rich_markup(path):
    """Typer renders help as rich markup, which silently eats a `[word]` (`[default: x]`,
    `imupipe[plot]`): every help text must read the same in the terminal and the docs."""
    markup = pytest.importorskip("rich.markup")
    _, cmd, _ = next(c for c in COMMANDS if c[0] == path)
    texts = [cmd.help or ""] + [getattr(p, "help", None) or "" for p in cmd.params]
    for text in texts:
        try:
            shown = markup.render(text).plain
        except markup.MarkupError as exc:
            shown = f"<markup error: {exc}>"
        assert shown == text, f"`{path} --help` shows {shown!r} for {text!r}: use ( ) not [ ]"


def imupipe_script() -> str:
    """The installed console script (completion scripts are named after the program)."""
    script = Path(sys.executable).parent / "imupipe"
    assert script.exists(), "install the project (pip install -e .): no imupipe script"
    return str(script)


def test_help_offers_shell_completion():
    r = subprocess.run([imupipe_script(), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    assert "--install-completion" in r.stdout and "--show-completion" in r.stdout


@pytest.mark.parametrize(
    ("shell", "expected"),
    [("bash", "complete -o default -F _imupipe_completion imupipe"), ("zsh", "#compdef imupipe")],
)
def test_show_completion_prints_a_script(shell, expected):
    # typer's switch to take the shell from the argument instead of detecting it
    env = {**os.environ, "_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION": "1"}
    r = subprocess.run(
        [imupipe_script(), "--show-completion", shell],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert expected in r.stdout and "_IMUPIPE_COMPLETE" in r.stdout


def test_completion_completes_commands():
    env = {
        **os.environ,
        "_IMUPIPE_COMPLETE": "complete_bash",
        "COMP_WORDS": "imupipe pl",
        "COMP_CWORD": "1",
    }
    r = subprocess.run([imupipe_script()], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0
    assert {"plot", "plugins"} <= set(r.stdout.split())
