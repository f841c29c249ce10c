"""The plugin manager, built in one place, behind a small typed facade.

:func:`load_registry` creates the pluggy manager, registers the built-ins and every
``imupipe`` entry point the same way, calls the registration hooks, and returns a
:class:`Registry` that the graph builder and the CLI query.
"""

from __future__ import annotations

import difflib
import functools
import importlib.metadata as md
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import pluggy

from imupipe import __version__, hookspecs
from imupipe.errors import PluginConflictError
from imupipe.pipeline.plugin import Kind, Plugin, Sink, Source, Stage

ENTRY_POINT_GROUP = "imupipe"
KINDS: tuple[Kind, ...] = ("source", "stage", "sink")
log = logging.getLogger("imupipe.registry")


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

    def preset(self, name: str, plugin: str) -> Mapping[str, Any] | None:
        """The preset's section for ``plugin`` ({} if the preset has none); None if unknown."""
        sections = self.presets.get(name)
        if sections is None:
            return None
        return sections.get(plugin, {})


def did_you_mean(word: str, candidates: list[str]) -> str | None:
    matches = difflib.get_close_matches(word, candidates, n=1, cutoff=0.6)
    return matches[0] if matches else None


def _kind_of(cls: type) -> Kind:
    for base, kind in ((Source, "source"), (Stage, "stage"), (Sink, "sink")):
        if isinstance(cls, type) and issubclass(cls, base):
            return kind  # type: ignore[return-value]
    raise TypeError(f"{cls!r} is not a subclass of Source, Stage or Sink")


def make_plugin_manager(*, entry_points: bool = True) -> tuple[pluggy.PluginManager, dict]:
    """Create the pluggy manager with built-ins and (optionally) entry-point plugins.

    Returns the manager and a map from each registered plugin object to its Origin.
    """
    from imupipe import plugins as builtins

    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    origins: dict[int, Origin] = {}
    errors: list[str] = []
    for module in builtins.BUILTIN_MODULES:
        pm.register(module, name=module.__name__)
        origins[id(module)] = Origin("imupipe", __version__, module.__name__, True)
    if entry_points:
        for ep in md.entry_points(group=ENTRY_POINT_GROUP):
            dist = ep.dist
            dist_name = dist.metadata["Name"] if dist else "?"
            dist_version = dist.version if dist else "?"
            try:
                obj = ep.load()
            except Exception as exc:  # a broken plugin must not break imupipe
                msg = f"plugin '{ep.name}' from {dist_name} {dist_version} failed to load: {exc}"
                log.warning(msg)
                errors.append(msg)
                continue
            if pm.is_registered(obj):
                continue
            pm.register(obj, name=f"{dist_name}:{ep.name}")
            origins[id(obj)] = Origin(dist_name, dist_version, ep.value, False)
    pm._imupipe_load_errors = errors  # type: ignore[attr-defined]
    return pm, origins


def build_registry(pm: pluggy.PluginManager, origins: Mapping[int, Origin]) -> Registry:
    registry = Registry(load_errors=list(getattr(pm, "_imupipe_load_errors", [])))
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
