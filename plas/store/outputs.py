"""Output folders under the storage root, local or in an object store (S3, GCS, ... via fsspec).

Models, checkpoints, model cards, evaluation reports, encoder weights and benchmark tables are
written by libraries that need local files (torch, matplotlib, pandas). An :class:`OutputFolder`
gives them one: for a local URI it is the folder itself; for a remote one it is a local cache
folder keyed by the remote URI, and :meth:`OutputFolder.publish` copies finished files to the
remote folder. An object store's PUT is whole or nothing, so a killed run never leaves a
half-written object; a local target is written beside itself and renamed. :meth:`fetch` brings a
remote file (the last checkpoint of an interrupted run, a model to evaluate) into the cache,
again only when the remote copy differs from the cached one (size and ETag or mtime).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import fsspec

from plas.cache_keys import stable_hash

CACHE_ENV = "PLAS_CACHE_DIR"


def is_remote(uri: str | Path) -> bool:
    """The one rule for "read this through fsspec": a URL, but not a ``file://`` one."""
    text = str(uri)
    return "://" in text and not text.startswith("file://")


def join(uri: str | Path, *parts: str) -> str:
    """``uri/part/...`` for a local path or a URL alike."""
    return "/".join([str(uri).rstrip("/"), *(p.strip("/") for p in parts)])


def cache_root() -> Path:
    """Where remote outputs are cached locally (``PLAS_CACHE_DIR``, else ~/.cache/plas)."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "plas").expanduser()


class OutputFolder:
    """A folder of outputs at ``uri``, written and read through a local folder (see module)."""

    def __init__(self, uri: str | Path) -> None:
        self.uri = str(uri).rstrip("/")
        if is_remote(self.uri):
            self.fs, self.path = fsspec.core.url_to_fs(self.uri)
            self.local = cache_root() / "outputs" / stable_hash(self.uri)[:24]
        else:
            self.fs, self.path = None, self.uri.removeprefix("file://")
            self.local = Path(self.path).expanduser()
        self.local.mkdir(parents=True, exist_ok=True)

    def __repr__(self) -> str:
        return f"OutputFolder({self.uri!r})"

    def uri_of(self, name: str) -> str:
        return join(self.uri, name)

    def local_path(self, name: str) -> Path:
        return self.local / name

    def publish(self, names: Iterable[str]) -> list[str]:
        """Copy the named local files (paths relative to the folder) to the remote folder, in
        the order given; returns their URIs. Nothing to do for a local folder."""
        uris = []
        for name in names:
            if self.fs is not None:
                self.fs.put_file(str(self.local / name), f"{self.path}/{name}")
                self._remember(name)
            uris.append(self.uri_of(name))
        return uris

    def fetch(self, name: str) -> Path | None:
        """The local path of ``name``, brought from the remote folder when it differs from the
        cached copy; None when the folder holds no such file."""
        local = self.local / name
        if self.fs is None:
            return local if local.is_file() else None
        remote = f"{self.path}/{name}"
        self.fs.invalidate_cache(remote)  # another process may have replaced it since
        try:
            info = self.fs.info(remote)
        except FileNotFoundError:
            return None
        if not local.is_file() or self._stamp(name) != _identity(info):
            local.parent.mkdir(parents=True, exist_ok=True)
            handle, partial = tempfile.mkstemp(dir=local.parent, prefix=f".{local.name}.")
            os.close(handle)
            try:
                self.fs.get_file(remote, partial)
                os.replace(partial, local)
            finally:
                Path(partial).unlink(missing_ok=True)
            self._write_stamp(name, _identity(info))
        return local

    def _remember(self, name: str) -> None:
        self._write_stamp(name, _identity(self.fs.info(f"{self.path}/{name}")))

    def _stamp_path(self, name: str) -> Path:
        return self.local / ".remote" / f"{name}.json"

    def _stamp(self, name: str) -> Any:
        path = self._stamp_path(name)
        return json.loads(path.read_text()) if path.is_file() else None

    def _write_stamp(self, name: str, identity: dict[str, Any]) -> None:
        path = self._stamp_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(identity))


def split_file_uri(uri: str | Path) -> tuple[str, str]:
    """``(folder URI, file name)`` of a file's local path or URL."""
    text = str(uri)
    if is_remote(text):
        folder, _, name = text.rpartition("/")
        return folder, name
    path = Path(text.removeprefix("file://")).expanduser()
    return str(path.parent), path.name


def local_file(uri: str | Path) -> Path:
    """A local path for reading ``uri`` (a remote file is cached by :class:`OutputFolder`)."""
    if not is_remote(uri):
        return Path(str(uri).removeprefix("file://")).expanduser()
    folder, name = split_file_uri(uri)
    path = OutputFolder(folder).fetch(name)
    if path is None:
        raise FileNotFoundError(str(uri))
    return path


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file, local or at a URL (a remote one is read through the local cache)."""
    digest = hashlib.sha256()
    with open(local_file(path), "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _identity(info: dict[str, Any]) -> dict[str, Any]:
    """What tells two versions of a remote file apart without reading it."""
    keys = ("size", "ETag", "etag", "LastModified", "mtime", "md5Hash")
    return {key: str(info[key]) for key in keys if key in info}
