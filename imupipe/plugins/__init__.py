"""The built-in plugins.

Every module listed in :data:`imupipe.registry.BUILTIN_MODULES` is a plugin module: it
implements the same hooks (``imupipe_register_plugins``, ``imupipe_register_presets``)
that a third-party plugin does, and the registry registers each of them like an entry
point. Modules starting with ``_`` are helpers shared by several plugins.
"""
