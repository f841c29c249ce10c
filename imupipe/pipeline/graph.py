"""The declarative graph: parsing a YAML file into a :class:`GraphSpec`.

Parsing collects every structural problem (unknown keys, bad ids, duplicates,
malformed nodes) as a :class:`~imupipe.errors.Diagnostic` instead of stopping at
the first, so ``imupipe validate`` can report them all at once. Plugin-level
checks (unknown plugins, parameters, inputs, cycles, schemas) live in
:mod:`imupipe.pipeline.build`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ruamel.yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from imupipe.errors import Diagnostic, GraphError
from imupipe.pipeline.plugin import Kind
from imupipe.pipeline.yamlpos import (
    NOWHERE,
    Pos,
    YamlSyntaxError,
    compose,
    parse_scalar,
    positions,
    to_python,
)
from imupipe.text import suggestion

FORMAT_VERSION = 1
SECTIONS: dict[str, Kind] = {"sources": "source", "stages": "stage", "sinks": "sink"}
TOP_LEVEL_KEYS = ("imupipe", "sources", "stages", "sinks", "description", "plugins")
RESERVED_NODE_KEYS = ("plugin", "inputs")
NODE_ID = re.compile(r"^[A-Za-z0-9_-]+$")


@dataclass
class NodeSpec:
    """One node as written in the graph file, with the position of every part."""

    id: str
    kind: Kind
    pos: Pos
    plugin: str | None = None
    plugin_pos: Pos = NOWHERE
    inputs: list[tuple[str, Pos]] = field(default_factory=list)
    inputs_pos: Pos = NOWHERE
    params: dict[str, Any] = field(default_factory=dict)
    #: parameter path -> (key position, value position)
    param_pos: dict[tuple, tuple[Pos, Pos]] = field(default_factory=dict)
    #: top-level parameter names set with --set (their paths resolve against the cwd)
    overridden: set[str] = field(default_factory=set)

    @property
    def input_ids(self) -> list[str]:
        return [i for i, _ in self.inputs]

    def where(self, path: tuple = (), *, key: bool = False) -> Pos:
        """Best position for a parameter path (falls back to its parents, then the node)."""
        while path:
            if path in self.param_pos:
                k, v = self.param_pos[path]
                return k if key else v
            path = path[:-1]
        return self.pos


@dataclass
class GraphSpec:
    file: str
    base_dir: Path
    nodes: dict[str, NodeSpec] = field(default_factory=dict)
    description: str = ""
    #: graph-local plugin files (``plugins:``), resolved against the graph's folder
    plugin_files: list[tuple[Path, Pos]] = field(default_factory=list)

    def of_kind(self, kind: Kind) -> list[NodeSpec]:
        return [n for n in self.nodes.values() if n.kind == kind]

    def diag(self, pos: Pos, message: str) -> Diagnostic:
        return Diagnostic(self.file, pos.line, pos.column, message)


def load_graph(path: str | Path, overrides: list[str] | None = None) -> GraphSpec:
    """Parse a graph file; raise :class:`GraphError` listing every structural problem."""
    path = Path(path)
    text = read_graph_text(path)
    spec, problems = parse_graph(text, str(path), path.resolve().parent)
    problems += apply_overrides(spec, overrides or [])
    if problems:
        raise GraphError(sorted(problems, key=lambda d: (d.line, d.column)))
    return spec


_BOMS = (
    (b"\x00\x00\xfe\xff", "UTF-32"),
    (b"\xff\xfe\x00\x00", "UTF-32"),
    (b"\xfe\xff", "UTF-16"),
    (b"\xff\xfe", "UTF-16"),
)


def read_graph_text(path: Path) -> str:
    """The graph file as text: UTF-8 (a BOM is allowed), at most ``MAX_TEXT`` bytes;
    anything else is a one-line, positioned :class:`GraphError`."""
    from imupipe.pipeline.yamlpos import MAX_TEXT

    def fail(message: str, line: int = 0, column: int = 0):
        return GraphError([Diagnostic(str(path), line, column, message)])

    try:
        if path.is_dir():
            raise fail("cannot read graph: it is a folder")
        with path.open("rb") as fh:
            data = fh.read(MAX_TEXT + 1)
    except OSError as exc:
        raise fail(f"cannot read graph: {exc.strerror or exc}") from None
    if len(data) > MAX_TEXT:
        raise fail(f"the graph file is larger than {MAX_TEXT:,} bytes; a graph is a few kB")
    for bom, name in _BOMS:
        if data.startswith(bom):
            raise fail(f"the graph file is {name}; save it as UTF-8")
    if b"\x00" in data[:4096]:
        raise fail("the graph file is binary, or UTF-16 without a BOM; save it as UTF-8")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise fail(
            f"not UTF-8 text (byte {data[exc.start]:#04x}); save the graph as UTF-8",
            line,
            column,
        ) from None


def parse_graph(text: str, file: str, base_dir: Path) -> tuple[GraphSpec, list[Diagnostic]]:
    spec = GraphSpec(file=file, base_dir=base_dir)
    problems: list[Diagnostic] = []
    try:
        root = compose(text)
    except YamlSyntaxError as exc:
        return spec, [spec.diag(exc.pos, str(exc))]
    if root is None:
        return spec, [spec.diag(Pos(1, 1), "the graph file is empty")]
    if not isinstance(root, MappingNode):
        return spec, [spec.diag(Pos.of(root), "a graph must be a mapping with 'imupipe: 1'")]

    seen_top: set[str] = set()
    first_id_pos: dict[str, Pos] = {}
    for key_node, value in root.value:
        key = to_python(key_node)
        kpos = Pos.of(key_node)
        if key in seen_top:
            problems.append(spec.diag(kpos, f"duplicate top-level key '{key}'"))
            continue
        seen_top.add(key)
        if key == "imupipe":
            version = to_python(value)
            if version != FORMAT_VERSION:
                problems.append(
                    spec.diag(
                        Pos.of(value),
                        f"unsupported graph format version {version!r}; this imupipe reads "
                        f"'imupipe: {FORMAT_VERSION}'",
                    )
                )
        elif key == "description":
            spec.description = str(to_python(value))
        elif key in SECTIONS:
            problems += _parse_section(spec, SECTIONS[key], value, first_id_pos)
        elif key == "plugins":
            problems += _parse_plugin_files(spec, value)
        else:
            problems.append(
                spec.diag(
                    kpos,
                    f"unknown top-level key '{key}'"
                    + (
                        suggestion(str(key), list(TOP_LEVEL_KEYS))
                        or f" (allowed: {', '.join(TOP_LEVEL_KEYS)})"
                    ),
                )
            )
    if "imupipe" not in seen_top:
        problems.append(
            spec.diag(Pos(1, 1), f"missing 'imupipe: {FORMAT_VERSION}' (the graph format version)")
        )
    if "sources" not in seen_top:
        problems.append(spec.diag(Pos(1, 1), "the graph has no 'sources' section"))
    if "sinks" not in seen_top:
        problems.append(spec.diag(Pos(1, 1), "the graph has no 'sinks' section"))
    return spec, problems


def _parse_plugin_files(spec: GraphSpec, node: Node) -> list[Diagnostic]:
    """``plugins: [my_stages.py, ...]``: Python files beside the graph whose hooks are
    registered for this graph only (for one-off plugins without packaging)."""
    items = node.value if isinstance(node, SequenceNode) else None
    if items is None:
        return [spec.diag(Pos.of(node), "'plugins' must be a list of .py files")]
    problems: list[Diagnostic] = []
    for item in items:
        value = to_python(item) if isinstance(item, ScalarNode) else None
        if not isinstance(value, str) or not value.endswith(".py"):
            problems.append(spec.diag(Pos.of(item), "a 'plugins' entry must be a .py file"))
            continue
        path = (spec.base_dir / value).resolve()
        if not path.is_file():
            problems.append(spec.diag(Pos.of(item), f"plugin file not found: {path}"))
            continue
        spec.plugin_files.append((path, Pos.of(item)))
    return problems


def _parse_section(
    spec: GraphSpec, kind: Kind, node: Node, first_id_pos: dict[str, Pos]
) -> list[Diagnostic]:
    problems: list[Diagnostic] = []
    if isinstance(node, ScalarNode) and to_python(node) is None:
        return problems
    if not isinstance(node, MappingNode):
        return [spec.diag(Pos.of(node), f"'{kind}s' must be a mapping of node ids to nodes")]
    for key_node, value in node.value:
        node_id = str(to_python(key_node))
        kpos = Pos.of(key_node)
        if not NODE_ID.match(node_id):
            problems.append(
                spec.diag(kpos, f"invalid node id '{node_id}' (use letters, digits, _ and -)")
            )
        if node_id in first_id_pos:
            first = first_id_pos[node_id]
            problems.append(
                spec.diag(
                    kpos, f"duplicate node id '{node_id}' (first defined at line {first.line})"
                )
            )
            continue
        first_id_pos[node_id] = kpos
        n = NodeSpec(id=node_id, kind=kind, pos=kpos)
        spec.nodes[node_id] = n
        if not isinstance(value, MappingNode):
            problems.append(
                spec.diag(
                    Pos.of(value), f"{kind} '{node_id}' must be a mapping with a 'plugin' key"
                )
            )
            continue
        seen: set[str] = set()
        for pk, pv in value.value:
            pname = to_python(pk)
            if pname in seen:
                problems.append(
                    spec.diag(Pos.of(pk), f"{kind} '{node_id}': duplicate key '{pname}'")
                )
                continue
            seen.add(pname)
            if pname == "plugin":
                n.plugin_pos = Pos.of(pv)
                plugin = to_python(pv)
                if not isinstance(plugin, str) or not plugin:
                    problems.append(
                        spec.diag(Pos.of(pv), f"{kind} '{node_id}': 'plugin' must be a name")
                    )
                else:
                    n.plugin = plugin
            elif pname == "inputs":
                n.inputs_pos = Pos.of(pv)
                problems += _parse_inputs(spec, n, pv)
            else:
                n.params[str(pname)] = to_python(pv)
                n.param_pos[(str(pname),)] = (Pos.of(pk), Pos.of(pv))
                n.param_pos.update(positions(pv, (str(pname),)))
        if n.plugin is None and "plugin" not in seen:
            problems.append(spec.diag(kpos, f"{kind} '{node_id}' has no 'plugin' key"))
    return problems


def _parse_inputs(spec: GraphSpec, n: NodeSpec, node: Node) -> list[Diagnostic]:
    if isinstance(node, ScalarNode):
        value = to_python(node)
        if isinstance(value, str):
            n.inputs.append((value, Pos.of(node)))
            return []
        return [spec.diag(Pos.of(node), f"{n.kind} '{n.id}': 'inputs' must be a list of node ids")]
    if not isinstance(node, SequenceNode):
        return [spec.diag(Pos.of(node), f"{n.kind} '{n.id}': 'inputs' must be a list of node ids")]
    problems = []
    for item in node.value:
        value = to_python(item)
        if isinstance(value, str):
            n.inputs.append((value, Pos.of(item)))
        else:
            problems.append(
                spec.diag(Pos.of(item), f"{n.kind} '{n.id}': input {value!r} is not a node id")
            )
    return problems


def apply_overrides(spec: GraphSpec, overrides: list[str]) -> list[Diagnostic]:
    """Apply ``--set SECTION.NODE.PARAM[.SUB...]=VALUE`` overrides."""
    problems = []
    for item in overrides:
        where = Diagnostic(f"--set {item}", 0, 0, "")
        key, sep, raw = item.partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) < 3 or parts[0] not in SECTIONS:
            problems.append(
                Diagnostic(
                    where.file,
                    0,
                    0,
                    "expected SECTION.NODE.PARAM=VALUE, e.g. stages.declination.degrees=-8.1",
                )
            )
            continue
        section, node_id, *path = parts
        n = spec.nodes.get(node_id)
        if n is None or n.kind != SECTIONS[section]:
            ids = [x.id for x in spec.of_kind(SECTIONS[section])]
            problems.append(
                Diagnostic(
                    where.file,
                    0,
                    0,
                    f"there is no node '{node_id}' in {section}{suggestion(node_id, ids)}",
                )
            )
            continue
        try:
            value = parse_scalar(raw)
        except YamlSyntaxError as exc:
            problems.append(Diagnostic(where.file, 0, 0, f"cannot parse the value: {exc}"))
            continue
        if path == ["plugin"] or path == ["inputs"]:
            if path == ["plugin"]:
                n.plugin = str(value)
            else:
                ids = value if isinstance(value, list) else [value]
                n.inputs = [(str(v), NOWHERE) for v in ids]
            continue
        target = n.params
        for p in path[:-1]:
            target = target.setdefault(p, {})
            if not isinstance(target, dict):
                problems.append(Diagnostic(where.file, 0, 0, f"'{p}' is not a mapping"))
                break
        else:
            target[path[-1]] = value
            n.overridden.add(path[0])
            for k in [k for k in n.param_pos if k[: len(path)] == tuple(path)]:
                del n.param_pos[k]
    return problems
