"""The `plas` command line.

Each area owns one module here that adds its sub-commands (``register(subparsers)``). Commands
that need the orchestration layer (``plas run``) come from the ``flows`` package through the
``plas.commands`` entry-point group, so this library never imports Prefect.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from importlib.metadata import entry_points

from plas.version import __version__

# Modules inside plas/cli that contribute sub-commands, in the order `plas --help` lists them.
_LIBRARY_COMMAND_MODULES = ("engine", "data", "segment", "encoder", "report")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="plas",
        description="Sparse coral-reef point labels to dense masks and trained segmenters.",
    )
    parser.add_argument("--version", action="version", version=f"plas {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _LIBRARY_COMMAND_MODULES:
        module = importlib.import_module(f"plas.cli.{name}")
        module.register(subparsers)
    for entry in entry_points(group="plas.commands"):
        entry.load()(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse arguments and run the chosen command; its return value is the exit code."""
    args = build_parser().parse_args(argv)
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
