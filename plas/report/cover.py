"""Percent cover per image and per survey and class, from dense masks and from the points alone.

Cover from points is a proportion of P points, so it carries a binomial confidence interval
(Wilson score interval: well behaved at 0 and at 100 %, where the plain normal one collapses).
Survey figures pool pixels and points over the survey's images; the pooled interval treats every
point as independent, so it is narrower than a between-image interval would be.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import norm

from plas.labels.labelset import LabelSet
from plas.labels.points import Points
from plas.report import output_paths

PER_IMAGE_COLUMNS = (
    "survey", "image", "class_index", "code", "name", "mask_pixels", "labelled_pixels",
    "mask_cover_percent", "class_points", "points", "point_cover_percent",
    "point_ci_low_percent", "point_ci_high_percent",
)  # fmt: skip


def wilson_interval(
    successes: np.ndarray, trials: np.ndarray, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval for a binomial proportion, element-wise; NaN where trials == 0."""
    successes = np.asarray(successes, np.float64)
    trials = np.asarray(trials, np.float64)
    z = norm.ppf(0.5 + confidence / 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = successes / trials
        centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
        half = (
            z / (1 + z * z / trials) * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials))
        )
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def class_counts(values: np.ndarray, num_classes: int) -> np.ndarray:
    """Pixels (or points) per class, ignoring 255 and anything beyond the label set: int64 [C]."""
    flat = np.asarray(values).reshape(-1).astype(np.int64)
    return np.bincount(flat[flat < num_classes], minlength=num_classes)[:num_classes]


