"""Nearest point: every pixel takes the class of the spatially nearest point label.

The Euclidean distance transform's nearest-seed indices give the Voronoi cells in one pass. Two
points on one pixel vote: the majority class wins (a tie goes to the lowest class index).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.ndimage import distance_transform_edt

from plas.baselines.common import baseline_result, check_inputs, majority_labels
from plas.engine.result import PropagationResult
from plas.labels import IGNORE
from plas.labels.points import Points


def nearest_point(image: np.ndarray, points: Points) -> PropagationResult:
    """Dense mask of Voronoi cells; ``segments[0]`` = the index of each pixel's nearest point."""
    check_inputs(image, points)
    height, width = image.shape[:2]
    start = time.perf_counter()
    if len(points) == 0:
        mask = np.full((height, width), IGNORE, np.uint8)
        return baseline_result(
            mask,
            np.zeros_like(mask),
            np.full((1, height, width), -1, np.int32),
            {"nearest": time.perf_counter() - start},
        )
    pixel = points.rows.astype(np.int64) * width + points.cols
    seed_pixels, seed_point, point_seed = np.unique(pixel, return_index=True, return_inverse=True)
    seed_class = majority_labels(point_seed, points.classes, seed_pixels.size)  # [S]
    is_seed = np.zeros(height * width, bool)
    is_seed[seed_pixels] = True
    seed_rows, seed_cols = distance_transform_edt(
        ~is_seed.reshape(height, width), return_distances=False, return_indices=True
    )  # [2, H, W] -> nearest seed per pixel
    nearest_seed = np.searchsorted(
        seed_pixels, seed_rows.astype(np.int64) * width + seed_cols
    )  # [H, W]
    mask = seed_class[nearest_seed]
    return baseline_result(
        mask=mask,
        agreement=(mask != IGNORE).astype(np.uint8),
        segments=seed_point[nearest_seed][None].astype(np.int32),
        timings={"nearest": time.perf_counter() - start},
    )
