"""Encoder training from the catalogue: the train split of the chosen surveys, with dense masks
from the mask store's ``ground_truth`` layer (imported by ingest) or with the points of the
Parquet catalogue alone. A points run reads images and the points table, never a mask.

Validation and test images are left out, so that Stage One scored on them (``plas benchmark``,
held-out evaluation) never sees an encoder trained on their labels.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from plas.cache_keys import stable_hash
from plas.catalog import Catalog
from plas.config import EncoderTrainConfig, PropagationConfig
from plas.encoder.data import EncoderSample
from plas.encoder.train import EncoderTrainResult, cached_result, fit_encoder, training_key
from plas.labels.points import Points
from plas.segment.catalog_data import _class_names, catalog_version, image_table
from plas.store.outputs import join, split_file_uri

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EncoderImages:
    """The images to train on (``rows``: survey, image_id, name, uri), their points (points
    runs; None for dense), and the label set's class names."""

    rows: pd.DataFrame
    labels: str
    points: pd.DataFrame | None
    class_names: tuple[str, ...]

    @property
    def data_hash(self) -> str:
        """SHA-256 of what the encoder learns from, without decoding a pixel: the image ids
        (hashes of their bytes), the label source and, for points, every point."""
        payload = {
            "labels": self.labels,
            "images": sorted([r.survey, r.image_id] for r in self.rows.itertuples()),
            "classes": list(self.class_names),
        }
        if self.points is not None:
            columns = ["survey", "image_id", "row", "column", "class_index"]
            ordered = self.points[columns].sort_values(columns, ignore_index=True)
            payload["points"] = stable_hash(
                pd.util.hash_pandas_object(ordered, index=False).to_numpy()
            )
        return stable_hash(payload)


def encoder_images(catalog: Catalog, survey_ids: Sequence[str], labels: str) -> EncoderImages:
    """Train-split images of ``survey_ids`` that have labels of the ``labels`` kind."""
    from plas.store.masks import MaskStore
    from plas.store.parquet import read_points

    root = catalog.storage.root
    surveys = [catalog.survey(i) for i in survey_ids]
    table = image_table(catalog)
    rows = table[table["survey"].isin(survey_ids) & (table["split"] == "train")]
    points = None
    if labels == "dense":
        store = MaskStore(root)
        rows = rows[
            [store.has(r.survey, r.image_id, kind="ground_truth") for r in rows.itertuples()]
        ]
    else:
        points = pd.concat([read_points(root, s.id) for s in surveys], ignore_index=True)
        keys = ["survey", "image_id"]
        points = points.merge(rows[keys].drop_duplicates(), on=keys)
        rows = rows.merge(points[keys].drop_duplicates(), on=keys)
    if rows.empty:
        raise ValueError(
            f"no train-split image of surveys {list(survey_ids)} has "
            f"{'a dense ground-truth mask' if labels == 'dense' else 'points'}: ingest first"
        )
    names = _class_names(catalog, surveys)
    return EncoderImages(rows.reset_index(drop=True), labels, points, names)


def load_samples(images: EncoderImages, root: str) -> list[EncoderSample]:
    """Decode the images and read their labels (masks only for a dense run)."""
    from plas.images import read_image
    from plas.store.masks import MaskStore

    dense = images.points is None
    store = MaskStore(root) if dense else None
    by_image = None if dense else images.points.groupby(["survey", "image_id"])
    samples = []
    for row in images.rows.itertuples():
        if dense:
            labels: np.ndarray | Points = store.read(row.survey, row.image_id, kind="ground_truth")[
                0
            ]
        else:
            group = by_image.get_group((row.survey, row.image_id))
            labels = Points(
                group["row"].to_numpy(), group["column"].to_numpy(), group["class_index"].to_numpy()
            )
        samples.append(EncoderSample(read_image(row.uri), labels, row.name))
    return samples


def training_surveys(catalog: Catalog, survey_ids: Sequence[str] | None) -> list[str]:
    """The given survey ids, or the catalogue's training surveys."""
    return list(survey_ids or [s.id for s in catalog.train_surveys])


def encoder_training_key(
    catalog: Catalog, survey_ids: Sequence[str] | None, config: EncoderTrainConfig
) -> str:
    """The cache key :func:`train_encoder` gives this training (reads only the tables)."""
    images = encoder_images(catalog, training_surveys(catalog, survey_ids), config.labels)
    return training_key(images.data_hash, config, _from_random_init(catalog.propagation))


def default_weights_uri(
    catalog: Catalog, survey_ids: Sequence[str] | None, config: EncoderTrainConfig
) -> str:
    """``<storage root>/models/encoder-<labels>-<key>.pt``: one file per distinct training."""
    key = encoder_training_key(catalog, survey_ids, config)
    return join(catalog.storage.root, "models", f"encoder-{config.labels}-{key[:12]}.pt")


def train_encoder(
    catalog: Catalog,
    survey_ids: Sequence[str] | None,
    out: str | Path,
    config: EncoderTrainConfig,
    *,
    resume: bool = True,
    progress: Callable[[str], None] = log.info,
) -> EncoderTrainResult:
    """Train the catalogue's encoder on ``survey_ids`` (default: the training surveys) and write
    ``out`` (weights), ``out``'s card and its checkpoint beside it; a rerun with the same data
    and settings reads nothing but the tables. Training starts from the engine's seeded random
    initialisation, never from ``propagation.engine.weights`` (which may name ``out`` itself)."""
    survey_ids = training_surveys(catalog, survey_ids)
    folder, name = split_file_uri(out)
    images = encoder_images(catalog, survey_ids, config.labels)
    propagation = _from_random_init(catalog.propagation)
    hit = cached_result(out, training_key(images.data_hash, config, propagation))
    if hit is not None:
        progress(f"cache hit: {out} was trained on the same data with the same settings")
        return hit
    progress(
        f"training the encoder on {len(images.rows)} images of {', '.join(survey_ids)} "
        f"({config.labels}) -> {out}"
    )
    return fit_encoder(
        load_samples(images, catalog.storage.root),
        config,
        folder,
        resume,
        propagation=propagation,
        data_hash=images.data_hash,
        description={**catalog_version(catalog), "surveys": survey_ids, "split": "train"},
        class_names=images.class_names,
        weights_name=name,
        progress=progress,
    )


def _from_random_init(propagation: PropagationConfig) -> PropagationConfig:
    engine = propagation.engine.model_copy(update={"weights": None})
    return propagation.model_copy(update={"engine": engine})
