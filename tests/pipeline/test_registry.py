"""The plugin registry: built-ins and third-party plugins through one manager."""

from __future__ import annotations

import types

import pytest

from imupipe.errors import PluginConflictError
from imupipe.hookspecs import hookimpl
from imupipe.registry import load_registry
from imupipe.testing import make_registry
from tests.pipeline.testplugins import Times


def plugin_module(name: str, *classes) -> types.ModuleType:
    mod = types.ModuleType(name)
    mod.imupipe_register_plugins = hookimpl(lambda register: [register(c) for c in classes])
    return mod


def test_two_plugins_with_the_same_name_name_both_distributions():
    clash = type("Scale", (Times,), {"name": "scale", "summary": "a second scale"})
    with pytest.raises(PluginConflictError) as info:
        make_registry(plugin_module("other_scale", clash))
    msg = str(info.value)
    assert "stage 'scale'" in msg
    assert "by imupipe " in msg  # the built-in distribution
    assert "test 0 (other_scale)" in msg  # the other distribution and module
    assert info.value.exit_code == 2


def test_same_name_in_different_kinds_is_fine():
    reg = load_registry(entry_points=False)
    assert reg.get("source", "csv") and reg.get("sink", "csv")


def test_builtins_and_entry_points_come_through_the_same_manager():
    reg = load_registry()
    builtin = reg.get("stage", "propagate")
    third = reg.get("stage", "accel_norm")
    assert builtin.origin.builtin and builtin.origin.distribution == "imupipe"
    assert third is not None and not third.origin.builtin
    assert third.origin.distribution == "imupipe-hello"
    assert "arduimu_v3" in reg.presets
