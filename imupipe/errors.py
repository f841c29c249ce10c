"""The exceptions imupipe raises, grouped by the exit code the CLI maps them to.

interfaces.md §6: 1 runtime failure, 2 usage error or invalid graph (nothing ran),
130 interrupted.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


class ImupipeError(Exception):
    """Base class; ``exit_code`` is what the CLI exits with."""

    exit_code = 1


class ConfigError(ImupipeError):
    """A usage or configuration problem found before anything ran (exit 2)."""

    exit_code = 2


class PluginConflictError(ConfigError):
    """Two distributions register a plugin with the same kind and name."""


class PluginLoadError(ConfigError):
    """A plugin module cannot be used: it implements an unknown hook, or a graph-local
    plugin file does not import."""


class ParamError(ImupipeError):
    """Raised by a plugin for a bad parameter value; ``param`` locates it in the file."""

    exit_code = 2

    def __init__(self, param: str, message: str):
        super().__init__(message)
        self.param = param


@dataclass(frozen=True)
class Diagnostic:
    """One problem in a graph file, reported as ``file:line:column: message``.

    ``line`` and ``column`` are 1-based; 0 means unknown.
    """

    file: str
    line: int
    column: int
    message: str

    def __str__(self) -> str:
        if self.line:
            return f"{self.file}:{self.line}:{self.column}: {self.message}"
        return f"{self.file}: {self.message}"


class GraphError(ConfigError):
    """A graph failed its checks; carries every problem found, not just the first."""

    def __init__(self, diagnostics: Sequence[Diagnostic]):
        self.diagnostics = list(diagnostics)
        super().__init__("\n".join(str(d) for d in self.diagnostics))


class SchemaMismatch(ImupipeError):
    """A node cannot accept the schema its input offers (raised while negotiating)."""

    exit_code = 2

    def __init__(self, message: str, *, field: str | None = None, param: str | None = None):
        super().__init__(message)
        self.field = field
        self.param = param


class DataError(ImupipeError):
    """Bad input data (a malformed row, a corrupt file) found while running."""


class NodeError(ImupipeError):
    """A node failed while running; the message names the node."""

    def __init__(self, node_id: str, cause: BaseException):
        self.node_id = node_id
        self.cause = cause
        self.exit_code = getattr(cause, "exit_code", 1)
        super().__init__(f"node '{node_id}': {cause}")


class Interrupted(ImupipeError):
    """The run was interrupted (Ctrl-C); every sink was flushed and closed first."""

    exit_code = 130
