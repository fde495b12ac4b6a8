"""Parquet catalogues of every ingested image, point, label set and rejected item.

Layout under the storage root (hive-partitioned by survey, so DuckDB/pandas/pyarrow can read
``catalog/points`` as one table and prune by survey)::

    catalog/images/survey=<id>/part-<time>-<uuid>.parquet
    catalog/points/survey=<id>/part-...parquet
    catalog/labelsets/survey=<id>/labelset.parquet      (replaced on each ingest)
    catalog/quarantine/survey=<id>/part-...parquet
    catalog/estimates/survey=<id>/estimate.parquet      (replaced by each ``auto`` choice)

Every file carries an explicit schema with ``plas.table`` and ``plas.schema_version`` in its
metadata. Readers read every part against the table's current schema, so a column that a table
has dropped since an older part was written is left out of what they return (and a nullable
column it has gained reads as null): a store written by older code reads as is. Files are
written under a dot-name and then renamed, so readers (which skip dot-files) never see a
half-written part. Appends only ever add parts; ingest decides what is new.
"""

from __future__ import annotations

import datetime as dt
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path

import fsspec
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from plas.labels.labelset import LabelSet
from plas.quarantine import Rejection
from plas.store.outputs import is_remote

SCHEMA_VERSION = "1"
CATALOG_DIR = "catalog"

_LABEL = pa.dictionary(pa.int16(), pa.string())
_TIME = pa.timestamp("us", tz="UTC")


def _schema(table: str, fields: list[pa.Field], version: str = SCHEMA_VERSION) -> pa.Schema:
    return pa.schema(fields, metadata={"plas.table": table, "plas.schema_version": version})


IMAGES_SCHEMA = _schema(
    "images",
    [
        pa.field("image_id", pa.string(), nullable=False),  # SHA-256 hex of the file's bytes
        pa.field("name", pa.string(), nullable=False),  # member name inside the survey source
        pa.field("uri", pa.string(), nullable=False),  # fsspec URL that reads the bytes back
        pa.field("width", pa.int32(), nullable=False),
        pa.field("height", pa.int32(), nullable=False),
        pa.field("bytes", pa.int64(), nullable=False),
        pa.field("source", pa.string()),  # the folder / archive it came from
        pa.field("source_photo", pa.string()),  # split key: tiles of one photo share it
        pa.field("site", pa.string()),
        pa.field("date", pa.date32()),
        pa.field("depth_m", pa.float64()),
        pa.field("mask_uri", pa.string()),  # dense ground-truth mask file, when the survey has one
        pa.field("ingested_at", _TIME),
    ],
)
POINTS_SCHEMA = _schema(
    "points",
    [
        pa.field("image_id", pa.string(), nullable=False),
        pa.field("row", pa.int32(), nullable=False),
        pa.field("column", pa.int32(), nullable=False),
        pa.field("label_code", _LABEL, nullable=False),
        pa.field("class_index", pa.int32(), nullable=False),
        pa.field("annotator", pa.string()),
        pa.field("date", pa.string()),
        pa.field("origin", _LABEL),  # "annotated" (a point file) or "sampled" (from a dense mask)
    ],
)
LABELSETS_SCHEMA = _schema(
    "labelsets",
    [
        pa.field("class_index", pa.int32(), nullable=False),
        pa.field("code", pa.string(), nullable=False),
        pa.field("name", pa.string(), nullable=False),
        pa.field("red", pa.uint8(), nullable=False),
        pa.field("green", pa.uint8(), nullable=False),
        pa.field("blue", pa.uint8(), nullable=False),
    ],
)
QUARANTINE_SCHEMA = _schema(
    "quarantine",
    [
        pa.field("source", pa.string(), nullable=False),
        pa.field("item", pa.string(), nullable=False),
        pa.field("row", pa.int32()),
        pa.field("reason", pa.string(), nullable=False),
        pa.field("recorded_at", _TIME),
    ],
)
# What ``unlabelled_rule: auto`` chose for a survey and the accuracy its masks can expect
# (plas.engine.auto): one row per survey, replaced by each run that chooses. Version 2 dropped
# version 1's thinned score (thinned_per_image, accuracy_thinned, recall_thinned), which auto no
# longer measures; a version 1 part reads without them until a run replaces it.
ESTIMATES_SCHEMA = _schema(
    "estimates",
    [
        pa.field("settings_key", pa.string(), nullable=False),  # the choice's cache key
        pa.field("rule", pa.string(), nullable=False),
        pa.field("conflict_factor", pa.float64(), nullable=False),
        pa.field("images", pa.int32(), nullable=False),  # sampled images
        pa.field("held_out_points", pa.int32(), nullable=False),
        pa.field("points_per_image", pa.float64(), nullable=False),  # the density estimated at
        pa.field("given_per_image", pa.float64(), nullable=False),
        pa.field("accuracy_given", pa.float64(), nullable=False),  # fair: nested, held-out points
        pa.field("recall_given", pa.float64(), nullable=False),
        pa.field("accuracy_chosen", pa.float64()),  # the winner's own score: optimistic
        pa.field("recall_chosen", pa.float64()),
        pa.field("estimated_accuracy", pa.float64(), nullable=False),  # at points_per_image
        pa.field("estimated_class_recall", pa.float64(), nullable=False),
        pa.field("accuracy_se", pa.float64(), nullable=False),  # of the estimate, by image
        pa.field("recorded_at", _TIME),
    ],
    version="2",
)
SCHEMAS = {
    "images": IMAGES_SCHEMA,
    "points": POINTS_SCHEMA,
    "labelsets": LABELSETS_SCHEMA,
    "quarantine": QUARANTINE_SCHEMA,
    "estimates": ESTIMATES_SCHEMA,
}