def image_cover(
    masks: Mapping[str, np.ndarray],
    points: Mapping[str, Points],
    labelset: LabelSet,
    survey: str,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """One row per image and class: cover from the mask and from the points (with its interval).

    Images with only a mask or only points get NaN on the other side.
    """
    num_classes = len(labelset)
    missing = pd.array([pd.NA] * num_classes, dtype="Int64")
    frames = []
    for image in sorted(set(masks) | set(points)):
        mask, image_points = masks.get(image), points.get(image)
        pixels = (
            missing if mask is None else pd.array(class_counts(mask, num_classes), dtype="Int64")
        )
        counts = (
            missing
            if image_points is None
            else pd.array(class_counts(image_points.classes, num_classes), dtype="Int64")
        )
        frames.append(
            pd.DataFrame(
                {
                    "survey": survey,
                    "image": image,
                    "class_index": np.arange(num_classes),
                    "code": labelset.codes,
                    "name": labelset.names,
                    "mask_pixels": pixels,
                    "labelled_pixels": pixels.sum(skipna=False),
                    "class_points": counts,
                    "points": counts.sum(skipna=False),
                }
            )
        )
    if not frames:
        return pd.DataFrame({name: pd.Series(dtype=float) for name in PER_IMAGE_COLUMNS})
    table = pd.concat(frames, ignore_index=True)
    for column in ("labelled_pixels", "points"):
        table[column] = table[column].astype("Int64")
    return _with_percentages(table, confidence)[list(PER_IMAGE_COLUMNS)]


def survey_cover(per_image: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Per survey and class: pooled cover from masks and points, the interval, and the mean of
    the per-image mask cover (each image one quadrat, as monitoring programmes average them)."""
    keys = ["survey", "class_index", "code", "name"]
    grouped = per_image.groupby(keys, sort=True)
    pooled = grouped.agg(
        images=("image", "nunique"),
        mask_pixels=("mask_pixels", "sum"),
        labelled_pixels=("labelled_pixels", "sum"),
        class_points=("class_points", "sum"),
        points=("points", "sum"),
        mask_cover_image_mean_percent=("mask_cover_percent", "mean"),
    ).reset_index()
    # a survey with no masks (or no points) at all has nothing to pool: NA, not 0
    for counted, total in (("mask_pixels", "labelled_pixels"), ("class_points", "points")):
        none = grouped[total].count().to_numpy() == 0
        pooled[counted] = pooled[counted].astype("Int64").mask(none)
        pooled[total] = pooled[total].astype("Int64").mask(none)
    return _with_percentages(pooled, confidence)


def _with_percentages(table: pd.DataFrame, confidence: float) -> pd.DataFrame:
    """Add cover percentages and the Wilson interval; NaN where there is no mask or no point."""
    table = table.copy()
    labelled = table["labelled_pixels"].to_numpy(np.float64, na_value=np.nan)
    points = table["points"].to_numpy(np.float64, na_value=np.nan)
    class_points = table["class_points"].to_numpy(np.float64, na_value=np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        table["mask_cover_percent"] = np.where(
            labelled > 0,
            100 * table["mask_pixels"].to_numpy(np.float64, na_value=np.nan) / labelled,
            np.nan,
        )
        table["point_cover_percent"] = np.where(points > 0, 100 * class_points / points, np.nan)
    low, high = wilson_interval(class_points, np.where(points > 0, points, 0), confidence)
    table["point_ci_low_percent"] = 100 * low
    table["point_ci_high_percent"] = 100 * high
    return table


def write_cover(
    per_image: pd.DataFrame, per_survey: pd.DataFrame, out_dir: str | Path
) -> dict[str, Path]:
    """Parquet (for the pipeline) and CSV (for a spreadsheet) of both tables, plus the plot."""
    from plas.report.figures import plot_cover_by_survey

    paths = output_paths(
        out_dir,
        cover_per_image_parquet="cover_per_image.parquet",
        cover_per_image_csv="cover_per_image.csv",
        cover_per_survey_parquet="cover_per_survey.parquet",
        cover_per_survey_csv="cover_per_survey.csv",
        cover_plot="cover_by_survey.png",
    )
    per_image.to_parquet(paths["cover_per_image_parquet"], index=False)
    per_image.to_csv(paths["cover_per_image_csv"], index=False, float_format="%.4f")
    per_survey.to_parquet(paths["cover_per_survey_parquet"], index=False)
    per_survey.to_csv(paths["cover_per_survey_csv"], index=False, float_format="%.4f")
    plot_cover_by_survey(per_survey, paths["cover_plot"])
    return paths


class _StoredMasks(Mapping[str, np.ndarray]):
    """Masks of one survey in the mask store, keyed by image name, read one at a time."""

    def __init__(self, root: str, survey: str, kind: str, name_of: Mapping[str, str]) -> None:
        from plas.store.masks import MaskStore

        self._store = MaskStore(root)
        self._survey, self._kind = survey, kind
        ids = self._store.index(kind=kind, survey=survey)["image_id"]
        self._id_of = {name_of.get(image_id, image_id): image_id for image_id in ids}

    def __getitem__(self, name: str) -> np.ndarray:
        return self._store.read(self._survey, self._id_of[name], kind=self._kind)[0]

    def __iter__(self):
        return iter(self._id_of)

    def __len__(self) -> int:
        return len(self._id_of)


def stored_cover(
    root: str, survey: str, *, kind: str = "propagated", confidence: float = 0.95
) -> pd.DataFrame:
    """:func:`image_cover` for an ingested survey: masks from the mask store (``kind``
    "propagated" or "predicted"), points and label set from the Parquet catalogue."""
    from plas.store.parquet import read_images, read_labelset, read_points

    labelset = read_labelset(root, survey)
    images = read_images(root, survey)
    name_of = dict(zip(images["image_id"], images["name"], strict=True))
    stored_points = read_points(root, survey)
    points = {
        name_of.get(image_id, image_id): Points(
            rows=group["row"].to_numpy(),
            cols=group["column"].to_numpy(),
            classes=group["class_index"].to_numpy(),
        )
        for image_id, group in stored_points.groupby("image_id", sort=False)
    }
    return image_cover(
        _StoredMasks(root, survey, kind, name_of), points, labelset, survey, confidence
    )
