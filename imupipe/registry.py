"""The plugin manager, built in one place, behind a small typed facade.

:func:`load_registry` creates the pluggy manager, registers the built-ins and every
``imupipe`` entry point the same way, calls the registration hooks, and returns a
:class:`Registry` that the graph builder and the CLI query.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.metadata as md
import importlib.util
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pluggy

from imupipe import __version__, hookspecs
from imupipe.errors import PluginConflictError, PluginLoadError
from imupipe.pipeline.plugin import Kind, Plugin, Sink, Source, Stage
from imupipe.text import did_you_mean

ENTRY_POINT_GROUP = "imupipe"
KINDS: tuple[Kind, ...] = ("source", "stage", "sink")
log = logging.getLogger("imupipe.registry")
#: The built-in plugin modules, registered like entry points. An explicit list (as tox 4
#: keeps its built-ins) so that a new built-in is one reviewed line and helper modules
#: need no naming convention; ``tests/pipeline/test_registry.py`` checks it is complete.
BUILTIN_MODULES: tuple[str, ...] = (
    "imupipe.plugins.calibration",
    "imupipe.plugins.console",
    "imupipe.plugins.csvfile",
    "imupipe.plugins.dataflash",
    "imupipe.plugins.declination",
    "imupipe.plugins.evaluate",
    "imupipe.plugins.foxglove",
    "imupipe.plugins.join",
    "imupipe.plugins.mcapfile",
    "imupipe.plugins.orientation",
    "imupipe.plugins.peers",
    "imupipe.plugins.plot",
    "imupipe.plugins.presets",
    "imupipe.plugins.rosbag",
    "imupipe.plugins.serialport",
    "imupipe.plugins.trim",
    "imupipe.plugins.ulog",
)

#: Key of the load-error list in the ``origins`` map of :func:`make_plugin_manager`.
LOAD_ERRORS = "load_errors"


@dataclass(frozen=True)
class Origin:
    """Where a plugin comes from: its distribution and the registering module."""

    distribution: str
    version: str
    module: str
    builtin: bool

    def __str__(self) -> str:
        return f"{self.distribution} {self.version} ({self.module})"


@dataclass(frozen=True)
class PluginInfo:
    kind: Kind
    name: str
    cls: type[Plugin]
    origin: Origin

    @property
    def summary(self) -> str:
        return self.cls.summary


@dataclass
class Registry:
    plugins: dict[tuple[Kind, str], PluginInfo] = field(default_factory=dict)
    presets: dict[str, Mapping[str, Mapping[str, Any]]] = field(default_factory=dict)
    preset_origins: dict[str, Origin] = field(default_factory=dict)
    load_errors: list[str] = field(default_factory=list)

    def get(self, kind: Kind, name: str) -> PluginInfo | None:
        return self.plugins.get((kind, name))

    def names(self, kind: Kind) -> list[str]:
        return sorted(n for k, n in self.plugins if k == kind)

    def all(self) -> list[PluginInfo]:
        order = {k: i for i, k in enumerate(KINDS)}
        return sorted(self.plugins.values(), key=lambda p: (order[p.kind], p.name))

    def find(self, name: str) -> list[PluginInfo]:
        """Every plugin called ``name``, whatever its kind."""
        return [p for p in self.all() if p.name == name]

    def suggest(self, kind: Kind, name: str) -> str | None:
        return did_you_mean(name, self.names(kind))

    def with_file_plugin(self, path: Path) -> Registry:
        """A copy of this registry with the plugin module at ``path`` added (a graph's
        ``plugins:`` entry); same conflict rules as installed plugins."""
        pm = pluggy.PluginManager(hookspecs.PROJECT)
        pm.add_hookspecs(hookspecs)
        origins: dict[Any, Any] = {}
        register_file_plugin(pm, origins, path)
        local = build_registry(pm, origins)
        merged = Registry(
            dict(self.plugins),
            dict(self.presets),
            dict(self.preset_origins),
            list(self.load_errors),
        )
        for key, info in local.plugins.items():
            if key in merged.plugins:
                raise PluginConflictError(
                    f"{path}: {key[0]} '{key[1]}' is already registered by "
                    f"{merged.plugins[key].origin}; rename it"
                )
            merged.plugins[key] = info
        for name, sections in local.presets.items():
            if name in merged.presets:
                raise PluginConflictError(f"{path}: preset '{name}' is already registered")
            merged.presets[name] = sections
            merged.preset_origins[name] = local.preset_origins[name]
        return merged

    def preset(self, name: str, plugin: str) -> Mapping[str, Any] | None:
        """The preset's section for ``plugin`` ({} if the preset has none); None if unknown."""
        sections = self.presets.get(name)
        if sections is None:
            return None
        return sections.get(plugin, {})


def _kind_of(cls: type) -> Kind:
    for base, kind in ((Source, "source"), (Stage, "stage"), (Sink, "sink")):
        if isinstance(cls, type) and issubclass(cls, base):
            return kind  # type: ignore[return-value]
    raise TypeError(f"{cls!r} is not a subclass of Source, Stage or Sink")


#: Environment variable: comma-separated distribution or entry-point names whose plugins
#: are not loaded (``*`` or ``all``: every third-party plugin), like tox's and datasette's
#: switches; ``imupipe --no-plugins`` sets it to ``*`` for one command.
DISABLE_ENV = "IMUPIPE_DISABLE_PLUGINS"


