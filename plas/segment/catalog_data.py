"""Stage Two data from the catalogue: images by URI, masks from the Zarr store, the catalogue's
split rule (by source photo, site, date or survey; never by tile).

Training masks are the propagated layer (or, for the upper bound, the imported ``ground_truth``
layer). Validation and evaluation score against dense masks where the survey has them and
against the held-out point labels of its validation/test images where it has only points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from plas.cache_keys import stable_hash
from plas.catalog import Catalog, Survey, assign_splits, split_keys
from plas.metrics import GroundTruth
from plas.segment.data import PointMask, Sample
from plas.segment.train import SegmentationData
from plas.store.outputs import file_sha256

TrainLabels = Literal["propagated", "ground_truth"]


@dataclass(frozen=True)
class StoredMask:
    """A mask in the Zarr store, read when called (pickles as a few strings for workers)."""

    root: str
    survey: str
    image_id: str
    kind: str = "propagated"

    def __call__(self) -> np.ndarray:
        from plas.store.masks import MaskStore

        return MaskStore(self.root).read(self.survey, self.image_id, kind=self.kind)[0]


@dataclass(frozen=True)
class EvaluationSet:
    """The images of one survey to score, and what their ground truth is."""

    survey: str
    split: str
    ground_truth: GroundTruth
    samples: list[Sample]


def image_table(catalog: Catalog) -> pd.DataFrame:
    """Every ingested image of every catalogue survey with its split key (``group``) and split.

    The split is assigned over the keys of all surveys at once, so training and evaluation
    (and every helper that asks) agree on which photo is held out.
    """
    from plas.store.parquet import read_images

    root = catalog.storage.root
    frames = [read_images(root, survey.id) for survey in catalog.surveys]
    frames = [frame for frame in frames if not frame.empty]
    if not frames:
        raise ValueError(f"no ingested images under {root}: run `plas ingest` first")
    table = pd.concat(frames, ignore_index=True)
    rule = catalog.dataset.split
    table = table.assign(group=split_keys(table, rule.by), split=assign_splits(table, rule))
    return table.sort_values(["survey", "name"], ignore_index=True)


def _class_names(catalog: Catalog, surveys: Sequence[Survey]) -> tuple[str, ...]:
    """The shared label set of ``surveys`` (as stored by ingest); differing sets are an error."""
    from plas.store.parquet import read_labelset

    labelsets = {s.id: read_labelset(catalog.storage.root, s.id) for s in surveys}
    codes = {labelset.codes for labelset in labelsets.values()}
    if len(codes) > 1:
        listing = "; ".join(f"{i}: {', '.join(ls.codes)}" for i, ls in labelsets.items())
        raise ValueError(f"training surveys must share one label set, got {listing}")
    return next(iter(labelsets.values())).names


def _sample(row, mask) -> Sample:
    return Sample(
        name=row.name,
        image=row.uri,
        mask=mask,
        group=row.group,
        image_id=row.image_id,
        survey=row.survey,
    )


def _point_masks(root: str, survey: str, rows: pd.DataFrame) -> dict[str, PointMask]:
    from plas.store.parquet import read_points

    points = read_points(root, survey)
    sizes = {r.image_id: (int(r.height), int(r.width)) for r in rows.itertuples()}
    masks = {}
    for image_id, group in points[points["image_id"].isin(sizes)].groupby("image_id"):
        height, width = sizes[image_id]
        masks[image_id] = PointMask(
            height,
            width,
            group["row"].to_numpy(np.int64),
            group["column"].to_numpy(np.int64),
            group["class_index"].to_numpy(np.uint8),
        )
    return masks


def ground_truth_samples(
    catalog: Catalog, survey: Survey, rows: pd.DataFrame
) -> tuple[GroundTruth, list[Sample]]:
    """Dense masks (the store's ``ground_truth`` layer) when the survey has them, else its point
    labels; images lacking the chosen ground truth are left out."""
    from plas.store.masks import MaskStore

    root = catalog.storage.root
    if survey.masks is not None:
        store = MaskStore(root)
        return "dense masks", [
            _sample(r, StoredMask(root, survey.id, r.image_id, "ground_truth"))
            for r in rows.itertuples()
            if store.has(survey.id, r.image_id, kind="ground_truth")
        ]
    points = _point_masks(root, survey.id, rows)
    return "held-out points", [
        _sample(r, points[r.image_id]) for r in rows.itertuples() if r.image_id in points
    ]


def training_data(catalog: Catalog, *, labels: TrainLabels = "propagated") -> SegmentationData:
    """Train split of the training surveys with their ``labels`` masks, validation split with
    its ground truth; the description (for the model card) names the catalogue and counts."""
    from plas.store.masks import MaskStore

    root = catalog.storage.root
    surveys = catalog.train_surveys
    table = image_table(catalog)
    table = table[table["survey"].isin([s.id for s in surveys])]
    store = MaskStore(root)
    train_rows = table[table["split"] == "train"]
    train = [
        _sample(r, StoredMask(root, r.survey, r.image_id, labels))
        for r in train_rows.itertuples()
        if store.has(r.survey, r.image_id, kind=labels)
    ]
    validation: list[Sample] = []
    ground_truth: dict[str, str] = {}
    for survey in surveys:
        rows = table[(table["survey"] == survey.id) & (table["split"] == "validation")]
        ground_truth[survey.id], samples = ground_truth_samples(catalog, survey, rows)
        validation.extend(samples)
    if not train:
        raise ValueError(
            f"no training image of surveys {[s.id for s in surveys]} has a {labels} mask in "
            f"{store.zarr_uri}: propagate first"
        )
    description = {
        **catalog_version(catalog),
        "surveys": [s.id for s in surveys],
        "labels": labels,
        "split_by": catalog.dataset.split.by,
        "images_in_train_split": int(len(train_rows)),
        "train_images_without_mask": int(len(train_rows) - len(train)),
        "validation_ground_truth": ground_truth,
    }
    data = SegmentationData(train, validation, _class_names(catalog, surveys), description)
    return SegmentationData(
        data.train,
        data.validation,
        data.class_names,
        {**description, "dataset_hash": dataset_hash(data)},
    )


def evaluation_sets(catalog: Catalog, *, split: str | None = None) -> list[EvaluationSet]:
    """Per evaluated survey (``dataset.evaluate``, else those with dense masks, else all), the
    images of ``split`` ("test", "validation", "train" or "all") with their ground truth.

    ``None`` means the test split, or the validation split when the rule gives no test images
    (each set records which split it scored)."""
    table = image_table(catalog)
    if split is None:
        split = "test" if (table["split"] == "test").any() else "validation"
    surveys = catalog.evaluate_surveys or catalog.surveys
    sets = []
    for survey in surveys:
        rows = table[table["survey"] == survey.id]
        if split != "all":
            rows = rows[rows["split"] == split]
        ground_truth, samples = ground_truth_samples(catalog, survey, rows)
        if samples:
            sets.append(EvaluationSet(survey.id, split, ground_truth, samples))
    return sets


def catalog_version(catalog: Catalog) -> dict[str, str | None]:
    """Which catalogue: its file and the SHA-256 of its bytes (None when built in memory)."""
    source = catalog.source_file
    digest = file_sha256(Path(source)) if source else None
    return {"catalog": str(source) if source else None, "catalog_sha256": digest}


def dataset_hash(data: SegmentationData) -> str:
    """SHA-256 over what the model learns from: image ids, splits, mask kinds, class names.

    Flows cache training by it: the same images, labels and split give the same hash."""

    def identity(sample: Sample) -> list:
        mask = sample.mask
        kind = getattr(mask, "kind", type(mask).__name__)
        return [sample.survey, sample.image_id or sample.name, kind]

    payload = {
        "train": sorted(identity(s) for s in data.train),
        "validation": sorted(identity(s) for s in data.validation),
        "classes": list(data.class_names),
    }
    return stable_hash(payload)
