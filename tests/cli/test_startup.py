"""Start-up: ``--version`` and ``--help`` import nothing heavy; the command table the
top-level help lists says what each command's own docstring says."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from imupipe.cli.app import COMMANDS, app, load_command

HEAVY = ("numpy", "numba", "mcap", "rosbags", "pydantic", "typer", "scipy")
#: what no listing or help command may import (numba alone costs 0.6-0.7 s and scipy)
NEVER = {"numba", "mcap", "rosbags", "scipy"}


def _modules_after(argv: list[str]) -> set[str]:
    """The heavy modules imported by running ``imupipe ARGV`` in a fresh interpreter."""
    code = (
        "import sys\n"
        f"sys.argv = ['imupipe', *{argv!r}]\n"
        "from imupipe.cli.entry import main\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        f"print('loaded:' + ','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    loaded = out.strip().splitlines()[-1].removeprefix("loaded:")
    return set(filter(None, loaded.split(",")))


def test_version_imports_nothing_heavy_not_even_typer():
    assert _modules_after(["--version"]) == set()


def test_top_level_help_imports_no_command_module():
    assert _modules_after(["--help"]) <= {"typer"}


@pytest.mark.parametrize(
    "argv",
    [["plugins"], ["plugins", "--all"], ["plugins", "show", "csv"], ["run", "--help"]],
)
def test_listing_commands_import_no_numba_mcap_or_rosbags(argv):
    """Plugins are listed from the built-in table and entry points; ``plugins show csv``
    imports the csv module only."""
    assert not _modules_after(argv) & NEVER


def test_a_short_run_starts_neither_numba_nor_the_unused_formats(tmp_path):
    """examples/thesis.yaml (3,000 samples) stays on the Python kernels (the numba rule
    of imupipe._jit) and imports only the plugins the graph names."""
    from pathlib import Path

    graph = Path(__file__).resolve().parents[2] / "examples" / "thesis.yaml"
    loaded = _modules_after(["run", "-q", str(graph)])
    assert not loaded & NEVER


@pytest.mark.parametrize("name", list(COMMANDS))
def test_the_listed_summary_is_the_commands_own(name):
    cmd = load_command(name)
    summary = COMMANDS[name][2]
    assert (cmd.help or "").strip().splitlines()[0] == summary


def test_no_plugins_flag_hides_third_party_plugins(monkeypatch):
    # setenv first, so that monkeypatch restores the variable --no-plugins sets
    monkeypatch.setenv("IMUPIPE_DISABLE_PLUGINS", "")
    from imupipe.registry import load_registry

    load_registry.cache_clear()
    try:
        with_plugins = CliRunner().invoke(app, ["plugins"])
        load_registry.cache_clear()
        without = CliRunner().invoke(app, ["--no-plugins", "plugins"])
    finally:
        load_registry.cache_clear()
    import os

    assert os.environ["IMUPIPE_DISABLE_PLUGINS"] == "*"  # set by --no-plugins, undone after
    assert with_plugins.exit_code == 0 and "imupipe-hello" in with_plugins.output
    assert without.exit_code == 0 and "imupipe-hello" not in without.output
    assert "no third-party plugins installed" in without.output
