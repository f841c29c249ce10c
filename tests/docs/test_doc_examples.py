"""Every example in README.md and docs/*.md runs, exactly as a reader would type it.

* ```sh / ```bash / ```shell / ```console blocks: each `imupipe ...` command runs in a
  temporary folder holding a fresh copy of ``examples/`` (the commands are written to be
  typed at the repository root): in this process, through the same Typer app the
  console script runs (a new interpreter per command cost most of the suite's time), or
  in bash when the line uses shell syntax (a redirection, a pipe, an unquoted glob). The blocks of one page run in order,
  in the same folder, so a page can make a file and then use it. In ```console blocks
  only `$ ` lines are commands. A line's `&&`-joined parts that are not `imupipe`
  commands (`pip install`, `pytest`, `cd`) are not run: the test environment already
  has what they install.
* ```yaml blocks that start with `imupipe: 1` are graphs: each is checked with
  `imupipe validate`, saved inside the copy of ``examples/`` (so `data/...` paths
  resolve as in the bundled graphs), or at the path a `<!-- save-as: PATH -->` marker
  right before the block names (later commands on the page can then run it).
* A block right after `<!-- no-test -->` (or `<!-- no-test: reason -->`) is not run; use
  it sparingly, for fragments and for commands that change the machine. Commands that
  need a board (a serial device such as /dev/ttyUSB0 or COM3, or `imupipe record` /
  `imupipe emulate`, which wait for a port) are skipped without a marker.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import site
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SHELL_LANGS = {"sh", "bash", "shell", "console", "shell-session"}
COMMAND_TIMEOUT_S = 60
#: commands that need a board or a port (skipped)
HARDWARE = re.compile(r"(/dev/tty|/dev/cu\.|\bCOM\d+\b|rfc2217://|socket://)")
NEEDS_PORT_COMMANDS = {"record", "emulate"}
MARKER = re.compile(r"^<!--\s*(no-test|save-as)\s*(?::\s*(.*?))?\s*-->$")


@dataclass
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    lang: str
    text: str
    marker: tuple[str, str] | None  # ("no-test", reason) or ("save-as", path)

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(REPO)}:{self.line}"


def fenced_blocks(page: Path) -> list[Block]:
    """The fenced code blocks of a Markdown page, with the marker comment before each."""
    blocks: list[Block] = []
    lines = page.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)(`{3,}|~{3,})\s*([\w+-]*)", lines[i])
        if not m:
            i += 1
            continue
        indent, fence, lang = m.group(1), m.group(2), m.group(3).lower()
        start = i
        body: list[str] = []
        i += 1
        while i < len(lines) and not re.match(
            rf"^\s*{re.escape(fence[0])}{{{len(fence)},}}\s*$", lines[i]
        ):
            body.append(lines[i][len(indent) :] if lines[i].startswith(indent) else lines[i])
            i += 1
        i += 1
        prev = next((lines[j].strip() for j in range(start - 1, -1, -1) if lines[j].strip()), "")
        mm = MARKER.match(prev)
        marker = (mm.group(1), mm.group(2) or "") if mm else None
        blocks.append(Block(page, start + 1, lang, "\n".join(body), marker))
    return blocks


def is_graph(block: Block) -> bool:
    if block.lang not in ("yaml", "yml"):
        return False
    for line in block.text.splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            return s.replace(" ", "") == "imupipe:1" or s.startswith("imupipe: 1 ")
    return False


def strip_comment(line: str) -> str:
    """``line`` without a trailing shell comment (a # outside quotes, after a blank)."""
    quote = None
    for i, c in enumerate(line):
        if quote:
            if c == quote:
                quote = None
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def shell_commands(block: Block) -> list[str]:
    """The command lines of a shell block (continuations joined, comments removed)."""
    raw = block.text.splitlines()
    if block.lang in ("console", "shell-session"):
        raw = [ln[2:] for ln in raw if ln.startswith("$ ")]
    commands, pending = [], ""
    for line in raw:
        line = strip_comment(line)
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line = (pending + line).strip()
        pending = ""
        if line:
            commands.append(line)
    return commands


def imupipe_parts(command: str) -> list[str]:
    """The `&&`-joined parts of a command line that are imupipe commands."""
    parts = [p.strip() for p in re.split(r"\s&&\s", command)]
    out = []
    for p in parts:
        try:
            words = shlex.split(p)
        except ValueError:
            words = p.split()
        if words and words[0] == "imupipe":
            out.append(p)
    return out


def needs_hardware(command: str) -> bool:
    words = shlex.split(command.split("|")[0].split(">")[0])
    return bool(HARDWARE.search(command)) or (len(words) > 1 and words[1] in NEEDS_PORT_COMMANDS)


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict[str, str]:
    home = tmp_path_factory.mktemp("home")
    e = dict(os.environ)
    # a HOME of its own (nothing touches the real one), but the same user site-packages
    e.update(HOME=str(home), PYTHONUSERBASE=site.getuserbase(), MPLBACKEND="Agg")
    return e


def workspace(tmp_path: Path) -> Path:
    """A folder with a fresh copy of examples/ (as in a new clone: no outputs)."""
    shutil.copytree(
        REPO / "examples",
        tmp_path / "examples",
        ignore=shutil.ignore_patterns("plugin-template", "out", "__pycache__", "*.egg-info"),
    )
    return tmp_path


def needs_shell(command: str) -> bool:
    """True if ``command`` uses shell syntax (outside quotes) that only bash can run."""
    quote = None
    for c in command:
        if quote:
            if c == quote:
                quote = None
        elif c in "'\"":
            quote = c
        elif c in "|&;<>()$`*?[]{}~\\":
            return True
    return False


def run_imupipe(command: str, cwd: Path, env: dict[str, str]):
    """Run one `imupipe ...` command line in ``cwd``: in-process unless it needs bash."""
    if not needs_shell(command):
        from tests.conftest import run_cli_in_process

        words = shlex.split(command)
        assert words[0] == "imupipe", command
        with pytest.MonkeyPatch.context() as mp:
            for key in ("HOME", "PYTHONUSERBASE", "MPLBACKEND"):
                mp.setenv(key, env[key])
            return run_cli_in_process(*words[1:], cwd=cwd)
    # `imupipe` is this interpreter's imupipe, whatever PATH holds.
    script = f'imupipe() {{ {shlex.quote(sys.executable)} -m imupipe "$@"; }}\n{command}\n'
    return subprocess.run(
        ["bash", "-c", script],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=COMMAND_TIMEOUT_S,
    )


def check_page(page: Path, ws: Path, env: dict[str, str]) -> tuple[list[str], int]:
    """Run a page's examples in workspace ``ws``: (failures, number of examples run)."""
    failures: list[str] = []
    ran = 0
    for block in fenced_blocks(page):
        if block.marker and block.marker[0] == "no-test":
            continue
        if is_graph(block):
            if block.marker and block.marker[0] == "save-as":
                path = ws / block.marker[1]
            else:
                path = ws / "examples" / f"_doc_graph_{block.line}.yaml"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(block.text + "\n", encoding="utf-8")
            r = run_imupipe(f"imupipe validate {shlex.quote(str(path))}", ws, env)
            ran += 1
            if r.returncode != 0:
                failures.append(f"{block.where}: graph fails imupipe validate:\n{r.stderr}")
            continue
        if block.lang not in SHELL_LANGS:
            continue
        for command in shell_commands(block):
            for part in imupipe_parts(command):
                if needs_hardware(part):
                    continue
                r = run_imupipe(part, ws, env)
                ran += 1
                if r.returncode != 0:
                    failures.append(
                        f"{block.where}: `{part}` exited {r.returncode}:\n"
                        f"{r.stderr.strip() or r.stdout.strip()}"
                    )
    return failures, ran


@pytest.fixture(scope="module")
def page_results(tmp_path_factory, env) -> dict[Path, tuple[list[str], int]]:
    """Every page checked once, one after the other (the commands run in this process,
    each in its page's folder), each page's blocks in order."""

    def one(page: Path) -> tuple[list[str], int]:
        ws = workspace(tmp_path_factory.mktemp(page.stem))
        try:
            return check_page(page, ws, env)
        except Exception as exc:  # e.g. a timeout: report it as this page's failure
            return [f"{page.relative_to(REPO)}: {exc}"], 1

    return {page: one(page) for page in PAGES}


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(REPO)) for p in PAGES])
def test_page_examples_run(page: Path, page_results):
    failures, _ = page_results[page]
    if failures:
        pytest.fail(
            "documentation examples fail (fix the page, or mark the block with "
            "<!-- no-test: reason --> if it cannot run):\n\n" + "\n\n".join(failures),
            pytrace=False,
        )
    # A page with nothing runnable (only prose, or only board commands) passes vacuously;
    # the pages users start from must have examples, checked below.