def filesystem(root: str | Path) -> tuple[pafs.FileSystem, str]:
    """A pyarrow filesystem and the path of ``root`` on it (local paths use pyarrow's own)."""
    text = str(root)
    if not is_remote(text):
        local = text.removeprefix("file://")
        return pafs.LocalFileSystem(), str(Path(local).expanduser().resolve())
    fs, path = fsspec.core.url_to_fs(text)
    return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path


def table_dir(
    root: str | Path, table: str, survey: str | None = None
) -> tuple[pafs.FileSystem, str]:
    fs, base = filesystem(root)
    path = f"{base}/{CATALOG_DIR}/{table}"
    if survey is not None:
        path += f"/survey={survey}"
    return fs, path


def now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def write_part(
    root: str | Path, table: str, survey: str, frame: pd.DataFrame, *, name: str | None = None
) -> str | None:
    """Write ``frame`` as one new part of ``table`` for ``survey`` (or replace ``name``);
    returns its path, or None for an empty frame. The survey column comes from the folder."""
    if frame.empty and name is None:
        return None
    schema = SCHEMAS[table]
    arrow = pa.Table.from_pandas(frame[schema.names], schema=schema, preserve_index=False)
    fs, folder = table_dir(root, table, survey)
    fs.create_dir(folder, recursive=True)
    stamp = now().strftime("%Y%m%dT%H%M%S%f")
    final = f"{folder}/{name or f'part-{stamp}-{uuid.uuid4().hex[:12]}.parquet'}"
    temporary = f"{folder}/.tmp-{uuid.uuid4().hex}.parquet"
    pq.write_table(arrow, temporary, filesystem=fs, compression="zstd")
    fs.move(temporary, final)
    return final


def read_table(
    root: str | Path,
    table: str,
    survey: str | None = None,
    columns: Sequence[str] | None = None,
    image_ids: Sequence[str] | None = None,
) -> pd.DataFrame:
    """All parts of ``table`` (optionally one survey, optionally only the rows of
    ``image_ids``) with a ``survey`` column, or only ``columns``; empty if none."""
    fs, folder = table_dir(root, table)
    partitions = pa.schema([("survey", pa.string())])
    where = {"survey": survey, "image_id": None if image_ids is None else list(image_ids)}
    return read_partitioned(fs, folder, SCHEMAS[table], partitions, where, columns)


def read_partitioned(
    fs: pafs.FileSystem,
    folder: str,
    schema: pa.Schema,
    partitions: pa.Schema,
    equal: dict[str, str | list[str] | None],
    columns: Sequence[str] | None = None,
) -> pd.DataFrame:
    """Every part under a hive-partitioned ``folder`` (``schema`` plus the ``partitions``
    columns, or only ``columns``), keeping the rows whose columns equal the values in ``equal``
    that are not None (or are among them, for a list); an empty frame of those columns if the
    folder does not exist."""
    full = schema
    for partition in partitions:
        full = full.append(partition)
    if fs.get_file_info(folder).type != pafs.FileType.Directory:
        empty = full.empty_table()
        return (empty if columns is None else empty.select(list(columns))).to_pandas()
    dataset = ds.dataset(
        folder,
        schema=full,
        format="parquet",
        filesystem=fs,
        partitioning=ds.partitioning(partitions, flavor="hive"),
    )
    where = None
    for column, value in equal.items():
        if value is not None:
            term = (
                ds.field(column).isin(pa.array(value, pa.string()))
                if isinstance(value, list)
                else ds.field(column) == value
            )
            where = term if where is None else where & term
    columns = None if columns is None else list(columns)
    return dataset.to_table(columns=columns, filter=where).to_pandas()


