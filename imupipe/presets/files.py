"""Preset files next to a graph: ``preset: ./my_board.yaml``.

A preset given as a path (it contains ``/`` or ends in ``.yaml``/``.yml``) is read from
that file, relative to the graph's folder, in the format of the shipped presets
(``imupipe_preset: 1``, one section per stage). Every key keeps its position, so a bad
value in the preset is reported as ``my_board.yaml:LINE:COLUMN``. ``imupipe calibrate``
writes such files (:func:`render_preset`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ruamel.yaml.nodes import MappingNode

from imupipe.errors import Diagnostic
from imupipe.pipeline.yamlpos import Pos, YamlSyntaxError, compose, positions, to_python

__all__ = ["PRESET_FORMAT", "PresetFile", "is_preset_path", "read_preset_file", "render_preset"]

PRESET_FORMAT = 1
METADATA_KEYS = ("imupipe_preset", "name", "description")


def is_preset_path(name: str) -> bool:
    """Is a ``preset:`` value a file path rather than a registered preset's name?"""
    return "/" in name or "\\" in name or name.endswith((".yaml", ".yml"))


@dataclass
class PresetFile:
    """A preset read from a file, with the position of every key and value."""

    file: str
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: section name -> position of its key
    section_pos: dict[str, Pos] = field(default_factory=dict)
    #: (section, param, ...) -> (key position, value position)
    param_pos: dict[tuple, tuple[Pos, Pos]] = field(default_factory=dict)

    def diag(self, pos: Pos, message: str) -> Diagnostic:
        return Diagnostic(self.file, pos.line, pos.column, message)


def read_preset_file(
    path: Path, shown: str, stage_names: list[str]
) -> tuple[PresetFile | None, list[Diagnostic]]:
    """Parse a preset file; ``shown`` is how diagnostics name it. Sections must name a
    stage in ``stage_names``. Returns the file (None if unusable) and its problems."""
    pf = PresetFile(file=shown)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        return None, [Diagnostic(shown, 0, 0, f"cannot read preset: {exc.strerror or exc}")]
    except UnicodeDecodeError:
        return None, [Diagnostic(shown, 0, 0, "cannot read preset: not UTF-8 text")]
    try:
        root = compose(text)
    except YamlSyntaxError as exc:
        return None, [pf.diag(exc.pos, str(exc))]
    if not isinstance(root, MappingNode):
        where = Pos.of(root) if root is not None else Pos(1, 1)
        return None, [pf.diag(where, "a preset must be a mapping with 'imupipe_preset: 1'")]
    problems: list[Diagnostic] = []
    version_seen = False
    from imupipe.pipeline.graph import suggestion

    for key_node, value in root.value:
        key = to_python(key_node)
        kpos = Pos.of(key_node)
        if key == "imupipe_preset":
            version_seen = True
            if to_python(value) != PRESET_FORMAT:
                problems.append(
                    pf.diag(
                        Pos.of(value),
                        f"unsupported preset format {to_python(value)!r}; this imupipe reads "
                        f"'imupipe_preset: {PRESET_FORMAT}'",
                    )
                )
            continue
        if key in METADATA_KEYS:
            continue
        if key not in stage_names:
            hint = suggestion(str(key), stage_names) or f" (stages: {', '.join(stage_names)})"
            problems.append(pf.diag(kpos, f"preset: unknown stage section '{key}'{hint}"))
            continue
        if not isinstance(value, MappingNode):
            problems.append(
                pf.diag(Pos.of(value), f"preset section '{key}' must be a mapping of parameters")
            )
            continue
        pf.sections[key] = to_python(value)
        pf.section_pos[key] = kpos
        pf.param_pos.update(positions(value, (key,)))
    if not version_seen:
        problems.append(
            pf.diag(Pos(1, 1), f"missing 'imupipe_preset: {PRESET_FORMAT}' (the preset format)")
        )
    return (None if problems else pf), problems


def _yaml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    if v is None:
        return "null"
    s = str(v)
    if s and all(c.isalnum() or c in "_./-" for c in s) and s[0].isalpha():
        return s
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _emit(lines: list[str], data: dict, indent: int, notes: dict[tuple, str], path: tuple):
    pad = "  " * indent
    for k, v in data.items():
        note = notes.get((*path, k))
        comment = f"  # {note}" if note else ""
        if isinstance(v, dict):
            lines.append(f"{pad}{k}:{comment}")
            _emit(lines, v, indent + 1, notes, (*path, k))
        elif isinstance(v, list) and v and all(isinstance(r, list) for r in v):
            lines.append(f"{pad}{k}:{comment}")
            lines.extend(f"{pad}  - {_yaml_value(r)}" for r in v)
        else:
            lines.append(f"{pad}{k}: {_yaml_value(v)}{comment}")


def render_preset(
    sections: dict[str, dict], *, name: str, description: str, header: list[str],
    notes: dict[tuple, str] | None = None,
) -> str:  # fmt: skip
    """The text of a preset file: ``header`` as comments, the metadata, then one block
    per stage; ``notes`` puts a comment after a key, by its path."""
    lines = [f"# {h}" if h else "#" for h in header]
    lines += [f"imupipe_preset: {PRESET_FORMAT}", f"name: {_yaml_value(name)}"]
    lines.append(f"description: {_yaml_value(description)}")
    for stage, params in sections.items():
        lines.append("")
        _emit(lines, {stage: params}, 0, notes or {}, ())
    return "\n".join(lines) + "\n"
