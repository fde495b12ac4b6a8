"""Survey-level evidence for the ``survey`` unlabelled rule: a light classifier over pixel
features (the engine's own T, or with ``survey_features: imagenet`` ImageNet EfficientNet-Lite0
stages, :mod:`plas.engine.context_features`), fitted once on every labelled point of a survey.

At 10 points per image most images miss some of their classes, so a segment of a class that no
point of its image hit can only be named from other images. CoralNet classifies points this way
from a survey's labels; here the classifier's probabilities are combined, segment by segment,
with the in-image evidence of the membership kernel (:mod:`plas.engine.propagate`). Fitting sees
only the points given as input, never the pixels or points being scored.

The classifier is multinomial logistic regression (scikit-learn) on standardised features; it is
kept as plain arrays (:class:`plas.engine.classifier.SurveyClassifier`) so a flow can cache it
and ship it to workers without importing torch.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from plas.config import EngineConfig
from plas.engine.classifier import SurveyClassifier
from plas.engine.context_features import CHANNELS as CONTEXT_CHANNELS
from plas.engine.context_features import context_features
from plas.engine.features import (
    FullResolutionFeatures,
    encode,
    inference_encoder,
    processing_size,
    resize_to_processing,
    scaled_point_index,
)
from plas.engine.grid import Grid, grid_for
from plas.labels.points import Points

MIN_POINTS = 2  # a classifier needs at least two labelled points of two classes
# C per survey_features when survey_regularisation is None. The 472 ImageNet features overfit
# at C = 1: held-out point accuracy of the classifier alone, Moorea (given halves -> held-out
# halves) 71.0 / 74.0 / 75.2 at C = 1 / 0.1 / 0.01, EilatMixx at 10 points (two photo folds ->
# the third) 38.5 / 39.1 / 40.8; not yet checked on the Stage One CV table.
REGULARISATION = {"engine": 1.0, "imagenet": 0.01}


def point_features(
    images: Sequence[np.ndarray],
    points: Sequence[Points],
    config: EngineConfig,
    encoder: nn.Module,
    device: str | torch.device = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """The classifier's feature (``config.survey_features``: the engine's T, or
    :func:`survey_source`'s) at every point of every image, and the points' classes:
    float32 [P, C] and int64 [P] (images one at a time, at the engine's processing size)."""
    device = torch.device(device)
    fast = inference_encoder(encoder, config.precision, device)
    rows, classes = [], []
    for image, image_points in zip(images, points, strict=True):
        if len(image_points) == 0:
            continue
        height, width = image.shape[:2]
        own = survey_source(image, config, device)
        if own is not None:
            rows.append(features_at_points(own.features, own.grid, (height, width), image_points))
            classes.append(image_points.classes.astype(np.int64))
            continue
        proc_height, proc_width = processing_size(height, width, config.max_side)
        pixels = torch.from_numpy(np.stack([image])).to(device)  # a copy: images may be read-only
        pixels = resize_to_processing(pixels, (proc_height, proc_width))
        grid = grid_for(proc_height, proc_width, config.num_superpixels)
        features = encode(pixels, grid, fast, config)[0]  # [n, C_T]
        rows.append(features_at_points(features, grid, (height, width), image_points))
        classes.append(image_points.classes.astype(np.int64))
    if not rows:
        return np.zeros((0, survey_channels(config)), np.float32), np.zeros(0, np.int64)
    return np.concatenate(rows).astype(np.float32), np.concatenate(classes)


def survey_channels(config: EngineConfig) -> int:
    """How many features the survey classifier of ``config`` reads."""
    if config.survey_features == "imagenet":
        return CONTEXT_CHANNELS
    return config.feature_channels - 5 if config.feature_mode == "ssn" else 3


def survey_regularisation(config: EngineConfig) -> float:
    """The classifier's C under ``config`` (:data:`REGULARISATION` unless set)."""
    if config.survey_regularisation is not None:
        return config.survey_regularisation
    return REGULARISATION[config.survey_features]


def survey_source(
    image: np.ndarray, config: EngineConfig, device: str | torch.device = "cpu"
) -> FullResolutionFeatures | None:
    """The features the classifier reads for one uint8 [H, W, 3] image when they are not the
    engine's own T (``survey_features: imagenet``), else None (the engine's features serve)."""
    if config.survey_features == "engine":
        return None
    return context_features(image, config.max_side, device)


def features_at_points(
    features: torch.Tensor, grid: Grid, image_size: tuple[int, int], points: Points
) -> np.ndarray:
    """The rows [P, C_T] of one image's features [h * w, C_T] (at ``grid``'s processing
    resolution) at ``points``, given in the pixels of the ``image_size`` image."""
    index = scaled_point_index(points, image_size, (grid.height, grid.width))
    return features[torch.from_numpy(index).to(features.device)].cpu().numpy()


def fit_survey_classifier(
    features: np.ndarray, classes: np.ndarray, num_classes: int, regularisation: float = 1.0
) -> SurveyClassifier:
    """Fit the classifier on the survey's labelled points (``features [P, C_T]``, ``classes
    [P]``). ``regularisation`` is scikit-learn's inverse strength C. Raises ValueError when the
    points do not hold two classes."""
    from sklearn.linear_model import LogisticRegression

    present = np.unique(classes)
    if classes.size < MIN_POINTS or present.size < 2:
        raise ValueError(
            f"the survey classifier needs labelled points of at least two classes, got "
            f"{classes.size} points of {present.size} classes"
        )
    if present.max() >= num_classes:
        raise ValueError(f"class {int(present.max())} is outside the {num_classes} classes")
    mean = features.mean(axis=0)
    scale = features.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    model = LogisticRegression(C=regularisation, max_iter=1000)
    model.fit((features - mean) / scale, classes)
    weights, bias = model.coef_.T, model.intercept_
    if present.size == 2:  # scikit-learn keeps one logit for two classes: expand to two
        weights = np.concatenate([-weights / 2, weights / 2], axis=1)
        bias = np.array([-bias[0] / 2, bias[0] / 2])
    return SurveyClassifier(
        mean=mean.astype(np.float32),
        scale=scale.astype(np.float32),
        weights=weights.astype(np.float32),
        bias=bias.astype(np.float32),
        classes=model.classes_.astype(np.int64),
        num_classes=num_classes,
    )
