"""Stream the files of a survey source (a folder, .zip, .tar, .tar.gz; local or fsspec URL)
one member at a time, without unpacking the archive anywhere.

Hostile members never get read: absolute paths, ``..`` components, links, devices and members
larger than a limit come back as :class:`~plas.quarantine.Rejection` instead of a member. Each
member carries an fsspec URL (``zip://name::archive``) that reads it back later.
"""

from __future__ import annotations

import os
import stat
import tarfile
import zipfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import fsspec

from plas.quarantine import Rejection
from plas.store.outputs import is_remote

_SKIPPED_PARTS = ("__MACOSX",)


class ArchiveError(OSError):
    """A folder or archive that cannot be read any further (corrupt or cut short)."""


@dataclass(frozen=True)
class Member:
    """One regular file of a survey source: its safe relative ``name``, bytes and URL."""

    name: str
    data: bytes
    uri: str


def source_kind(uri: str) -> str:
    """'zip', 'tar' or 'folder' from the source's name."""
    lowered = uri.lower().rstrip("/")
    if lowered.endswith(".zip"):
        return "zip"
    if lowered.endswith((".tar", ".tar.gz", ".tgz", ".tar.bz2", ".tar.xz")):
        return "tar"
    return "folder"


def unsafe_name(name: str) -> str | None:
    """Why an archive member name must not be used, or None when it is a safe relative path."""
    if not name:
        return "empty member name"
    if name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        return f"absolute path {name!r}"
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if ".." in parts:
        return f"path escapes the archive ('..') in {name!r}"
    if any(ord(c) < 32 for c in name):
        return f"control character in member name {name!r}"
    return None


def _ignored(name: str) -> bool:
    parts = PurePosixPath(name).parts
    return any((p.startswith(".") and p not in (".", "..")) or p in _SKIPPED_PARTS for p in parts)


def iter_members(
    uri: str, *, max_bytes: int = 1 << 30, suffixes: tuple[str, ...] | None = None
) -> Iterator[Member | Rejection]:
    """Every regular file of ``uri`` whose name ends with one of ``suffixes`` (all when None),
    in a stable order for folders and zips and archive order for tars. Hidden files and
    ``__MACOSX`` are skipped silently; unsafe members are yielded as Rejections."""

    def wanted(name: str) -> bool:
        return not _ignored(name) and (suffixes is None or name.lower().endswith(suffixes))

    kind = source_kind(uri)
    try:
        if kind == "zip":
            yield from _zip_members(uri, max_bytes, wanted)
        elif kind == "tar":
            yield from _tar_members(uri, max_bytes, wanted)
        else:
            yield from _folder_members(uri, max_bytes, wanted)
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, zlib.error) as error:
        raise ArchiveError(f"{uri}: unreadable {kind} ({error})") from None


def _too_big(uri: str, name: str, size: int, max_bytes: int) -> Rejection | None:
    if size > max_bytes:
        return Rejection(uri, name, None, f"member of {size:,} bytes exceeds limit {max_bytes:,}")
    return None


Wanted = Callable[[str], bool]


def _zip_members(uri: str, max_bytes: int, wanted: Wanted) -> Iterator[Member | Rejection]:
    with fsspec.open(uri, "rb") as handle, zipfile.ZipFile(handle) as archive:
        for info in sorted(archive.infolist(), key=lambda i: i.filename):
            name = info.filename
            if info.is_dir() or _ignored(name):
                continue
            why = unsafe_name(name)
            mode = info.external_attr >> 16
            if why is None and stat.S_ISLNK(mode):
                why = "symbolic link in archive"
            elif why is None and mode and not stat.S_ISREG(mode) and stat.S_IFMT(mode):
                why = "device or special file in archive"
            if why is None and not wanted(name):
                continue
            if why is None:
                too_big = _too_big(uri, name, info.file_size, max_bytes)
                if too_big:
                    yield too_big
                    continue
                try:
                    with archive.open(info) as member:
                        data = member.read(max_bytes + 1)
                except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError) as error:
                    why = f"unreadable archive member ({error})"
                else:
                    if len(data) > max_bytes:
                        why = f"member decompresses past limit {max_bytes:,} bytes"
                    else:
                        yield Member(name, data, f"zip://{name}::{uri}")
                        continue
            yield Rejection(uri, name, None, why)


def _tar_members(uri: str, max_bytes: int, wanted: Wanted) -> Iterator[Member | Rejection]:
    with fsspec.open(uri, "rb") as handle, tarfile.open(fileobj=handle, mode="r|*") as archive:
        for info in archive:
            name = info.name
            if info.isdir() or _ignored(name):
                continue
            why = unsafe_name(name)
            if why is None and (info.issym() or info.islnk()):
                why = f"link in archive (to {info.linkname!r})"
            elif why is None and not info.isfile():
                why = "device or special file in archive"
            elif why is None and info.size > max_bytes:
                why = f"member of {info.size:,} bytes exceeds limit {max_bytes:,}"
            if why is None and not wanted(name):
                continue
            if why is None:
                extracted = archive.extractfile(info)
                try:
                    data = extracted.read() if extracted else b""
                except (tarfile.TarError, OSError, EOFError) as error:
                    yield Rejection(uri, name, None, f"unreadable archive member ({error})")
                    return
                yield Member(name, data, f"tar://{name}::{uri}")
                continue
            yield Rejection(uri, name, None, why)


def _folder_members(uri: str, max_bytes: int, wanted: Wanted) -> Iterator[Member | Rejection]:
    if not is_remote(uri):
        yield from _local_folder_members(Path(uri.removeprefix("file://")), max_bytes, wanted)
        return
    fs, base = fsspec.core.url_to_fs(uri)
    protocol = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
    for path, info in sorted(fs.find(base, detail=True).items()):
        name = PurePosixPath(path).relative_to(PurePosixPath(base)).as_posix()
        if info.get("type") != "file" or not wanted(name):
            continue
        too_big = _too_big(uri, name, int(info.get("size") or 0), max_bytes)
        if too_big:
            yield too_big
            continue
        yield Member(name, fs.cat_file(path), f"{protocol}://{path}")


def _local_folder_members(
    base: Path, max_bytes: int, wanted: Wanted
) -> Iterator[Member | Rejection]:
    if not base.is_dir():
        raise FileNotFoundError(f"no such image folder: {base}")
    uri = str(base)
    for folder, dirs, files in os.walk(base, followlinks=False):
        for linked in [d for d in dirs if (Path(folder) / d).is_symlink()]:
            dirs.remove(linked)
            name = (Path(folder) / linked).relative_to(base).as_posix()
            yield Rejection(uri, name, None, "symbolic link in the image folder")
        dirs[:] = sorted(d for d in dirs if not _ignored(d))
        for file_name in sorted(files):
            path = Path(folder) / file_name
            name = path.relative_to(base).as_posix()
            if _ignored(name):
                continue
            info = path.lstat()
            if stat.S_ISLNK(info.st_mode):
                yield Rejection(uri, name, None, "symbolic link in the image folder")
                continue
            if not stat.S_ISREG(info.st_mode):
                yield Rejection(uri, name, None, "device or special file in the image folder")
                continue
            if not wanted(name):
                continue
            too_big = _too_big(uri, name, info.st_size, max_bytes)
            if too_big:
                yield too_big
                continue
            yield Member(name, path.read_bytes(), str(path))