def disabled_plugins() -> frozenset[str]:
    """The names listed in ``IMUPIPE_DISABLE_PLUGINS`` (lower case)."""
    raw = os.environ.get(DISABLE_ENV, "")
    return frozenset(n.strip().lower() for n in raw.split(",") if n.strip())


def _is_disabled(ep: md.EntryPoint, dist_name: str, disabled: frozenset[str]) -> bool:
    if not disabled:
        return False
    return bool({"*", "all", dist_name.lower(), ep.name.lower()} & disabled)


def make_plugin_manager(*, entry_points: bool = True) -> tuple[pluggy.PluginManager, dict]:
    """Create the pluggy manager with built-ins and (optionally) entry-point plugins.

    Returns the manager and a map from each registered plugin object to its Origin.
    Entry points that fail to import, or that ``IMUPIPE_DISABLE_PLUGINS`` names, are
    left out; why is kept in ``origins[LOAD_ERRORS]`` for :func:`build_registry`.
    """
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    origins: dict[Any, Any] = {LOAD_ERRORS: []}
    for name in BUILTIN_MODULES:
        module = importlib.import_module(name)
        pm.register(module, name=name)
        origins[id(module)] = Origin("imupipe", __version__, name, True)
    if entry_points:
        disabled = disabled_plugins()
        for ep in md.entry_points(group=ENTRY_POINT_GROUP):
            dist = ep.dist
            dist_name = dist.metadata["Name"] if dist else "?"
            dist_version = dist.version if dist else "?"
            if _is_disabled(ep, dist_name, disabled):
                log.debug("plugin %r from %s disabled by %s", ep.name, dist_name, DISABLE_ENV)
                continue
            try:
                obj = ep.load()
            except Exception as exc:  # a broken plugin must not break imupipe
                msg = (
                    f"plugin '{ep.name}' from {dist_name} {dist_version} failed to load: "
                    f"{exc} (skip it with {DISABLE_ENV}={dist_name})"
                )
                log.warning(msg)
                origins[LOAD_ERRORS].append(msg)
                continue
            if pm.is_registered(obj):
                continue
            pm.register(obj, name=f"{dist_name}:{ep.name}")
            origins[id(obj)] = Origin(dist_name, dist_version, ep.value, False)
    return pm, origins


def register_file_plugin(pm: pluggy.PluginManager, origins: dict[Any, Any], path: Path) -> None:
    """Import the plugin module at ``path`` (a graph's ``plugins:`` entry, like tox's
    ``toxfile.py``) and register it; a failing import is a :class:`PluginLoadError`."""
    name = f"imupipe_local_{hashlib.sha1(str(path).encode()).hexdigest()[:12]}"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise PluginLoadError(f"{path}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        raise PluginLoadError(f"{path}: the plugin file failed to import: {exc}") from None
    pm.register(module, name=str(path))
    origins[id(module)] = Origin("graph-local", "-", str(path), False)


def check_hooks(pm: pluggy.PluginManager) -> None:
    """Every ``imupipe_*`` function of a plugin must be a known hook: a misspelt hook
    would otherwise register nothing, silently (pluggy's ``check_pending``)."""
    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        plugin = pm.get_name(exc.plugin) if exc.plugin is not None else "?"
        hooks = sorted(hookspecs.HOOK_NAMES)
        raise PluginLoadError(
            f"plugin {plugin}: {_unknown_hook(str(exc))}; the hooks are " + ", ".join(hooks)
        ) from None


def _unknown_hook(text: str) -> str:
    name = text.split("'")[1] if "'" in text else text
    hint = did_you_mean(name, hookspecs.HOOK_NAMES)
    return f"unknown hook '{name}'" + (f" (did you mean '{hint}'?)" if hint else "")


def build_registry(pm: pluggy.PluginManager, origins: Mapping[Any, Any]) -> Registry:
    """Call the registration hooks of every plugin in ``pm`` (checked first)."""
    check_hooks(pm)
    registry = Registry(load_errors=list(origins.get(LOAD_ERRORS, [])))
    unknown = Origin("?", "?", "?", False)

    for impl in pm.hook.imupipe_register_plugins.get_hookimpls():
        origin = origins.get(id(impl.plugin), unknown)

        def register(cls: type, origin: Origin = origin) -> None:
            kind = _kind_of(cls)
            key = (kind, cls.name)
            if key in registry.plugins:
                other = registry.plugins[key].origin
                raise PluginConflictError(
                    f"two plugins are registered as {kind} '{cls.name}': one by {other}, "
                    f"one by {origin}; uninstall one of the two distributions"
                )
            registry.plugins[key] = PluginInfo(kind, cls.name, cls, origin)

        impl.function(register=register)

    for impl in pm.hook.imupipe_register_presets.get_hookimpls():
        origin = origins.get(id(impl.plugin), unknown)

        def register_preset(
            name: str, sections: Mapping[str, Mapping[str, Any]], origin: Origin = origin
        ) -> None:
            if name in registry.presets:
                raise PluginConflictError(
                    f"two presets are registered as '{name}': one by "
                    f"{registry.preset_origins[name]}, one by {origin}"
                )
            registry.presets[name] = sections
            registry.preset_origins[name] = origin

        impl.function(register=register_preset)
    return registry


@functools.cache
def load_registry(*, entry_points: bool = True) -> Registry:
    """The process-wide registry (cached; built on first use)."""
    pm, origins = make_plugin_manager(entry_points=entry_points)
    return build_registry(pm, origins)
