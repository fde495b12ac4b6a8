"""CoralNet annotation exports: CSV with ``Name, Row, Column, Label`` (0-based pixels).

Headers are matched case-insensitively, extra columns (a pandas index column, metadata, machine
suggestions) are ignored. ``Annotator`` and ``Date annotated`` are kept when present.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping
from pathlib import Path

import fsspec
import numpy as np
import pandas as pd

from plas.labels.labelset import LabelSet
from plas.labels.points import Points
from plas.labels.table import LabelMap, RawPoint, normalise_header, points_frame
from plas.quarantine import Rejection
from plas.sources import Source, describe, read_text

# Accepted spellings (after normalise_header) of each column, first match wins.
_COLUMNS = {
    "image": ("name", "image", "image_name"),
    "row": ("row",),
    "column": ("column", "col"),
    "label": ("label", "label_code", "short_code"),
    "annotator": ("annotator",),
    "date": ("date_annotated", "annotation_date", "date"),
}
_REQUIRED = ("image", "row", "column", "label")


def read_point_csv(
    source: Source,
    labelset: LabelSet,
    *,
    label_map: LabelMap | None = None,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    name: str = "",
) -> tuple[pd.DataFrame, list[Rejection]]:
    """Points from a CSV whose columns are found by name (CoralNet or plain ``image,row,column,
    label``). A file without the required columns raises ValueError naming them; bad rows come
    back as Rejections (file, line, reason) and the rest is kept."""
    where = describe(source, name)
    reader = csv.reader(io.StringIO(read_text(source)))
    header = next(reader, None)
    if header is None:
        raise ValueError(f"{where}: empty point file")
    keys = [normalise_header(h) for h in header]
    position: dict[str, int] = {}
    for field, spellings in _COLUMNS.items():
        for spelling in spellings:
            if spelling in keys:
                position[field] = keys.index(spelling)
                break
    absent = [f for f in _REQUIRED if f not in position]
    if absent:
        raise ValueError(
            f"{where}: point CSV lacks column(s) {absent} (expected Name/image, Row, Column, "
            f"Label; found {header})"
        )

    def cell(row: list[str], field: str) -> str | None:
        at = position.get(field)
        return row[at] if at is not None and at < len(row) else None

    def records():
        for row in reader:
            if not any(c.strip() for c in row):
                continue
            yield RawPoint(
                line=reader.line_num,
                image=cell(row, "image"),
                row=cell(row, "row"),
                column=cell(row, "column"),
                label=cell(row, "label"),
                annotator=cell(row, "annotator"),
                date=cell(row, "date"),
            )

    return points_frame(
        records(), labelset, source=where, label_map=label_map, image_sizes=image_sizes
    )


def write_coralnet_points(df: pd.DataFrame, path: str | Path) -> None:
    """Write ``Name, Row, Column, Label`` (CoralNet's import format) from a points DataFrame."""
    out = pd.DataFrame(
        {
            "Name": df["image"].astype(str),
            "Row": df["row"].astype(np.int64),
            "Column": df["column"].astype(np.int64),
            "Label": df["label_code"].astype(str),
        }
    )
    target = str(path)
    if "://" not in target:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
    with fsspec.open(target, "w", newline="") as handle:
        out.to_csv(handle, index=False)


def points_by_image(df: pd.DataFrame) -> dict[str, Points]:
    """Points per image name, in order of first appearance."""
    result: dict[str, Points] = {}
    for image, group in df.groupby("image", sort=False):
        result[str(image)] = Points(
            rows=group["row"].to_numpy(np.int32),
            cols=group["column"].to_numpy(np.int32),
            classes=group["class_index"].to_numpy(np.int32),
        )
    return result
