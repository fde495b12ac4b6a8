"""The Zarr (v3) mask store: every dense mask and its ensemble agreement map, many writers at once.

Layout 2 (under ``<storage root>/masks.zarr``; a root that itself ends in ``.zarr`` is used
as is)::

    masks.zarr/                         root group, attrs: plas_layout (the layout written)
      <kind>/                           "propagated" (Stage One), "predicted" (Stage Two),
                                        "ground_truth" (imported dense masks)
        <survey>/                       group, attrs: labelset {codes, names, colours}
          <image_id>                    uint8 [band, y, x], one array per image (SHA-256 of the
                                        image bytes), one chunk = the whole image; attrs:
                                        complete, bands, method, parameters, labelset,
                                        code_version, written_at, height, width, plus the
                                        caller's own
            band 0 "mask"               class index, 255 = unlabelled
            band 1 "agreement"          members voting for the winning class (absent for masks
                                        without an ensemble, e.g. imported ground truth)

Why one array per image: surveys mix image sizes, and one image = one array = one chunk means
one writer per chunk, the only pattern Zarr v3 makes safe for concurrent processes, with no
shared array metadata to update. The mask and its agreement share the chunk because every zarr
node costs writes and checks of its own: a mask write takes about 7 ms of CPU (5-6 in a block
of :meth:`MaskStore.write_many`), where layout 1's group with two arrays took about 19. A
crashed write is never read as whole: the array is created marked ``complete: false`` with its
data, and only then set ``complete: true`` (the attribute file is replaced whole); readers
refuse arrays that are not complete.

Layout 1 stores (a group per image holding ``mask`` and ``agreement`` arrays) are still read,
and a rewrite of such an image replaces its group with an array.

Beside the Zarr store, a Parquet index (``<root>/catalog/mask_index/kind=<kind>/survey=<id>/``,
one small file per write or per block of writes in :meth:`MaskStore.deferred_index`, compacted
by :meth:`MaskStore.compact_index`) maps image id to its location, so DuckDB/pandas can find
masks without listing the store.

The store carries no consolidated Zarr metadata: it would sit in the root's ``zarr.json``, which
every writer parses when it opens the store, so each write would cost time in proportion to the
store's size (measured at 1,000 masks: 655 ms a write and 151 ms a lookup, against 39 and 3
without), and it goes stale at the next write. The Parquet index is the listing; open the store
in xarray or zarr with ``consolidated=False`` / ``use_consolidated=False``.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import re
import uuid
from collections.abc import Coroutine, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import zarr
import zarr.api.asynchronous
from zarr.core.sync import sync
from zarr.errors import ContainsArrayError, ContainsGroupError

from plas.labels import IGNORE
from plas.labels.labelset import LabelSet
from plas.store.parquet import CATALOG_DIR, SCHEMA_VERSION, filesystem, read_partitioned
from plas.version import code_version

LAYOUT_VERSION = "2"
BANDS = ("mask", "agreement")
KINDS = ("propagated", "predicted", "ground_truth")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

INDEX_SCHEMA = pa.schema(
    [
        pa.field("image_id", pa.string(), nullable=False),
        pa.field("location", pa.string(), nullable=False),  # group path inside masks.zarr
        pa.field("height", pa.int32(), nullable=False),
        pa.field("width", pa.int32(), nullable=False),
        pa.field("has_agreement", pa.bool_(), nullable=False),
        pa.field("method", pa.string()),
        pa.field("code_version", pa.string()),
        pa.field("written_at", pa.timestamp("us", tz="UTC"), nullable=False),
        # What the mask was computed for (image, points, settings, code), so a run finds the
        # images it must compute from the index alone; null for masks without one, for rows
        # written before the column existed, and for a rewrite in progress.
        pa.field("cache_key", pa.string()),
    ],
    metadata={"plas.table": "mask_index", "plas.schema_version": SCHEMA_VERSION},
)
_INDEX_PARTITIONS = pa.schema([("kind", pa.string()), ("survey", pa.string())])


async def _gathered(calls: list[Coroutine[Any, Any, None]]) -> list[None | BaseException]:
    """Run ``calls`` at once on zarr's event loop; each one's failure is returned, not raised."""
    return await asyncio.gather(*calls, return_exceptions=True)


@dataclass(frozen=True)
class MaskToWrite:
    """One image's mask for :meth:`MaskStore.write_many`: uint8 [H, W] class indices, the
    ensemble's agreement (uint8 [H, W] or None) and the caller's attributes."""

    image_id: str
    mask: np.ndarray
    agreement: np.ndarray | None = None
    attrs: Mapping[str, Any] | None = None


def _check_name(what: str, value: str) -> str:
    if not _NAME.match(value):
        raise ValueError(f"{what} {value!r} is not a safe store name ({_NAME.pattern})")
    return value


def labelset_attrs(labelset: LabelSet) -> dict[str, list]:
    return {
        "codes": list(labelset.codes),
        "names": list(labelset.names),
        "colours": [list(c) for c in labelset.colours],
    }


def _jsonable(value: Any) -> Any:
    """Attributes as JSON: pydantic models, label sets, paths and numpy scalars included."""
    if isinstance(value, LabelSet):
        return labelset_attrs(value)
    if hasattr(value, "model_dump"):
        return value.model_dump(mode="json")
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    json.dumps(value)  # raises TypeError naming the type when it cannot be stored
    return value


class MaskStore:
    """Read and write masks by (kind, survey, image id). Cheap to pickle: workers reopen it."""

    def __init__(self, root_uri: str | Path) -> None:
        text = str(root_uri).rstrip("/")
        if text.endswith(".zarr"):
            self.zarr_uri = text
            self.index_uri = text[: -len(".zarr")] + "_index"
        else:
            self.zarr_uri = f"{text}/masks.zarr"
            self.index_uri = f"{text}/{CATALOG_DIR}/mask_index"
        self.root_uri = text
        self._group: zarr.Group | None = None
        self._async_group: zarr.AsyncGroup | None = None
        # Survey groups this instance has already made sure of (a write need not reopen them).
        self._surveys_ready: set[tuple[str, str, str]] = set()
        # Index rows of completed writes inside deferred_index(), by (kind, survey).
        self._deferred_rows: dict[tuple[str, str], list[pa.Table]] | None = None

    def __getstate__(self) -> dict:
        return {
            **self.__dict__,
            "_group": None,
            "_async_group": None,
            "_surveys_ready": set(),
            "_deferred_rows": None,
        }

    def __repr__(self) -> str:
        return f"MaskStore({self.root_uri!r})"

    @property
    def group(self) -> zarr.Group:
        if self._group is None:
            self._group = zarr.Group(self.async_group)
            if self._group.attrs.get("plas_layout") != LAYOUT_VERSION:
                self._group.update_attributes({"plas_layout": LAYOUT_VERSION})
        return self._group

    @property
    def async_group(self) -> zarr.AsyncGroup:
        """The root group for zarr's asynchronous calls, which :meth:`write_many` gathers. They
        run on zarr's own event loop (``zarr.core.sync.sync``), where its stores keep their
        connections (an object store's session belongs to one loop)."""
        if self._async_group is None:
            self._async_group = sync(
                zarr.api.asynchronous.open_group(self.zarr_uri, mode="a", use_consolidated=False)
            )
        return self._async_group

    @staticmethod
    def location(survey: str, image_id: str, kind: str = "propagated") -> str:
        if kind not in KINDS:
            raise ValueError(f"unknown mask kind {kind!r}; expected one of {KINDS}")
        return f"{kind}/{_check_name('survey', survey)}/{_check_name('image id', image_id)}"

    def write(
        self,
        survey: str,
        image_id: str,
        mask: np.ndarray,
        agreement: np.ndarray | None,
        attrs: Mapping[str, Any] | None = None,
        *,
        kind: str = "propagated",
    ) -> str:
        """Store ``mask`` (uint8 [H, W]) and ``agreement`` (uint8 [H, W] or None) for one image;
        returns its location. Rewriting an image replaces it; one writer per image at a time."""
        (location,) = self.write_many(
            survey, [MaskToWrite(image_id, mask, agreement, attrs)], kind=kind
        )
        return location

    def write_many(
        self, survey: str, masks: Sequence[MaskToWrite], *, kind: str = "propagated"
    ) -> list[str]:
        """Store several images' masks as :meth:`write` does one; returns their locations.

        The new images' arrays are created together, in one pass through zarr's event loop:
        in blocks of 32 an imported mask cost 5.1-6.0 ms of CPU against 6.6-7.0 one at a time
        (240x320, AMD EPYC). Each image is complete on its own, so a failure (raised once the
        others are done) loses only its own mask; rewrites of stored images go one at a time."""
        prepared = [self._prepared(survey, item, kind) for item in masks]
        outcomes = sync(
            _gathered([self._create_complete(loc, bands, meta) for _, loc, bands, meta in prepared])
        )
        rows, failure = [], None
        for (image_id, location, bands, meta), outcome in zip(prepared, outcomes, strict=True):
            if isinstance(outcome, ContainsArrayError | ContainsGroupError):
                try:
                    self._rewrite(kind, survey, image_id, location, bands, meta)
                    outcome = None
                except Exception as error:  # raised once the others are done, as theirs are
                    outcome = error
            if isinstance(outcome, BaseException):
                failure = failure or outcome
                continue
            rows.append(self._index_row(image_id, location, meta, dt.datetime.now(dt.UTC)))
        if rows:
            if self._deferred_rows is None:
                self._write_index_rows(kind, survey, pa.concat_tables(rows))
            else:
                self._deferred_rows.setdefault((kind, survey), []).extend(rows)
        if failure is not None:
            raise failure
        return [location for _, location, _, _ in prepared]

    def _prepared(
        self, survey: str, item: MaskToWrite, kind: str
    ) -> tuple[str, str, np.ndarray, dict[str, Any]]:
        """(image id, location, bands uint8 [band, H, W], attributes) of one checked mask."""
        location = self.location(survey, item.image_id, kind)
        mask = np.ascontiguousarray(item.mask)
        if mask.ndim != 2 or mask.dtype != np.uint8:
            raise ValueError(f"mask must be uint8 [H, W], got {mask.dtype} {mask.shape}")
        agreement = item.agreement
        if agreement is not None:
            agreement = np.ascontiguousarray(agreement)
            if agreement.shape != mask.shape or agreement.dtype != np.uint8:
                raise ValueError(
                    f"agreement must be uint8 {mask.shape}, got {agreement.dtype} {agreement.shape}"
                )
        user = dict(_jsonable(dict(item.attrs or {})))
        height, width = mask.shape
        bands = mask[None] if agreement is None else np.stack([mask, agreement])
        meta = {
            **user,
            "method": user.get("method", "unspecified"),
            "parameters": user.get("parameters", {}),
            "code_version": code_version(),
            "written_at": dt.datetime.now(dt.UTC).isoformat(),
            "height": height,
            "width": width,
            "has_agreement": agreement is not None,
            "bands": list(BANDS[: len(bands)]),
        }
        self._ensure_survey_group(kind, survey, user.get("labelset"))
        return item.image_id, location, bands, meta

    def _rewrite(
        self, kind: str, survey: str, image_id: str, location: str, bands: np.ndarray, meta: dict
    ) -> None:
        """Replace what is stored at ``location``: until the new mask completes, the index must
        not name the old mask's key, or a run after a crash here would skip an incomplete
        image."""
        if self.group[location].attrs.get("complete") is True:
            stamp = dt.datetime.fromisoformat(meta["written_at"])
            invalid = self._index_row(image_id, location, {**meta, "cache_key": None}, stamp)
            self._write_index_rows(kind, survey, invalid)
        sync(self._create_complete(location, bands, meta, overwrite=True))

    @contextlib.contextmanager
    def deferred_index(self) -> Iterator[MaskStore]:
        """Inside, the index rows of completed writes wait, and leave as one Parquet file per
        kind and survey at the end, also when the block raises: a file per mask cost about
        1.2 ms of CPU, and a request on object storage. A crash inside loses rows, never masks:
        an image without its row is simply computed again by the next run, as if unwritten."""
        if self._deferred_rows is not None:  # already deferring: the outer block writes them
            yield self
            return
        self._deferred_rows = {}
        try:
            yield self
        finally:
            deferred, self._deferred_rows = self._deferred_rows, None
            for (kind, survey), rows in deferred.items():
                self._write_index_rows(kind, survey, pa.concat_tables(rows))

    async def _create_complete(
        self, path: str, bands: np.ndarray, meta: dict, *, overwrite: bool = False
    ) -> None:
        """The image's array with its data, marked incomplete, then complete; ``overwrite``
        replaces whatever is at ``path`` (an earlier array, or a layout 1 group). Every chunk
        is written, even one that equals the fill value: that spares zarr a comparison of the
        whole mask, and a mask of nothing but unlabelled pixels reads the same either way."""
        array = await self.async_group.create_array(
            path,
            data=bands,
            chunks=bands.shape,
            fill_value=IGNORE,
            dimension_names=("band", "y", "x"),
            attributes={**meta, "complete": False},
            overwrite=overwrite,
            config={"write_empty_chunks": True},
        )
        await array.update_attributes({"complete": True})

    def _require_group(self, path: str) -> zarr.Group:
        """Open or create a group; another process creating it at the same moment is fine."""
        for _ in range(5):
            try:
                return self.group.require_group(path)
            except ContainsGroupError:
                continue
        return self.group[path]  # type: ignore[return-value]

    def prepare(self, survey: str, labelset: LabelSet | None, *, kind: str = "propagated") -> None:
        """Create the store and the survey's group once, before many writers start: two
        processes that both find no store and create it race (on S3 one of them fails with
        ContainsGroupError), while opening an existing store is safe. Rewriting the root's
        attributes also drops the consolidated metadata that earlier versions left there (see
        the module docstring)."""
        self.group.update_attributes({"plas_layout": LAYOUT_VERSION})
        self._ensure_survey_group(
            kind, _check_name("survey", survey), None if labelset is None else _jsonable(labelset)
        )

    def _ensure_survey_group(self, kind: str, survey: str, labelset: Any) -> None:
        ready = (kind, survey, json.dumps(labelset, sort_keys=True))
        if ready in self._surveys_ready:
            return
        group = self._require_group(f"{kind}/{survey}")
        if labelset is not None and group.attrs.get("labelset") != labelset:
            group.update_attributes({"labelset": labelset})
        self._surveys_ready.add(ready)

    @staticmethod
    def _index_row(image_id: str, location: str, meta: dict, written_at) -> pa.Table:
        return pa.table(
            {
                "image_id": [image_id],
                "location": [location],
                "height": [meta["height"]],
                "width": [meta["width"]],
                "has_agreement": [meta["has_agreement"]],
                "method": [str(meta["method"])],
                "code_version": [code_version()],
                "written_at": [written_at],
                "cache_key": [meta.get("cache_key")],
            },
            schema=INDEX_SCHEMA,
        )

    def _write_index_rows(self, kind: str, survey: str, rows: pa.Table) -> None:
        """One new index file for ``rows``, named after its first image."""
        fs, base = filesystem(self.index_uri)
        folder = f"{base}/kind={kind}/survey={survey}"
        fs.create_dir(folder, recursive=True)
        token = uuid.uuid4().hex
        temporary = f"{folder}/.tmp-{token}.parquet"
        pq.write_table(rows, temporary, filesystem=fs)
        fs.move(temporary, f"{folder}/{rows['image_id'][0].as_py()}-{token}.parquet")

    def _image_node(self, survey: str, image_id: str, kind: str) -> zarr.Array | zarr.Group | None:
        """The image's complete array (or layout 1 group), else None."""
        location = self.location(survey, image_id, kind)
        try:
            node = self.group[location]
        except KeyError:
            return None
        return node if node.attrs.get("complete") is True else None

    def has(self, survey: str, image_id: str, *, kind: str = "propagated") -> bool:
        """True only for a completely written mask."""
        return self._image_node(survey, image_id, kind) is not None

    def read(
        self, survey: str, image_id: str, *, kind: str = "propagated", agreement: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(mask uint8 [H, W], agreement uint8 [H, W] or None: also None when not asked for);
        KeyError when not complete."""
        node = self._image_node(survey, image_id, kind)
        if node is None:
            raise KeyError(
                f"no complete {kind} mask for image {image_id} of survey {survey} "
                f"in {self.zarr_uri}"
            )
        if isinstance(node, zarr.Group):  # layout 1
            mask = np.asarray(node["mask"][...])
            stored = agreement and node.attrs.get("has_agreement") is not False
            if stored and "agreement" in node:
                return mask, np.asarray(node["agreement"][...])
            return mask, None
        bands = np.asarray(node[...])
        return bands[0], (bands[1] if agreement and len(bands) > 1 else None)

    def scored_pairs(
        self, survey: str, image_ids: Iterable[str]
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(propagated mask, ground-truth mask) of each image that has both complete, one pair
        in memory at a time."""
        for image_id in image_ids:
            try:
                propagated, _ = self.read(survey, image_id, agreement=False)
                truth, _ = self.read(survey, image_id, kind="ground_truth", agreement=False)
            except KeyError:
                continue
            yield propagated, truth

    def attrs(self, survey: str, image_id: str, *, kind: str = "propagated") -> dict[str, Any]:
        node = self._image_node(survey, image_id, kind)
        if node is None:
            raise KeyError(f"no complete {kind} mask for image {image_id} of survey {survey}")
        return dict(node.attrs)

    def index(self, *, kind: str | None = None, survey: str | None = None) -> pd.DataFrame:
        """``image_id, location, height, width, has_agreement, method, code_version,
        written_at, cache_key, kind, survey``: the latest write of every mask."""
        fs, base = filesystem(self.index_uri)
        frame = read_partitioned(
            fs, base, INDEX_SCHEMA, _INDEX_PARTITIONS, {"kind": kind, "survey": survey}
        )
        frame = frame.sort_values("written_at").drop_duplicates(
            ["kind", "survey", "image_id"], keep="last"
        )
        return frame.sort_values(["kind", "survey", "image_id"]).reset_index(drop=True)

    def compact_index(self) -> None:
        """End of a run: compact the per-write index files into one file per kind and survey."""
        fs, base = filesystem(self.index_uri)
        if fs.get_file_info(base).type != pafs.FileType.Directory:
            return
        for kind_dir in fs.get_file_info(pafs.FileSelector(base)):
            if kind_dir.type != pafs.FileType.Directory:
                continue
            for survey_dir in fs.get_file_info(pafs.FileSelector(kind_dir.path)):
                if survey_dir.type == pafs.FileType.Directory:
                    self._compact(fs, survey_dir.path)

    @staticmethod
    def _compact(fs: pafs.FileSystem, folder: str) -> None:
        parts = [
            f.path
            for f in fs.get_file_info(pafs.FileSelector(folder))
            if f.type == pafs.FileType.File and not f.base_name.startswith((".", "_"))
        ]
        if len(parts) <= 1:
            return
        table = ds.dataset(parts, schema=INDEX_SCHEMA, format="parquet", filesystem=fs).to_table()
        frame = table.to_pandas().sort_values("written_at")
        frame = frame.drop_duplicates("image_id", keep="last")
        compacted = pa.Table.from_pandas(frame, schema=INDEX_SCHEMA, preserve_index=False)
        token = uuid.uuid4().hex
        temporary = f"{folder}/.tmp-{token}.parquet"
        pq.write_table(compacted, temporary, filesystem=fs)
        fs.move(temporary, f"{folder}/compacted-{token}.parquet")
        for path in parts:
            fs.delete_file(path)
