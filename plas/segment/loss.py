"""Class weights for Stage Two's cross-entropy, from the pixel shares of the training masks.

On EilatMixx two classes (bare substrate, other hard coral) hold about three quarters of the
labelled pixels. With every pixel weighted the same, labelling everything as one of them is
already a low loss; weights that fall with a class's share make the other classes count.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from plas.labels import IGNORE


def pixel_counts(masks: Iterable[np.ndarray], num_classes: int) -> np.ndarray:
    """Labelled pixels per class over ``masks`` (uint8 [H, W], 255 = ignore) -> int64 [C]."""
    counts = np.zeros(num_classes, dtype=np.int64)
    for mask in masks:
        labelled = mask[mask != IGNORE]
        if labelled.size and int(labelled.max()) >= num_classes:
            raise ValueError(f"mask holds class {int(labelled.max())}, beyond {num_classes}")
        counts += np.bincount(labelled, minlength=num_classes)
    return counts


def class_weights(counts: np.ndarray, method: str, max_weight: float) -> np.ndarray:
    """float32 [C] loss weights: ``reference / share`` capped at ``max_weight``, where the
    reference is the mean ('inverse-frequency') or median ('median-frequency') share of the
    classes that occur; a class with no pixel gets 0 (it never appears in a target)."""
    if method == "none":
        return np.ones(len(counts), dtype=np.float32)
    present = counts > 0
    if not present.any():
        raise ValueError("the training masks hold no labelled pixel")
    shares = counts[present] / counts.sum()
    if method == "inverse-frequency":
        reference = shares.mean()
    elif method == "median-frequency":
        reference = np.median(shares)
    else:
        raise ValueError(f"unknown class weighting {method!r}")
    weights = np.zeros(len(counts), dtype=np.float32)
    weights[present] = np.minimum(reference / shares, max_weight)
    return weights
