"""imupipe: IMU data pipelines and IMU log tooling."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("imupipe")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"
