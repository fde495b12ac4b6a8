"""Plain point CSV: columns ``image, row, column, label`` (optional ``annotator``, ``date``)."""

from __future__ import annotations

from collections.abc import Mapping

import pandas as pd

from plas.labels.coralnet import read_point_csv
from plas.labels.labelset import LabelSet
from plas.labels.sources import Source
from plas.labels.table import LabelMap
from plas.quarantine import Rejection


def read_plain_points(
    path: Source,
    labelset: LabelSet,
    *,
    label_map: LabelMap | None = None,
    image_sizes: Mapping[str, tuple[int, int]] | None = None,
    name: str = "",
) -> tuple[pd.DataFrame, list[Rejection]]:
    """Same columns and checks as :func:`plas.labels.coralnet.read_coralnet_points`."""
    return read_point_csv(path, labelset, label_map=label_map, image_sizes=image_sizes, name=name)
