"""The built-in plugins.

Every module in this package is a plugin module: it implements the same hooks
(``imupipe_register_plugins``, ``imupipe_register_presets``) that a third-party
plugin does, and the registry registers each of them like an entry point.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType


def _load() -> list[ModuleType]:
    modules = []
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            modules.append(importlib.import_module(f"{__name__}.{info.name}"))
    return modules


BUILTIN_MODULES: list[ModuleType] = _load()
