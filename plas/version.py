"""Single source of the code version recorded in caches, Zarr attributes and model cards."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("plas")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
