"""The built-in plugins. Each module implements the same hooks a third-party plugin does."""

from __future__ import annotations

import importlib
from types import ModuleType

_MODULES = ("imupipe.plugins.csvfile",)


def _load() -> list[ModuleType]:
    return [importlib.import_module(name) for name in _MODULES]


BUILTIN_MODULES: list[ModuleType] = _load()
