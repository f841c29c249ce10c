"""Everything a plugin author needs, in one import: ``from imupipe.api import ...``."""

from imupipe.errors import DataError, ParamError, SchemaMismatch
from imupipe.hookspecs import hookimpl
from imupipe.pipeline.batch import Batch
from imupipe.pipeline.params import FilePath, Params
from imupipe.pipeline.plugin import (
    MultiInputStage,
    NodeContext,
    Sink,
    Source,
    Stage,
    require_fields,
)
from imupipe.pipeline.schema import FLOAT, INT, Field, Schema

__all__ = [
    "FLOAT",
    "INT",
    "Batch",
    "DataError",
    "Field",
    "FilePath",
    "MultiInputStage",
    "NodeContext",
    "ParamError",
    "Params",
    "Schema",
    "SchemaMismatch",
    "Sink",
    "Source",
    "Stage",
    "hookimpl",
    "require_fields",
]
