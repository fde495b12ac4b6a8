"""Rejected input items: what was refused, where it came from, and why.

Bad input never stops a batch; each refused item becomes a :class:`Rejection` that ingest stores
in the ``quarantine`` table and the CLI summarises.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Rejection:
    """One refused item: ``source`` (file or archive URI), ``item`` (member / image name),
    ``row`` (1-based line in a text file, header = line 1; None for whole items), ``reason``."""

    source: str
    item: str
    row: int | None
    reason: str

    def __str__(self) -> str:
        where = f"{self.source}[{self.item}]"
        if self.row is not None:
            where += f" row {self.row}"
        return f"{where}: {self.reason}"
