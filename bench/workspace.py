"""A scratch folder for a benchmark that runs the flows: Prefect gets its own home in it and
reports nothing (the machine may be offline), and the folder goes when the benchmark exits.

Importing this module also puts this checkout first on ``sys.path``, so a benchmark run from a
git worktree measures that worktree's ``plas``."""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def offline_workspace(prefix: str) -> Path:
    """A new temporary folder, removed at exit, holding ``PREFECT_HOME`` unless one is set."""
    work = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, work, ignore_errors=True)
    os.environ.setdefault("PREFECT_HOME", str(work / "prefect"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    return work
