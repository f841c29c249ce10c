"""Parameter schemas: one pydantic model per plugin drives parsing, checks and docs.

Plugins subclass :class:`Params`. Unknown keys are refused (so typos are caught at
build time), and :data:`FilePath` fields are resolved against the graph file's
folder, so a graph runs the same from any working directory.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, ValidationInfo


class Params(BaseModel):
    """Base class of every plugin's parameter model."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)


def _resolve_path(value: Path, info: ValidationInfo) -> Path:
    value = value.expanduser()
    if value.is_absolute():
        return value
    context: dict[str, Any] = info.context or {}
    if info.field_name in context.get("cwd_keys", ()):
        return Path.cwd() / value
    return Path(context.get("base_dir", ".")) / value


#: A path parameter, resolved against the graph's folder (or the working directory
#: when it was given with ``--set`` on the command line).
FilePath = Annotated[Path, AfterValidator(_resolve_path)]


def describe_params(model: type[BaseModel]) -> list[dict[str, Any]]:
    """Name, type, default and doc of every parameter, for ``imupipe plugins show``."""
    rows = []
    for name, info in model.model_fields.items():
        annotation = info.annotation
        type_text = getattr(annotation, "__name__", None) or str(annotation)
        type_text = re.sub(r"\b(?:[a-z_][a-z0-9_]*\.)+(?=[A-Za-z_])", "", type_text)
        if info.is_required():
            default = "required"
        elif info.default_factory is not None:
            default = repr(info.default_factory())
        else:
            default = repr(info.default)
        rows.append(
            {"name": name, "type": type_text, "default": default, "doc": info.description or ""}
        )
    return rows