def read_images(root: str | Path, survey: str | None = None) -> pd.DataFrame:
    """One row per ingested image: ``image_id, survey, name, uri, width, height, bytes`` and the
    split keys ``source_photo, site, date`` (plus ``depth_m, mask_uri, source, ingested_at``)."""
    frame = read_table(root, "images", survey)
    frame = frame.drop_duplicates(["survey", "image_id"]).reset_index(drop=True)
    front = ["image_id", "survey", "name", "uri", "width", "height", "bytes"]
    return frame[front + [c for c in frame.columns if c not in front]]


def read_points(root: str | Path, survey: str | None = None) -> pd.DataFrame:
    """One row per point: ``image_id, row, column, label_code, class_index, annotator, date``
    (plus ``origin`` and ``survey``)."""
    frame = read_table(root, "points", survey)
    for column in ("label_code", "origin", "annotator", "date"):
        values = frame[column].astype(object)
        frame[column] = values.where(values.notna(), None)
    return frame


def read_labelset(root: str | Path, survey: str) -> LabelSet:
    """The label set ingest stored for ``survey`` (the class order of its points and masks)."""
    frame = read_table(root, "labelsets", survey).sort_values("class_index")
    if frame.empty:
        raise KeyError(f"no label set stored for survey {survey!r} under {root}; ingest it first")
    if frame["class_index"].tolist() != list(range(len(frame))):
        raise ValueError(f"stored label set of {survey!r} has gaps in its class indices")
    return LabelSet(
        codes=tuple(frame["code"]),
        names=tuple(frame["name"]),
        colours=tuple(zip(frame["red"].tolist(), frame["green"].tolist(), frame["blue"].tolist())),
    )


def write_labelset(root: str | Path, survey: str, labelset: LabelSet) -> None:
    colours = np.asarray(labelset.colours, np.uint8).reshape(-1, 3)
    frame = pd.DataFrame(
        {
            "class_index": np.arange(len(labelset), dtype=np.int32),
            "code": list(labelset.codes),
            "name": list(labelset.names),
            "red": colours[:, 0],
            "green": colours[:, 1],
            "blue": colours[:, 2],
        }
    )
    write_part(root, "labelsets", survey, frame, name="labelset.parquet")


def read_quarantine(root: str | Path, survey: str | None = None) -> pd.DataFrame:
    """Every rejected item: ``source, item, row, reason, recorded_at, survey``."""
    frame = read_table(root, "quarantine", survey)
    frame["row"] = frame["row"].astype("Int64")
    return frame


def append_quarantine(root: str | Path, survey: str, rejections: Iterable[Rejection]) -> int:
    """Record rejections not already recorded for ``survey`` (same source, item, row, reason);
    returns how many were new, so re-ingesting the same bad input adds nothing."""
    known = read_quarantine(root, survey)
    seen = {
        (s, i, None if pd.isna(r) else int(r), why)
        for s, i, r, why in zip(known["source"], known["item"], known["row"], known["reason"])
    }
    fresh, keys = [], set()
    for rejection in rejections:
        key = (rejection.source, rejection.item, rejection.row, rejection.reason)
        if key in seen or key in keys:
            continue
        keys.add(key)
        fresh.append(rejection)
    if fresh:
        stamp = now()
        frame = pd.DataFrame(
            {
                "source": [r.source for r in fresh],
                "item": [r.item for r in fresh],
                "row": pd.array([r.row for r in fresh], dtype="Int32"),
                "reason": [r.reason for r in fresh],
                "recorded_at": [stamp] * len(fresh),
            }
        )
        write_part(root, "quarantine", survey, frame)
    return len(fresh)


def write_estimate(root: str | Path, survey: str, row: dict[str, object]) -> None:
    """Replace ``survey``'s row of the estimates table (``ESTIMATES_SCHEMA``'s columns but
    ``recorded_at``)."""
    frame = pd.DataFrame([{**row, "recorded_at": now()}])
    write_part(root, "estimates", survey, frame, name="estimate.parquet")


def read_estimates(root: str | Path, survey: str | None = None) -> pd.DataFrame:
    """What ``auto`` chose per survey and the accuracy its masks can expect: the columns of
    ``ESTIMATES_SCHEMA`` and ``survey``; empty if no survey chose."""
    return read_table(root, "estimates", survey)
