"""Pieces every baseline shares: majority votes, the working resolution, the result type."""

from __future__ import annotations

import numpy as np
from skimage.transform import resize

from plas.engine.result import PropagationResult
from plas.labels import IGNORE
from plas.labels.points import Points, nearest_index


def majority_labels(
    segment_of_point: np.ndarray, classes: np.ndarray, num_segments: int
) -> np.ndarray:
    """Majority class of the points inside each segment: uint8 [num_segments], 255 where none.

    One bincount over (segment, class) pairs; a tie goes to the lowest class index (documented,
    deterministic), as CoralSeg's own argmax does.
    """
    labels = np.full(num_segments, IGNORE, np.uint8)
    if classes.size == 0:
        return labels
    num_classes = int(classes.max()) + 1
    votes = np.bincount(
        segment_of_point.astype(np.int64) * num_classes + classes,
        minlength=num_segments * num_classes,
    ).reshape(num_segments, num_classes)  # [S, C]
    voted = votes.sum(axis=1) > 0
    labels[voted] = votes[voted].argmax(axis=1)
    return labels


def working_shape(height: int, width: int, max_side: int | None) -> tuple[int, int]:
    """(h, w) with the longest side at most ``max_side``, aspect kept; the input size if None."""
    longest = max(height, width)
    if max_side is None or longest <= max_side:
        return height, width
    scale = max_side / longest
    return max(1, round(height * scale)), max(1, round(width * scale))


def resample_nearest(labels: np.ndarray, full_shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour lookup of a map ``[..., h, w]`` at another size (labels stay labels)."""
    h, w = labels.shape[-2:]
    if (h, w) == tuple(full_shape):
        return labels
    rows = nearest_index(full_shape[0], h)
    cols = nearest_index(full_shape[1], w)
    return labels[..., rows[:, None], cols[None, :]]


def check_inputs(image: np.ndarray, points: Points) -> None:
    """The engine's input contract: uint8 RGB [H, W, 3] and points inside the image."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"an RGB image is [H, W, 3], got shape {image.shape}")
    height, width = image.shape[:2]
    if len(points) and (
        points.rows.min() < 0
        or points.cols.min() < 0
        or points.rows.max() >= height
        or points.cols.max() >= width
    ):
        raise ValueError(f"points fall outside the {height}x{width} image")
    if len(points) and points.classes.max() >= IGNORE:
        raise ValueError(f"point classes must be below {IGNORE}, got {int(points.classes.max())}")


def baseline_result(
    mask: np.ndarray, agreement: np.ndarray, segments: np.ndarray, timings: dict[str, float]
) -> PropagationResult:
    """The engine's result type, so that every method hands back the same thing."""
    return PropagationResult(mask=mask, agreement=agreement, segments=segments, timings=timings)


def resize_image(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Anti-aliased resize of an RGB image to ``shape``: uint8 [h, w, 3]."""
    if tuple(shape) == image.shape[:2]:
        return image
    resized = resize(image, shape, anti_aliasing=True, preserve_range=True)
    return np.clip(np.round(resized), 0, 255).astype(np.uint8)
