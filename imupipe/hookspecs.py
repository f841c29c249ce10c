"""The hooks a plugin can implement. Each is named by role and handed a callback.

A plugin is any module or object with functions decorated by
:data:`hookimpl`, published under the entry-point group ``imupipe``::

    [project.entry-points.imupipe]
    myplugin = "my_package.plugin"

The built-in plugins are registered through exactly the same hooks.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import pluggy

PROJECT = "imupipe"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def imupipe_register_plugins(register: Callable[[type], None]) -> None:
    """Register sources, stages and sinks.

    Call ``register(cls)`` once per plugin class. The class subclasses
    :class:`imupipe.api.Source`, :class:`~imupipe.api.Stage` (one input:
    ``negotiate(schema)``, ``process(batch)``), :class:`~imupipe.api.MultiInputStage`
    (several inputs: ``negotiate({input_id: schema})``, ``process(batch, input_id)``)
    or :class:`~imupipe.api.Sink` and sets ``name``, ``summary`` and ``Params``.
    The pair (kind, name) must be unique across every installed distribution.
    """


@hookspec
def imupipe_register_presets(
    register: Callable[[str, Mapping[str, Mapping[str, Any]]], None],
) -> None:
    """Register named parameter presets.

    Call ``register(name, sections)``, where ``sections`` maps a plugin name to the
    parameters it fills in, e.g. ``{"scale": {...}, "offset": {...}}``. A node
    that says ``preset: NAME`` gets its plugin's section, and the node's own
    keys override it.
    """


#: The names of every hook above (a plugin's ``imupipe_*`` function must be one of them).
HOOK_NAMES: tuple[str, ...] = ("imupipe_register_plugins", "imupipe_register_presets")
