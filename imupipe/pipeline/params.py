"""Parameter schemas: one pydantic model per plugin drives parsing, checks and docs.

Plugins subclass :class:`Params`. Unknown keys are refused (so typos are caught at
build time), and :data:`FilePath` fields are resolved against the graph file's
folder, so a graph runs the same from any working directory.
"""

from __future__ import annotations

import types
import typing
from collections.abc import Iterator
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


def type_text(ann: Any) -> str:
    """A readable type: ``float | list[float]``, ``'exact' | 'float_ms'``, ``Path``."""
    if ann is type(None):
        return "None"
    if ann is Ellipsis:
        return "..."
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin is typing.Annotated:
        return type_text(args[0])
    if origin in (typing.Union, types.UnionType):
        return " | ".join(type_text(a) for a in args)
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in args)
    if origin is not None:
        name = getattr(origin, "__name__", str(origin))
        return f"{name}[{', '.join(type_text(a) for a in args)}]" if args else name
    if isinstance(ann, type):
        return ann.__name__
    return str(ann).replace("typing.", "")


def nested_models(ann: Any) -> Iterator[type[BaseModel]]:
    """pydantic models inside an annotation (``LinearScale | None`` -> LinearScale)."""
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        yield ann
        return
    for a in typing.get_args(ann):
        yield from nested_models(a)


def describe_params(model: type[BaseModel]) -> list[dict[str, Any]]:
    """Name, type, default, doc and nested models of every parameter (``plugins show``)."""
    rows = []
    for name, info in model.model_fields.items():
        if info.is_required():
            default = "required"
        elif info.default_factory is not None:
            default = repr(info.default_factory())
        else:
            default = repr(info.default)
        rows.append(
            {
                "name": name,
                "type": type_text(info.annotation),
                "default": default,
                "doc": info.description or "",
                "nested": list(nested_models(info.annotation)),
            }
        )
    return rows
