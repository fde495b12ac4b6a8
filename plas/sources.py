"""Read the bytes or text behind a local path, an fsspec URL, or bytes already in memory.

Every reader in plas.labels and plas.images takes its input through here, so each of them accepts
the same kinds of source (a file in a folder, ``s3://...``, a member already read from an archive).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import BinaryIO

import fsspec

Source = str | Path | bytes | BinaryIO


def read_bytes(source: Source) -> bytes:
    """All bytes of ``source``; file-like objects are read from their current position."""
    if isinstance(source, bytes | bytearray | memoryview):
        return bytes(source)
    if hasattr(source, "read"):
        return source.read()  # type: ignore[union-attr]
    with fsspec.open(str(source), "rb") as handle:
        return handle.read()


def read_text(source: Source) -> str:
    """Text of ``source``: UTF-8 (a spreadsheet's byte-order mark dropped), else Windows-1252,
    the two encodings CSV exports from survey software come in."""
    data = read_bytes(source)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("cp1252", errors="replace")


def text_stream(source: Source) -> io.StringIO:
    """A text stream over ``source`` for CSV parsers."""
    return io.StringIO(read_text(source))


def describe(source: Source, name: str = "") -> str:
    """A short name of ``source`` for error messages."""
    if name:
        return name
    if isinstance(source, bytes | bytearray | memoryview):
        return "<bytes>"
    if hasattr(source, "read"):
        return str(getattr(source, "name", "<stream>"))
    return str(source)
