"""Point labels into segments: a segment with points takes their majority class; one without
takes the class of the labelled segment whose mean feature is most similar, or the configured
fallback class.

Similarity is the method's own membership kernel on the mean of F = [X, T] per segment:
-|X_a - X_b|^2 / (2 sx^2) - |T_a - T_b|^2 / (2 st^2) with the member's bandwidths. The authors'
code compares T alone (Euclidean); on EilatMixx (690x460, 300 points) the kernel scores the
ensemble ~2 mIoU higher, because a segment then takes its class from a similar segment nearby
rather than from a similar one across the image.
"""

from __future__ import annotations

import numpy as np
import torch

from plas.engine.features import FullResolutionFeatures
from plas.engine.result import UNLABELLED


def segment_means(
    segments: torch.Tensor, count: int, source: FullResolutionFeatures
) -> torch.Tensor:
    """Mean feature T of every segment: float [S, C_T], from flat ``segments [H * W]``.

    After ``max_side`` each full-resolution pixel counts with the feature of its nearest
    processing-resolution pixel (exact means would upsample every feature again, per member,
    only to choose which labelled segment is most similar).
    """
    features = source.features  # [n, C_T] at the processing resolution
    if source.same_size:
        sums = torch.zeros(count, features.shape[1], device=features.device)
        sums.index_add_(0, segments, features)
    else:
        nearest = (source.nearest_rows[:, None] * source.grid.width + source.nearest_cols).ravel()
        pairs, repeats = torch.unique(segments * features.shape[0] + nearest, return_counts=True)
        rows = features[pairs % features.shape[0]] * repeats[:, None]
        sums = torch.zeros(count, features.shape[1], device=features.device)
        sums.index_add_(0, pairs // features.shape[0], rows)
    sizes = torch.bincount(segments, minlength=count).clamp_min(1)
    return sums / sizes[:, None]


def segment_centroids(
    segments: torch.Tensor, count: int, source: FullResolutionFeatures
) -> torch.Tensor:
    """Mean X, Y of every segment in superpixel-cell units (as the centres' X, Y): [S, 2]."""
    x = source.x.repeat(source.height)  # [H * W], row-major
    y = source.y.repeat_interleave(source.width)
    sizes = torch.bincount(segments, minlength=count).clamp_min(1)
    sums = torch.stack(
        (
            torch.bincount(segments, weights=x, minlength=count),
            torch.bincount(segments, weights=y, minlength=count),
        ),
        dim=1,
    )
    return (sums / sizes[:, None]).float()


def segment_classes(
    segments: np.ndarray,
    point_pixels: np.ndarray,
    point_classes: np.ndarray,
    source: FullResolutionFeatures,
    fallback_class: int | None,
    sigma_xy: float,
    sigma_t: float,
) -> np.ndarray:
    """Class of every segment, uint8 [S] (255 where no point exists in the image at all).

    Majority ties inside a segment go to the lowest class index. ``sigma_xy``, ``sigma_t``: the
    member's bandwidths, which weigh position against feature in the similarity.
    """
    flat = segments.ravel()
    count = int(flat.max()) + 1
    if point_pixels.size == 0:
        fill = UNLABELLED if fallback_class is None else fallback_class
        return np.full(count, fill, dtype=np.uint8)
    num_classes = int(point_classes.max()) + 1
    votes = np.bincount(
        flat[point_pixels].astype(np.int64) * num_classes + point_classes,
        minlength=count * num_classes,
    ).reshape(count, num_classes)
    labelled = votes.sum(axis=1) > 0
    classes = votes.argmax(axis=1).astype(np.uint8)
    if labelled.all():
        return classes
    if fallback_class is not None:
        classes[~labelled] = fallback_class
        return classes
    device = source.features.device
    flat_segments = torch.from_numpy(flat.astype(np.int64)).to(device)
    mean_f = torch.cat(
        (
            segment_centroids(flat_segments, count, source) / sigma_xy,
            segment_means(flat_segments, count, source) / sigma_t,
        ),
        dim=1,
    )  # [S, 2 + C_T]: nearest in this space = highest membership kernel
    labelled_ids = torch.from_numpy(np.flatnonzero(labelled)).to(device)
    unlabelled_ids = torch.from_numpy(np.flatnonzero(~labelled)).to(device)
    nearest = torch.cdist(mean_f[unlabelled_ids], mean_f[labelled_ids]).argmin(dim=1)
    classes[~labelled] = classes[labelled_ids[nearest].cpu().numpy()]
    return classes
