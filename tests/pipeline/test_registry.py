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


# --------------------------------------------------------------- plugin loading that tells


def test_a_misspelt_hook_is_an_error_naming_the_plugin_and_the_hook():
    from imupipe.errors import PluginLoadError

    mod = types.ModuleType("typo_plugin")
    mod.imupipe_register_plugin = hookimpl(lambda register: None)  # the 's' is missing
    with pytest.raises(PluginLoadError) as info:
        make_registry(mod)
    msg = str(info.value)
    assert "typo_plugin" in msg
    assert "unknown hook 'imupipe_register_plugin'" in msg
    assert "did you mean 'imupipe_register_plugins'" in msg
    assert info.value.exit_code == 2


def test_builtins_are_an_explicit_list_covering_every_plugin_module():
    import importlib
    import pkgutil

    import imupipe.plugins as builtins
    from imupipe.registry import BUILTIN_MODULES

    with_hooks = set()
    for info in pkgutil.iter_modules(builtins.__path__):
        module = importlib.import_module(f"imupipe.plugins.{info.name}")
        if any(name.startswith("imupipe_") for name in vars(module)):
            with_hooks.add(module.__name__)
    assert with_hooks == set(BUILTIN_MODULES)


@pytest.mark.parametrize("value", ["imupipe-hello", "IMUPIPE-HELLO", "*", "all", "x, imupipe-hello"])
def test_disable_plugins_env_skips_a_distribution(monkeypatch, value):
    from imupipe.registry import build_registry, make_plugin_manager

    monkeypatch.setenv("IMUPIPE_DISABLE_PLUGINS", value)
    reg = build_registry(*make_plugin_manager())
    assert reg.get("stage", "accel_norm") is None  # imupipe-hello's stage
    assert reg.get("stage", "propagate") is not None  # built-ins are never disabled


def test_disable_plugins_env_leaves_other_distributions(monkeypatch):
    from imupipe.registry import build_registry, make_plugin_manager

    monkeypatch.setenv("IMUPIPE_DISABLE_PLUGINS", "some-other-dist")
    reg = build_registry(*make_plugin_manager())
    assert reg.get("stage", "accel_norm") is not None


LOCAL_PLUGIN = '''
from imupipe.api import Params, Stage, hookimpl


class Double(Stage):
    name = "double_accel"
    summary = "doubles accel (a graph-local plugin)"
    Params = Params

    def output_schema(self, schema):
        return schema

    def process(self, batch):
        return batch.with_columns({"accel": batch["accel"] * 2})


@hookimpl
def imupipe_register_plugins(register):
    register(Double)
'''

LOCAL_GRAPH = """
imupipe: 1
plugins: [local_stages.py]
sources: {imu: {plugin: memory, data: d}}
stages: {x2: {plugin: double_accel, inputs: [imu]}}
sinks: {out: {plugin: memory, inputs: [x2]}}
"""


def test_a_graph_local_plugin_file_runs_like_an_installed_one(tmp_path):
    from imupipe.testing import make_batch, run_yaml

    (tmp_path / "local_stages.py").write_text(LOCAL_PLUGIN)
    b = make_batch(50)
    out = run_yaml(LOCAL_GRAPH, tmp_path, data={"d": b}).output("out")
    assert (out["accel"] == 2 * b["accel"]).all()


def test_a_broken_graph_local_plugin_is_a_positioned_graph_error(tmp_path):
    from imupipe.errors import GraphError
    from imupipe.testing import build_yaml, make_batch

    (tmp_path / "local_stages.py").write_text("def broken(:\n")
    with pytest.raises(GraphError) as info:
        build_yaml(LOCAL_GRAPH, tmp_path, data={"d": make_batch(5)})
    msg = str(info.value)
    assert "graph.yaml:3:11:" in msg and "failed to import" in msg


def test_a_graph_local_plugin_cannot_shadow_an_installed_one(tmp_path):
    from imupipe.errors import GraphError
    from imupipe.testing import build_yaml, make_batch

    (tmp_path / "local_stages.py").write_text(LOCAL_PLUGIN.replace("double_accel", "scale"))
    with pytest.raises(GraphError) as info:
        build_yaml(LOCAL_GRAPH, tmp_path, data={"d": make_batch(5)})
    assert "stage 'scale' is already registered by imupipe" in str(info.value)


def test_a_missing_graph_local_plugin_file_is_reported(tmp_path):
    from imupipe.errors import GraphError
    from imupipe.testing import build_yaml

    with pytest.raises(GraphError) as info:
        build_yaml(LOCAL_GRAPH, tmp_path)
    assert "graph.yaml:3:11: plugin file not found" in str(info.value)


def test_the_builtin_table_is_what_the_modules_register():
    """BUILTIN_PLUGINS (read without importing the modules) says what each built-in
    module's hook registers: kind, name, module and summary."""
    import importlib

    from imupipe.registry import BUILTIN_MODULES, BUILTIN_PLUGINS, BUILTIN_PRESET_MODULES, _kind_of

    registered = set()
    presets = set()
    for name in BUILTIN_MODULES:
        module = importlib.import_module(name)
        if hasattr(module, "imupipe_register_presets"):
            presets.add(name)
        hook = getattr(module, "imupipe_register_plugins", None)
        if hook is not None:
            got: list = []
            hook(register=got.append)
            registered |= {(_kind_of(c), c.name, name, c.summary) for c in got}
    assert set(BUILTIN_PLUGINS) == registered
    assert presets == set(BUILTIN_PRESET_MODULES)


def test_a_builtin_plugin_is_imported_on_first_use_only():
    code = (
        "import sys\n"
        "from imupipe.registry import load_registry\n"
        "reg = load_registry()\n"
        "names = [p.name for p in reg.all()] and [p.summary for p in reg.all()]\n"
        "assert 'imupipe.plugins.mcapfile' not in sys.modules\n"
        "assert reg.get('source', 'mcap').cls.name == 'mcap'\n"
        "assert 'imupipe.plugins.mcapfile' in sys.modules\n"
        "assert 'imupipe.plugins.rosbag' not in sys.modules\n"
    )
    import subprocess
    import sys

    subprocess.run([sys.executable, "-c", code], check=True)
