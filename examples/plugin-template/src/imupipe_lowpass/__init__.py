"""imupipe-lowpass: a first-order low-pass stage for imupipe (the plugin template)."""

__version__ = "0.1.0"