def test_the_entry_pages_have_runnable_examples(page_results):
    for name in ("README.md", "docs/first-run.md", "docs/formats.md"):
        page = REPO / name
        assert page in page_results, name
        assert page_results[page][1] > 0, f"{name}: no example ran"


# ------------------------------------------------------------- the parser itself


def test_parser_finds_commands_graphs_and_markers(tmp_path):
    page = tmp_path / "p.md"
    page.write_text(
        "text\n\n```sh\npip install -e . && imupipe run a.yaml   # comment\n"
        "imupipe validate \\\n  b.yaml --schema\nimupipe record /dev/ttyUSB0 x.csv\n```\n\n"
        "```console\n$ imupipe plugins\nNAME KIND\n```\n\n"
        "<!-- no-test: a fragment -->\n```yaml\nimupipe: 1\n```\n\n"
        "<!-- save-as: examples/g.yaml -->\n```yaml\n# a graph\nimupipe: 1\nsources: {}\n```\n"
        "```yaml\nscale: {}\n```\n",
        encoding="utf-8",
    )
    blocks = fenced_blocks(page)
    assert [b.lang for b in blocks] == ["sh", "console", "yaml", "yaml", "yaml"]
    sh, console, frag, saved, fragment2 = blocks
    assert sh.line == 3
    cmds = [p for c in shell_commands(sh) for p in imupipe_parts(c)]
    assert cmds == [
        "imupipe run a.yaml",
        "imupipe validate    b.yaml --schema",
        "imupipe record /dev/ttyUSB0 x.csv",
    ]
    assert [needs_hardware(c) for c in cmds] == [False, False, True]
    assert shell_commands(console) == ["imupipe plugins"]
    assert frag.marker == ("no-test", "a fragment") and is_graph(frag)
    assert saved.marker == ("save-as", "examples/g.yaml") and is_graph(saved)
    assert not is_graph(fragment2)


def test_shell_syntax_sends_a_command_to_bash():
    assert not needs_shell("imupipe run g.yaml --each 'data/*.csv' --set a.b=-8.1")
    assert needs_shell("imupipe --show-completion > imupipe-completion.sh")
    assert needs_shell("imupipe run data/*.yaml") and needs_shell("imupipe info $LOG")
