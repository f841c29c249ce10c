"""YAML that remembers where everything came from.

We compose the YAML into its node tree (which keeps line and column of every key
and value, and does not stop at duplicate keys) and convert it ourselves, so
every later check can point at ``file:line:column``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ruamel.yaml import YAML
from ruamel.yaml.error import MarkedYAMLError, YAMLError
from ruamel.yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode


@dataclass(frozen=True)
class Pos:
    """A 1-based position in the graph file; line 0 means "not from the file"."""

    line: int
    column: int

    @staticmethod
    def of(node: Node) -> Pos:
        return Pos(node.start_mark.line + 1, node.start_mark.column + 1)


NOWHERE = Pos(0, 0)


class YamlSyntaxError(Exception):
    def __init__(self, message: str, pos: Pos):
        super().__init__(message)
        self.pos = pos


_yaml = YAML(typ="safe", pure=True)


#: limits on a graph (docs/reliability.md): a graph is a few kB of plain YAML
MAX_TEXT = 1 << 20  # characters
MAX_NODES = 100_000  # nodes after expanding aliases (an alias bomb expands to billions)
MAX_DEPTH = 64
MAX_ALIASES = 1_000
_CORE = "tag:yaml.org,2002:"
_TAGS = {_CORE + t for t in ("str", "int", "float", "bool", "null", "map", "seq", "merge")}


def compose(text: str) -> Node | None:
    """Parse ``text`` into a node tree; raise :class:`YamlSyntaxError` with a position.

    Bounded: the text, the node count after expanding aliases, the nesting depth and
    the aliases are limited, recursive aliases and tags (``!include``,
    ``!!python/...``) are refused, all before anything is converted."""
    if len(text) > MAX_TEXT:
        raise YamlSyntaxError(
            f"the graph is {len(text):,} characters; the limit is {MAX_TEXT:,}", Pos(1, 1)
        )
    if text.count("[") + text.count("{") > MAX_DEPTH:  # the parser is slow on deep flows
        _check_flow_depth(text)
    try:
        node = _yaml.compose(text)
    except MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        pos = Pos(mark.line + 1, mark.column + 1) if mark else NOWHERE
        parts = [p for p in (exc.context, exc.problem) if p]
        raise YamlSyntaxError("YAML syntax error: " + ", ".join(parts), pos) from exc
    except YAMLError as exc:  # e.g. ReaderError: a control character
        raise YamlSyntaxError(f"YAML error: {_one_line(exc)}", _reader_pos(text, exc)) from None
    except RecursionError:
        raise YamlSyntaxError(f"the YAML nests deeper than {MAX_DEPTH} levels", NOWHERE) from None
    if node is not None:
        check_tree(node)
    return node


def _check_flow_depth(text: str) -> None:
    """Refuse flow collections (``[[[...`` / ``{{{...``) nested deeper than
    :data:`MAX_DEPTH` before the parser spends seconds on them (quotes and comments
    are skipped; a wrong guess only means the parser decides)."""
    depth = 0
    line, col = 1, 0
    quote = ""
    comment = False
    prev = " "
    for ch in text:
        col += 1
        if ch == "\n":  # (a quoted scalar may span lines: the quote stays open)
            line, col, comment = line + 1, 0, False
        elif comment:
            pass
        elif quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"" and prev in " \t[{,:":
            quote = ch
        elif ch == "#" and prev in " \t":
            comment = True
        elif ch in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                raise YamlSyntaxError(
                    f"the YAML nests deeper than {MAX_DEPTH} levels", Pos(line, col)
                )
        elif ch in "]}":
            depth = max(depth - 1, 0)
        prev = ch


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _reader_pos(text: str, exc: BaseException) -> Pos:
    at = getattr(exc, "position", None)
    if not isinstance(at, int):
        return NOWHERE
    line = text.count("\n", 0, at) + 1
    return Pos(line, at - (text.rfind("\n", 0, at) + 1) + 1)


def check_tree(root: Node) -> None:
    """Refuse what a graph never needs and what would make converting it explode:
    tags, recursive aliases, too many aliases, nodes (aliases expanded) or levels."""
    seen: set[int] = set()
    aliases = 0
    count = 0
    # iterative depth-first walk; ``path``: the ids of the containers above the node
    path: list[int] = []
    todo: list[tuple[Node, int] | None] = [(root, 1)]
    while todo:
        item = todo.pop()
        if item is None:
            path.pop()
            continue
        node, depth = item
        count += 1
        if count > MAX_NODES:
            raise YamlSyntaxError(
                f"the YAML expands to more than {MAX_NODES:,} values (an alias bomb?)",
                Pos.of(node),
            )
        if depth > MAX_DEPTH:
            raise YamlSyntaxError(f"the YAML nests deeper than {MAX_DEPTH} levels", Pos.of(node))
        if node.tag not in _TAGS:
            raise YamlSyntaxError(
                f"YAML tag {node.tag.removeprefix(_CORE)!r} is not allowed in a graph "
                "(plain YAML only: no !include, no python tags)",
                Pos.of(node),
            )
        key = id(node)
        if key in path:
            raise YamlSyntaxError("a recursive YAML alias (it contains itself)", Pos.of(node))
        if key in seen and isinstance(node, MappingNode | SequenceNode):
            aliases += 1
            if aliases > MAX_ALIASES:
                raise YamlSyntaxError(
                    f"more than {MAX_ALIASES:,} uses of YAML aliases", Pos.of(node)
                )
        seen.add(key)
        if isinstance(node, MappingNode | SequenceNode):
            path.append(key)
            todo.append(None)
            if isinstance(node, MappingNode):
                kids = [c for kv in node.value for c in kv]
            else:
                kids = list(node.value)
            todo.extend((c, depth + 1) for c in reversed(kids))


def to_python(node: Node) -> Any:
    """Plain Python value of a node (YAML 1.2 core schema: 'yes' stays a string)."""
    return _yaml.constructor.construct_object(node, deep=True)


def mapping_items(node: MappingNode) -> list[tuple[ScalarNode, Node]]:
    return list(node.value)


def positions(node: Node, prefix: tuple = ()) -> dict[tuple, tuple[Pos, Pos]]:
    """(key position, value position) of every path below ``node``."""
    out: dict[tuple, tuple[Pos, Pos]] = {}
    if isinstance(node, MappingNode):
        for key, value in node.value:
            path = (*prefix, to_python(key) if isinstance(key, ScalarNode) else key.id)
            out[path] = (Pos.of(key), Pos.of(value))
            out.update(positions(value, path))
    elif isinstance(node, SequenceNode):
        for i, item in enumerate(node.value):
            out[(*prefix, i)] = (Pos.of(item), Pos.of(item))
            out.update(positions(item, (*prefix, i)))
    return out


def parse_scalar(text: str) -> Any:
    """A command-line value (``--set k=v``) read as a YAML value."""
    node = compose(text)
    return None if node is None else to_python(node)
