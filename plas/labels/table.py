"""Validate raw point-label records into the one points DataFrame every reader returns.

CoralNet CSV, Moorea-Labeled-Corals text and plain CSV differ only in how a record is spelled;
the checks (missing field, non-numeric or out-of-image coordinate, unknown label, duplicate point)
and the resulting columns are the same, so they live here once.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

from plas.labels.labelset import LabelSet
from plas.quarantine import Rejection

POINT_COLUMNS = ("image", "row", "column", "label_code", "class_index", "annotator", "date")

# label code -> code it is merged into, or None to drop points with that code (e.g. CoralNet "Off").
LabelMap = Mapping[str, str | None]


@dataclass(frozen=True)
class RawPoint:
    """One record as spelled in the file; ``line`` is its 1-based line number."""

    line: int
    image: str | None
    row: str | None
    column: str | None
    label: str | None
    annotator: str | None = None
    date: str | None = None


def _whole_number(text: str) -> int | None:
    try:
        value = float(text)
    except ValueError:
        return None
    if not np.isfinite(value) or value != int(value):
        return None
    return int(value)


def points_frame(
    records: Iterable[RawPoint],
    labelset: LabelSet,
    *,
    source: str,
    label_map: LabelMap | None = None,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
) -> tuple[pd.DataFrame, list[Rejection]]:
    """Checked points plus a Rejection per refused record.

    ``image_sizes`` (image name -> (height, width)), when given, also refuses points for images
    not in it and points outside the image. Points whose code maps to None are dropped silently
    (counted in ``frame.attrs["excluded"]``).
    """
    label_map = label_map or {}
    rejections: list[Rejection] = []
    kept: dict[str, list] = {name: [] for name in POINT_COLUMNS}
    first_line_of: dict[tuple[str, int, int], tuple[int, str]] = {}
    excluded = 0
    for record in records:
        item = record.image or ""

        def reject(reason: str, record: RawPoint = record, item: str = item) -> None:
            rejections.append(Rejection(source, item, record.line, reason))

        missing = [
            field
            for field, value in (
                ("image", record.image),
                ("row", record.row),
                ("column", record.column),
                ("label", record.label),
            )
            if value is None or not str(value).strip()
        ]
        if missing:
            reject(f"missing field(s): {', '.join(missing)}")
            continue
        row, column = _whole_number(record.row), _whole_number(record.column)  # type: ignore[arg-type]
        if row is None or column is None:
            reject(f"non-numeric coordinate: row={record.row!r} column={record.column!r}")
            continue
        if row < 0 or column < 0:
            reject(f"coordinate out of image: row={row} column={column} is negative")
            continue
        if image_sizes is not None:
            size = image_sizes.get(item)
            if size is None:
                reject(f"point for image {item!r}, which is not in the survey")
                continue
            height, width = size
            if row >= height or column >= width:
                reject(
                    f"coordinate out of image: row={row} column={column} outside "
                    f"{height}x{width} (height x width)"
                )
                continue
        code = str(record.label).strip()
        if code in label_map:
            mapped = label_map[code]
            if mapped is None:
                excluded += 1
                continue
            code = mapped
        if code not in labelset:
            reject(f"unknown label {code!r} (not in the label set)")
            continue
        key = (item, row, column)
        if key in first_line_of:
            first_line, first_code = first_line_of[key]
            same = "same" if first_code == code else f"different ({first_code!r} vs {code!r})"
            reject(
                f"duplicate point at row={row} column={column}, {same} label as line {first_line}"
            )
            continue
        first_line_of[key] = (record.line, code)
        kept["image"].append(item)
        kept["row"].append(row)
        kept["column"].append(column)
        kept["label_code"].append(code)
        kept["class_index"].append(labelset.index_of(code))
        kept["annotator"].append(_blank_to_none(record.annotator))
        kept["date"].append(_blank_to_none(record.date))
    frame = pd.DataFrame(
        {
            "image": pd.Series(kept["image"], dtype=object),
            "row": np.asarray(kept["row"], np.int32),
            "column": np.asarray(kept["column"], np.int32),
            "label_code": pd.Series(kept["label_code"], dtype=object),
            "class_index": np.asarray(kept["class_index"], np.int32),
            "annotator": pd.Series(kept["annotator"], dtype=object),
            "date": pd.Series(kept["date"], dtype=object),
        }
    )
    frame.attrs["excluded"] = excluded
    return frame, rejections


def _blank_to_none(value: str | None) -> str | None:
    if value is None:
        return None
    value = str(value).strip()
    return value or None


def normalise_header(name: str) -> str:
    """Case- and spacing-insensitive column key: ``'Date annotated'`` -> ``'date_annotated'``."""
    return "_".join(name.strip().lower().replace("_", " ").split())
