"""The built-in plugins.

Every module listed in :data:`imupipe.registry.BUILTIN_MODULES` is a plugin module: it
implements the same hooks (``imupipe_register_plugins``, ``imupipe_register_presets``)
that a third-party plugin does. The registry knows their plugins from
:data:`imupipe.registry.BUILTIN_PLUGINS` and imports a module when one of its plugins is
first used (start-up, issue #17). Modules starting with ``_`` are helpers shared by
several plugins.
"""
