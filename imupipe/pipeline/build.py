"""From a parsed graph to runnable nodes, with every check done up front.

``build_graph`` resolves plugins, validates parameters against each plugin's
schema (with presets filled in), checks inputs, cycles and dead ends,
instantiates the plugins and negotiates the stream schema along every edge.
All problems are collected and raised together as one :class:`GraphError`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from imupipe.errors import Diagnostic, GraphError, ImupipeError, SchemaMismatch
from imupipe.errors import ParamError as ParamError  # re-exported: plugins import it here
from imupipe.pipeline.graph import GraphSpec, NodeSpec, suggestion
from imupipe.pipeline.outputcheck import check_outputs
from imupipe.pipeline.plugin import NodeContext, Plugin, Sink, Source, Stage
from imupipe.pipeline.schema import Schema
from imupipe.registry import Registry, load_registry


@dataclass
class BuiltGraph:
    spec: GraphSpec
    nodes: dict[str, Plugin]
    schemas: dict[str, Schema]
    order: list[str]
    children: dict[str, list[str]] = field(default_factory=dict)

    def sources(self) -> dict[str, Source]:
        return {i: n for i, n in self.nodes.items() if isinstance(n, Source)}

    def sinks(self) -> dict[str, Sink]:
        return {i: n for i, n in self.nodes.items() if isinstance(n, Sink)}

    def close_all(self) -> None:
        for node in self.nodes.values():
            node.close()


def build_graph(spec: GraphSpec, registry: Registry | None = None) -> BuiltGraph:
    registry = _with_local_plugins(spec, registry or load_registry())
    problems: list[Diagnostic] = []
    params: dict[str, Any] = {}
    classes: dict[str, type[Plugin]] = {}

    for n in spec.nodes.values():
        cls = _resolve_plugin(spec, registry, n, problems)
        if cls is None:
            continue
        classes[n.id] = cls
        validated = _validate_params(spec, registry, n, cls, problems)
        if validated is not None:
            params[n.id] = validated

    edges_ok = _check_inputs(spec, classes, problems)
    cyclic = _check_cycles(spec, problems)
    _check_reaches_sink(spec, problems)

    nodes: dict[str, Plugin] = {}
    for node_id, cls in classes.items():
        if node_id not in params:
            continue
        n = spec.nodes[node_id]
        ctx = NodeContext(
            node_id=node_id,
            graph_file=Path(spec.file),
            base_dir=spec.base_dir,
            inputs=tuple(n.input_ids),
            graph_description=spec.description,
        )
        try:
            nodes[node_id] = cls(params[node_id], ctx)
        except (ImupipeError, ValueError, OSError) as exc:
            problems.append(_node_diag(spec, n, exc))
        except Exception as exc:  # a plugin bug: say where, not a traceback
            problems.append(_plugin_bug(spec, n, "__init__()", exc))

    order = _topological_order(spec, cyclic)
    schemas = _negotiate(spec, nodes, order, edges_ok, problems)
    _check_overwrites(spec, nodes, problems)
    check_outputs(spec, nodes, problems)  # graph file, other sinks, folders, devices

    if problems:
        for node in nodes.values():
            node.close()
        raise GraphError(_dedupe(sorted(problems, key=lambda d: (d.line, d.column))))
    children: dict[str, list[str]] = {i: [] for i in spec.nodes}
    for n in spec.nodes.values():
        for up in n.input_ids:
            children[up].append(n.id)
    return BuiltGraph(spec, nodes, schemas, order, children)


def _with_local_plugins(spec: GraphSpec, registry: Registry) -> Registry:
    """``registry`` plus the graph's ``plugins:`` files; a file that fails to import or
    clashes with an installed plugin is a positioned graph error."""
    for path, pos in spec.plugin_files:
        try:
            registry = registry.with_file_plugin(path)
        except ImupipeError as exc:
            raise GraphError([spec.diag(pos, str(exc))]) from None
    return registry


def _dedupe(items: list[Diagnostic]) -> list[Diagnostic]:
    seen, out = set(), []
    for d in items:
        if d not in seen:
            seen.add(d)
            out.append(d)
    return out


def _label(n: NodeSpec) -> str:
    return f"{n.kind} '{n.id}'"


def _resolve_plugin(
    spec: GraphSpec, registry: Registry, n: NodeSpec, problems: list[Diagnostic]
) -> type[Plugin] | None:
    if n.plugin is None:
        return None
    info = registry.get(n.kind, n.plugin)
    if info is not None:
        return info.cls
    elsewhere = [p.kind for p in registry.find(n.plugin)]
    if elsewhere:
        hint = f" ('{n.plugin}' is a {' and a '.join(elsewhere)} plugin, not a {n.kind})"
    else:
        hint = suggestion(n.plugin, registry.names(n.kind))
        if not hint:
            hint = f" (known {n.kind}s: {', '.join(registry.names(n.kind))})"
    problems.append(
        spec.diag(n.plugin_pos, f"{_label(n)}: unknown {n.kind} plugin '{n.plugin}'{hint}")
    )
    return None


def _validate_params(
    spec: GraphSpec, registry: Registry, n: NodeSpec, cls: type[Plugin], problems: list[Diagnostic]
) -> Any | None:
    raw = dict(n.params)
    fields = cls.Params.model_fields
    preset_name = raw.get("preset")
    preset_view = None
    if preset_name is not None and "preset" in fields:
        if _is_preset_path(str(preset_name)):  # preset: ./my_board.yaml (its own positions)
            section, preset_view, diags = _preset_file_section(spec, registry, n, cls)
            problems += diags
        else:
            section = registry.preset(str(preset_name), cls.name)
        if section is None:
            if _is_preset_path(str(preset_name)):
                return None  # reported by _preset_file_section
            hint = suggestion(str(preset_name), sorted(registry.presets))
            problems.append(
                spec.diag(
                    n.where(("preset",)), f"{_label(n)}: unknown preset '{preset_name}'{hint}"
                )
            )
            return None
        raw = {**section, **raw}
    context = {"base_dir": spec.base_dir, "cwd_keys": n.overridden}
    try:
        return cls.Params.model_validate(raw, context=context)
    except ValidationError as exc:
        for err in exc.errors():
            loc = tuple(err["loc"])
            if preset_view is not None and loc and loc[0] in section and loc[0] not in n.params:
                problems.append(_param_diag(*preset_view, cls, err))  # where the preset says it
            else:
                problems.append(_param_diag(spec, n, cls, err))
        return None


def _is_preset_path(name: str) -> bool:
    from imupipe.presets.files import is_preset_path

    return is_preset_path(name)


def _preset_file_section(spec: GraphSpec, registry: Registry, n: NodeSpec, cls: type[Plugin]):
    """(section or None, (spec, node) locating the preset file's keys, diagnostics)."""
    from imupipe.presets.files import read_preset_file

    name = str(n.params["preset"])
    path = Path(name).expanduser()
    if not path.is_absolute():
        path = (Path.cwd() if "preset" in n.overridden else spec.base_dir) / path
    if not path.is_file():
        d = spec.diag(n.where(("preset",)), f"{_label(n)}: no preset file {path}")
        return None, None, [d]
    try:
        shown = str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        shown = str(path)
    pf, diags = read_preset_file(path, shown, registry.names("stage"))
    if pf is None:
        return None, None, diags
    where = GraphSpec(file=shown, base_dir=path.parent)
    node = NodeSpec(n.id, n.kind, pf.section_pos.get(cls.name, n.pos))
    node.param_pos = {k[1:]: v for k, v in pf.param_pos.items() if k[0] == cls.name}
    return pf.sections.get(cls.name, {}), (where, node), []


def _param_diag(spec: GraphSpec, n: NodeSpec, cls: type[Plugin], err: dict) -> Diagnostic:
    loc = tuple(err["loc"])
    dotted = ".".join(str(p) for p in loc)
    kind = err["type"]
    where = f"{_label(n)} (plugin '{cls.name}')"
    if kind == "missing":
        return spec.diag(n.pos, f"{where}: missing required parameter '{dotted}'")
    if kind == "extra_forbidden":
        options = list(cls.Params.model_fields) if len(loc) == 1 else []
        hint = suggestion(str(loc[-1]), options)
        if not hint and options:
            hint = f" (parameters: {', '.join(options)})"
        return spec.diag(n.where(loc, key=True), f"{where}: unknown parameter '{dotted}'{hint}")
    got = err.get("input")
    got_text = f" (got {got!r})" if not isinstance(got, dict | list) else ""
    return spec.diag(n.where(loc), f"{where}: parameter '{dotted}': {err['msg']}{got_text}")


def _node_diag(spec: GraphSpec, n: NodeSpec, exc: BaseException) -> Diagnostic:
    param = getattr(exc, "param", None)
    pos = n.where((param,)) if param else n.pos
    text = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    if isinstance(exc, OSError) and exc.filename:
        text = f"{text}: {exc.filename}"
    return spec.diag(pos, f"{_label(n)}: {text}")


def _plugin_bug(spec: GraphSpec, n: NodeSpec, method: str, exc: BaseException) -> Diagnostic:
    """An unexpected exception in a plugin's build-time method, as a positioned error
    that names the plugin (``--debug`` is no help here: nothing ran yet)."""
    return spec.diag(
        n.plugin_pos if n.plugin_pos.line else n.pos,
        f"{_label(n)}: plugin '{n.plugin}' failed in {method}: {type(exc).__name__}: {exc}",
    )


def _check_inputs(
    spec: GraphSpec, classes: dict[str, type[Plugin]], problems: list[Diagnostic]
) -> bool:
    ok = True
    ids = list(spec.nodes)
    for n in spec.nodes.values():
        if n.kind == "source":
            if n.inputs:
                problems.append(spec.diag(n.inputs_pos, f"{_label(n)}: a source takes no inputs"))
                ok = False
            continue
        if not n.inputs:
            problems.append(
                spec.diag(n.pos, f"{_label(n)}: missing 'inputs' (which nodes feed it)")
            )
            ok = False
            continue
        cls = classes.get(n.id)
        ok = _check_input_count(spec, n, cls, problems) and ok
        limit = cls.max_inputs if cls is not None else None
        if limit is not None and len(n.inputs) > limit:
            problems.append(
                spec.diag(
                    n.inputs_pos,
                    f"{_label(n)}: takes {limit} input{'s' if limit > 1 else ''}, "
                    f"got {len(n.inputs)}",
                )
            )
            ok = False
        seen = set()
        for up, pos in n.inputs:
            if up in seen:
                problems.append(spec.diag(pos, f"{_label(n)}: input '{up}' is listed twice"))
                ok = False
            seen.add(up)
            target = spec.nodes.get(up)
            if target is None:
                problems.append(
                    spec.diag(pos, f"{_label(n)}: unknown input '{up}'{suggestion(up, ids)}")
                )
                ok = False
            elif target.kind == "sink":
                problems.append(
                    spec.diag(pos, f"{_label(n)}: input '{up}' is a sink, which has no output")
                )
                ok = False
    return ok


def _check_input_count(
    spec: GraphSpec, n: NodeSpec, cls: type[Plugin] | None, problems: list[Diagnostic]
) -> bool:
    """A stage's input count against its form: one-input Stage or MultiInputStage."""
    if cls is None or not issubclass(cls, Stage):
        return True
    if not cls.takes_input_ids():
        if cls.max_inputs != 1 and len(n.inputs) > 1:
            problems.append(
                spec.diag(
                    n.inputs_pos,
                    f"{_label(n)}: stage plugin '{cls.name}' is a one-input Stage "
                    f"(process(batch)) but got {len(n.inputs)} inputs; a stage with several "
                    "inputs subclasses imupipe.api.MultiInputStage",
                )
            )
            return False
        return True
    least = getattr(cls, "min_inputs", 1)
    if len(n.inputs) < least:
        problems.append(
            spec.diag(
                n.inputs_pos,
                f"{_label(n)}: takes at least {least} inputs, got {len(n.inputs)}",
            )
        )
        return False
    return True


def _check_cycles(spec: GraphSpec, problems: list[Diagnostic]) -> set[str]:
    """Report each cycle once; return the ids of nodes on a cycle."""
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done
    on_cycle: set[str] = set()
    stack: list[str] = []

    def visit(node_id: str) -> None:
        state[node_id] = 1
        stack.append(node_id)
        for up, pos in spec.nodes[node_id].inputs:
            if up not in spec.nodes or spec.nodes[up].kind == "sink":
                continue
            if state.get(up) == 1:
                loop = stack[stack.index(up) :]
                on_cycle.update(loop)
                path = " -> ".join([*reversed(loop), loop[-1]])  # in data-flow order
                problems.append(spec.diag(pos, f"{_label(spec.nodes[node_id])}: cycle {path}"))
            elif up not in state:
                visit(up)
        stack.pop()
        state[node_id] = 2

    for node_id in spec.nodes:
        if node_id not in state:
            visit(node_id)
    return on_cycle


def _check_reaches_sink(spec: GraphSpec, problems: list[Diagnostic]) -> None:
    reached: set[str] = set()
    frontier = [n.id for n in spec.of_kind("sink")]
    while frontier:
        node_id = frontier.pop()
        if node_id in reached:
            continue
        reached.add(node_id)
        frontier += [up for up in spec.nodes[node_id].input_ids if up in spec.nodes]
    for n in spec.nodes.values():
        if n.id not in reached:
            problems.append(
                spec.diag(n.pos, f"{_label(n)}: reaches no sink (nothing consumes its output)")
            )


def _topological_order(spec: GraphSpec, cyclic: set[str]) -> list[str]:
    order: list[str] = []
    done: set[str] = set()

    def visit(node_id: str) -> None:
        if node_id in done or node_id in cyclic:
            return
        done.add(node_id)
        for up in spec.nodes[node_id].input_ids:
            if up in spec.nodes:
                visit(up)
        order.append(node_id)

    for node_id in spec.nodes:
        visit(node_id)
    return order


def _negotiate(
    spec: GraphSpec,
    nodes: dict[str, Plugin],
    order: list[str],
    edges_ok: bool,
    problems: list[Diagnostic],
) -> dict[str, Schema]:
    schemas: dict[str, Schema] = {}
    for node_id in order:
        node = nodes.get(node_id)
        n = spec.nodes[node_id]
        if node is None:
            continue
        if isinstance(node, Source):
            try:
                schemas[node_id] = node.schema()
            except (ImupipeError, ValueError, OSError) as exc:
                problems.append(_node_diag(spec, n, exc))
            except Exception as exc:
                problems.append(_plugin_bug(spec, n, "schema()", exc))
            continue
        ups = [(u, p) for u, p in n.inputs if u in schemas]
        if len(ups) != len(n.inputs):
            continue  # an upstream failed; it has been reported there
        try:
            if isinstance(node, Stage) and node.takes_input_ids():
                schemas[node_id] = node.negotiate({u: schemas[u] for u, _ in ups})
            elif isinstance(node, Stage):
                ((up, _),) = ups
                schemas[node_id] = node.negotiate(schemas[up])
            elif isinstance(node, Sink):
                node.accept({u: schemas[u] for u, _ in ups})
        except SchemaMismatch as exc:
            pos = n.inputs[0][1] if len(ups) == 1 else n.inputs_pos
            message = str(exc)
            if len(ups) == 1:  # name the upstream node in require_fields' wording
                message = re.sub(r"\bits input\b(?!s)", f"its input '{ups[0][0]}'", message)
            if exc.param:
                pos = n.where((exc.param,))
            problems.append(spec.diag(pos, f"{_label(n)}: {message}"))
        except (ImupipeError, ValueError, OSError) as exc:
            problems.append(_node_diag(spec, n, exc))
        except Exception as exc:
            what = "negotiate()/output_schema()" if isinstance(node, Stage) else "accept()"
            problems.append(_plugin_bug(spec, n, what, exc))
    return schemas


def same_file(a: Path, b: Path) -> bool:
    """Do two paths name the same file (hard links included)?"""
    try:
        if a.exists() and b.exists():
            return a.samefile(b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def _check_overwrites(
    spec: GraphSpec, nodes: dict[str, Plugin], problems: list[Diagnostic]
) -> None:
    inputs = [
        (node_id, path)
        for node_id, node in nodes.items()
        if isinstance(node, Source)
        for path in node.input_paths()
    ]
    for node_id, node in nodes.items():
        if not isinstance(node, Sink):
            continue
        for out in node.output_paths():
            for src_id, path in inputs:
                if same_file(out, path):
                    n = spec.nodes[node_id]
                    problems.append(
                        spec.diag(
                            n.where(("path",)),
                            f"{_label(n)}: refusing to overwrite {path}, "
                            f"which source '{src_id}' reads",
                        )
                    )
