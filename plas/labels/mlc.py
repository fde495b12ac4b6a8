"""Moorea-Labeled-Corals point files: one ``<image stem>.txt`` per image, a ``# Row; Col; Label``
header, then ``row; col; code`` lines (0-based pixels)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from pathlib import PurePosixPath

import pandas as pd

from plas.labels.labelset import LabelSet
from plas.labels.table import LabelMap, RawPoint, points_frame
from plas.quarantine import Rejection
from plas.sources import Source, describe, read_text


def mlc_records(text: str, image: str) -> Iterator[RawPoint]:
    """Records of one MLC file; comment lines (``#``) and blank lines are skipped."""
    for line_number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = [f.strip() for f in stripped.split(";")]
        fields += [None] * (3 - len(fields))  # type: ignore[list-item]
        yield RawPoint(line_number, image, fields[0], fields[1], fields[2])


def read_mlc_points(
    files: Iterable[tuple[str, Source]],
    labelset: LabelSet,
    *,
    label_map: LabelMap | None = None,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    image_names: Mapping[str, str] | None = None,
) -> tuple[pd.DataFrame, list[Rejection]]:
    """Points from ``(file name, source)`` pairs. The image of ``X.txt`` is ``image_names["X"]``
    when given (stem -> image file name), else ``X``."""
    frames, rejections = [], []
    for file_name, source in files:
        stem = PurePosixPath(file_name).stem
        image = (image_names or {}).get(stem, stem)
        frame, rejected = points_frame(
            mlc_records(read_text(source), image),
            labelset,
            source=describe(source, file_name),
            label_map=label_map,
            image_sizes=image_sizes,
        )
        frames.append(frame)
        rejections.extend(rejected)
    if not frames:
        frame, _ = points_frame([], labelset, source="")
        return frame, rejections
    excluded = sum(f.attrs.get("excluded", 0) for f in frames)
    combined = pd.concat(frames, ignore_index=True)
    combined.attrs["excluded"] = excluded
    return combined, rejections
