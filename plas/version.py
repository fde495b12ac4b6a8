"""The code version recorded in every cache key, Zarr mask attribute and model card.

``__version__`` is the release number from the package metadata; it changes only when someone
bumps it. :func:`code_version` adds a digest of the source files themselves, so any edit to the
library or the flows changes every cache key and a rerun recomputes what the code produces.
"""

from __future__ import annotations

import hashlib
from functools import cache
from importlib.metadata import PackageNotFoundError, version
from importlib.util import find_spec
from pathlib import Path

try:
    __version__ = version("plas")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

# Packages whose source decides what a run produces: the library and its Prefect flows.
SOURCE_PACKAGES = ("plas", "plas_flows")


def package_dirs() -> dict[str, Path]:
    """Package name -> the folder it is imported from (found without importing it)."""
    dirs = {}
    for name in SOURCE_PACKAGES:
        spec = find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            dirs[name] = Path(next(iter(spec.submodule_search_locations)))
    return dirs


def source_digest(dirs: dict[str, Path]) -> str:
    """SHA-256 over the package-relative path and bytes of every ``.py`` file of each package."""
    digest = hashlib.sha256()
    for name, root in sorted(dirs.items()):
        for path in sorted(root.rglob("*.py")):
            digest.update(f"{name}/{path.relative_to(root).as_posix()}\n".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


@cache
def code_version() -> str:
    """Release number plus source digest, e.g. ``0.1.0+src.3f2a9c1d0b4e``; computed once."""
    return f"{__version__}+src.{source_digest(package_dirs())[:12]}"
