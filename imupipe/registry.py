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

#: Every built-in plugin as (kind, name, module, summary): what listing plugins and
#: resolving a graph's ``plugin:`` names need, without importing the module. The class
#: is imported on first use (:attr:`PluginInfo.cls`). ``tests/pipeline/test_registry.py``
#: checks the table against what each module's hook registers, so it cannot drift.
BUILTIN_PLUGINS: tuple[tuple[Kind, str, str, str], ...] = (
    ("stage", "scale", "imupipe.plugins.calibration",
     "Unit scaling of raw counts (accel, gyro, mag via mag_ref, temp)"),
    ("stage", "offset", "imupipe.plugins.calibration",
     "Offset compensation: fixed, or the mean of the first N samples"),
    ("stage", "axis_sign", "imupipe.plugins.calibration", "Axis sign alignment (+1/-1 per axis)"),
    ("sink", "console", "imupipe.plugins.console",
     "The thesis console print format (DCM + formula 1 and 2), on stdout or a file"),
    ("source", "csv", "imupipe.plugins.csvfile",
     "Read a canonical imupipe CSV, or any CSV through a column map"),
    ("sink", "csv", "imupipe.plugins.csvfile",
     "Write canonical imupipe CSV (atomically: temporary file, then rename)"),
    ("source", "dataflash", "imupipe.plugins.dataflash",
     "Read IMU, MAG and BARO records from an ArduPilot DataFlash log (.bin)"),
    ("stage", "declination", "imupipe.plugins.declination",
     "Magnetic declination (east positive): apply_to mag, dcm or world"),
    ("sink", "evaluate", "imupipe.plugins.evaluate",
     "Orientation error (BROAD metric) of estimates against a ground truth"),
    ("sink", "foxglove", "imupipe.plugins.foxglove",
     "Live Foxglove view: WebSocket server (ws://localhost:8765) with /tf and sensors"),
    ("stage", "join", "imupipe.plugins.join",
     "Align several streams on time into one (hold, nearest or linear)"),
    ("source", "mcap", "imupipe.plugins.mcapfile",
     "Read IMU topics from an MCAP file (any valid MCAP, also truncated ones)"),
    ("sink", "mcap", "imupipe.plugins.mcapfile",
     "Write MCAP (ROS 2 profile: sensor_msgs + imupipe_msgs topics)"),
    ("stage", "dcm_init", "imupipe.plugins.orientation",
     "Initial DCM from the mean accel and mag of the first N samples"),
    ("stage", "propagate", "imupipe.plugins.orientation",
     "Weighted gyro/accel/mag DCM propagation (mode: thesis or robust)"),
    ("stage", "angles", "imupipe.plugins.orientation",
     "Roll/pitch/yaw from the DCM (formula 1 -> angles, formula 2 -> angles2)"),
    ("stage", "vqf", "imupipe.plugins.peers",
     "VQF orientation filter (peer estimator; needs imupipe[estimators])"),
    ("stage", "madgwick", "imupipe.plugins.peers",
     "Madgwick MARG filter from ahrs (peer estimator; needs imupipe[estimators])"),
    ("sink", "plot", "imupipe.plugins.plot",
     "Draw orientation and sensors over time to a PNG/SVG/PDF (needs imupipe[plot])"),
    ("source", "rosbag", "imupipe.plugins.rosbag",
     "Read IMU topics from a ROS 1 .bag or a ROS 2 bag folder"),
    ("sink", "rosbag", "imupipe.plugins.rosbag",
     "Write a ROS 1 .bag or a ROS 2 bag folder (sqlite3 or mcap storage)"),
    ("source", "serial", "imupipe.plugins.serialport",
     "Read an ArduIMU+ V3 live over a serial port (raw, thesis, stock dialects)"),
    ("stage", "trim", "imupipe.plugins.trim",
     "Keep the samples between two times (seconds from the start, or absolute ns)"),
    ("source", "ulog", "imupipe.plugins.ulog",
     "Read IMU, magnetometer and temperature topics from a PX4 ULog file (.ulg)"),
)  # fmt: skip

#: The built-in modules that register presets (small: YAML package data); they are
#: registered with the plugin manager at once, like entry points.
BUILTIN_PRESET_MODULES: tuple[str, ...] = ("imupipe.plugins.presets",)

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


class PluginInfo:
    """One registered plugin. ``cls`` is the class itself, or None for a built-in
    described by :data:`BUILTIN_PLUGINS`, whose ``module`` is imported on the first
    access to :attr:`cls`; ``summary`` then comes from the table."""

    __slots__ = ("_cls", "_summary", "kind", "module", "name", "origin")

    def __init__(
        self,
        kind: Kind,
        name: str,
        cls: type[Plugin] | None,
        origin: Origin,
        *,
        module: str | None = None,
        summary: str | None = None,
    ):
        if cls is None and module is None:
            raise ValueError("a PluginInfo needs its class or the module that registers it")
        self.kind = kind
        self.name = name
        self.origin = origin
        self.module = module if cls is None else cls.__module__
        self._cls = cls
        self._summary = summary

    @property
    def cls(self) -> type[Plugin]:
        if self._cls is None:
            assert self.module is not None
            self._cls = _builtin_class(self.kind, self.name, self.module)
        return self._cls

    @property
    def loaded(self) -> bool:
        """True once the class is imported."""
        return self._cls is not None

    @property
    def summary(self) -> str:
        if self._summary is not None:
            return self._summary
        return self.cls.summary

    def __repr__(self) -> str:
        return f"PluginInfo({self.kind!r}, {self.name!r}, {self.module}, {self.origin})"


@functools.cache
def _module_plugins(module: str) -> dict[tuple[str, str], type[Plugin]]:
    """What the built-in ``module``'s registration hook registers, by (kind, name)."""
    got: list[type] = []
    importlib.import_module(module).imupipe_register_plugins(register=got.append)
    return {(_kind_of(c), c.name): c for c in got}


def _builtin_class(kind: Kind, name: str, module: str) -> type[Plugin]:
    cls = _module_plugins(module).get((kind, name))
    if cls is None:  # BUILTIN_PLUGINS out of date (a test checks it is not)
        raise PluginLoadError(f"{module} registers no {kind} '{name}' (BUILTIN_PLUGINS is stale)")
    return cls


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
        local = build_registry(pm, origins, builtins=False)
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
    """Create the pluggy manager with the built-in preset modules and (optionally)
    entry-point plugins; the built-in plugins are added by :func:`build_registry`.

    Returns the manager and a map from each registered plugin object to its Origin.
    Entry points that fail to import, or that ``IMUPIPE_DISABLE_PLUGINS`` names, are
    left out; why is kept in ``origins[LOAD_ERRORS]`` for :func:`build_registry`.
    """
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    origins: dict[Any, Any] = {LOAD_ERRORS: []}
    for name in BUILTIN_PRESET_MODULES:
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


def build_registry(
    pm: pluggy.PluginManager, origins: Mapping[Any, Any], *, builtins: bool = True
) -> Registry:
    """The built-in plugins (``builtins``; not imported yet), then the registration hooks
    of every plugin in ``pm`` (checked first)."""
    check_hooks(pm)
    registry = Registry(load_errors=list(origins.get(LOAD_ERRORS, [])))
    unknown = Origin("?", "?", "?", False)
    if builtins:
        for kind, name, module, summary in BUILTIN_PLUGINS:
            origin = Origin("imupipe", __version__, module, True)
            info = PluginInfo(kind, name, None, origin, module=module, summary=summary)
            registry.plugins[(kind, name)] = info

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
