"""The built-in plugins.

Every module listed in :data:`BUILTIN_MODULES` is a plugin module: it implements the
same hooks (``imupipe_register_plugins``, ``imupipe_register_presets``) that a
third-party plugin does, and the registry registers each of them like an entry point.
The list is explicit (as tox 4 lists its built-ins) so that helper modules need no
naming convention and a new built-in is one reviewed line.
"""

from __future__ import annotations

BUILTIN_MODULES: tuple[str, ...] = (
    "imupipe.plugins.calibration",
    "imupipe.plugins.console",
    "imupipe.plugins.csvfile",
    "imupipe.plugins.declination",
    "imupipe.plugins.evaluate",
    "imupipe.plugins.mcapfile",
    "imupipe.plugins.orientation",
    "imupipe.plugins.peers",
    "imupipe.plugins.plot",
    "imupipe.plugins.presets",
    "imupipe.plugins.rosbag",
    "imupipe.plugins.serialport",
    "imupipe.plugins.trim",
)
