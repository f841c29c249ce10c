"""Registers the presets shipped as package data (imupipe/presets/*.yaml)."""

from __future__ import annotations

from imupipe.hookspecs import hookimpl
from imupipe.presets import available_presets, load_preset

_METADATA_KEYS = ("imupipe_preset", "name", "description")


@hookimpl
def imupipe_register_presets(register):
    for name in available_presets():
        data = load_preset(name)
        register(name, {k: v for k, v in data.items() if k not in _METADATA_KEYS})
