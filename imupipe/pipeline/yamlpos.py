"""YAML that remembers where everything came from.

We compose the YAML into its node tree (which keeps line and column of every key
and value, and does not stop at duplicate keys) and convert it ourselves, so
every later check can point at ``file:line:column``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ruamel.yaml import YAML
from ruamel.yaml.error import MarkedYAMLError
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


def compose(text: str) -> Node | None:
    """Parse ``text`` into a node tree; raise :class:`YamlSyntaxError` with a position."""
    try:
        return _yaml.compose(text)
    except MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        pos = Pos(mark.line + 1, mark.column + 1) if mark else NOWHERE
        parts = [p for p in (exc.context, exc.problem) if p]
        raise YamlSyntaxError("YAML syntax error: " + ", ".join(parts), pos) from exc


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
