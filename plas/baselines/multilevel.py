"""Multilevel superpixel baselines: CoralSeg (Alonso et al. 2019) and Fast Multilevel (Pierce
et al. 2020).

Both over-segment the image with SLIC on CIELAB at ``levels`` superpixel counts on a geometric
schedule from ``finest_ratio`` down to ``coarsest_ratio`` times the number of points, and give
each superpixel the majority label of the points inside it (unlabelled when none). CoralSeg joins
the levels from the finest: a pixel still unlabelled takes the next coarser level's label. Fast
Multilevel takes the per-pixel mode over the levels that gave a label.

SLIC at 15 levels costs about 2.5 s per 690x460 image on one CPU core, so levels are computed on
a working resolution (longest side ``max_side``, default 700: EilatMixx at half resolution runs
natively, full resolution is downscaled 2x) and looked up at full resolution.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from pydantic import Field
from skimage.color import rgb2lab
from skimage.segmentation import slic

from plas.baselines import common
from plas.config import Strict
from plas.engine.result import PropagationResult
from plas.labels import IGNORE
from plas.labels.points import Points


class MultilevelConfig(Strict):
    """Levels, schedule and SLIC settings shared by CoralSeg and Fast Multilevel."""

    levels: int = Field(15, ge=1)
    finest_ratio: float = Field(10.0, gt=0, description="superpixels per point, finest level")
    coarsest_ratio: float = Field(0.1, gt=0, description="superpixels per point, coarsest level")
    compactness: float = Field(
        20.0,
        gt=0,
        description="SLIC compactness in CIELAB units; 20 beat skimage's default 10 by about 4 "
        "mIoU points on EilatMixx at 300 points (10: 67.4 / 67.5, 20: 70.4 / 72.9, join / mode)",
    )
    max_side: int | None = Field(700, ge=16, description="SLIC working resolution; None = full")


def level_counts(num_points: int, config: MultilevelConfig = MultilevelConfig()) -> tuple[int, ...]:
    """Superpixel counts per level, finest first (geometric schedule, at least 1 each)."""
    counts = np.geomspace(
        config.finest_ratio * max(num_points, 1),
        config.coarsest_ratio * max(num_points, 1),
        config.levels,
    )
    return tuple(max(1, int(round(c))) for c in counts)


def superpixel_levels(
    image: np.ndarray, counts: tuple[int, ...], config: MultilevelConfig
) -> np.ndarray:
    """SLIC segment ids per level on the working grid: int32 [L, h, w], ids from 0 per level."""
    shape = common.working_shape(*image.shape[:2], config.max_side)
    lab = rgb2lab(
        common.resize_image(image, shape) / 255.0
    )  # [h, w, 3], converted once for all levels
    # slic rescales its input to [0, 1]; dividing the compactness by the same range keeps it in
    # CIELAB units (skimage's default of 10 is calibrated for those).
    compactness = config.compactness / max(float(lab.max() - lab.min()), 1e-6)
    pixels = shape[0] * shape[1]
    return np.stack(
        [
            slic(
                lab,
                n_segments=min(count, pixels),
                compactness=compactness,
                convert2lab=False,
                start_label=0,
                channel_axis=-1,
            )
            for count in counts
        ]
    ).astype(np.int32)


def level_labels(
    levels: np.ndarray, rows: np.ndarray, cols: np.ndarray, classes: np.ndarray
) -> np.ndarray:
    """Majority point label of every superpixel, painted per level: uint8 [L, h, w], 255 = none.

    All levels vote in one bincount: level l's ids are offset past the ids of levels before it.
    """
    sizes = levels.reshape(levels.shape[0], -1).max(axis=1).astype(np.int64) + 1  # [L]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])  # [L]
    global_ids = levels + offsets[:, None, None]  # [L, h, w]
    segment_of_point = global_ids[:, rows, cols]  # [L, P]
    labels = common.majority_labels(
        segment_of_point.reshape(-1), np.tile(classes, levels.shape[0]), int(sizes.sum())
    )
    return labels[global_ids]


def join_from_finest(labels: np.ndarray) -> np.ndarray:
    """CoralSeg's join: the finest level's label where it has one, else the next coarser one."""
    joined = np.full(labels.shape[1:], IGNORE, np.uint8)
    for level in labels[::-1]:  # coarsest first, so finer levels overwrite
        joined = np.where(level != IGNORE, level, joined)
    return joined


def mode_over_levels(labels: np.ndarray) -> np.ndarray:
    """Fast Multilevel's per-pixel mode over the levels that gave a label: uint8 [h, w].

    Level l votes with weight 1 + 2^-(l+1) (l = 0 finest), so counts decide and a tie goes to the
    class voted by the finest level among the tied ones: the bonuses of coarser levels together
    never reach the bonus of one finer level.
    """
    num_levels, height, width = labels.shape
    flat = labels.reshape(num_levels, -1)  # [L, N]
    voted = flat != IGNORE
    if not voted.any():
        return np.full((height, width), IGNORE, np.uint8)
    num_classes = int(flat[voted].max()) + 1
    pixel = np.broadcast_to(np.arange(flat.shape[1]), flat.shape)  # [L, N]
    weight = np.broadcast_to((1.0 + 0.5 ** (np.arange(num_levels) + 1.0))[:, None], flat.shape)
    votes = np.bincount(
        pixel[voted] * num_classes + flat[voted].astype(np.int64),
        weights=weight[voted],
        minlength=flat.shape[1] * num_classes,
    ).reshape(-1, num_classes)  # [N, C]
    mode = votes.argmax(axis=1).astype(np.uint8)
    mode[~voted.any(axis=0)] = IGNORE
    return mode.reshape(height, width)


def multilevel(
    image: np.ndarray,
    points: Points,
    combine: Literal["join", "mode"],
    config: MultilevelConfig = MultilevelConfig(),
) -> PropagationResult:
    """Dense mask from multilevel superpixels; ``agreement`` = levels that voted for the winner,
    ``segments`` = the finest level's superpixel ids."""
    common.check_inputs(image, points)
    full_shape = image.shape[:2]
    start = time.perf_counter()
    levels = superpixel_levels(image, level_counts(len(points), config), config)  # [L, h, w]
    segmented = time.perf_counter()
    result = vote_on_levels(levels, points, full_shape, combine)
    result.timings = {"superpixels": segmented - start, "vote": time.perf_counter() - segmented}
    return result


def vote_on_levels(
    levels: np.ndarray,
    points: Points,
    full_shape: tuple[int, int],
    combine: Literal["join", "mode"],
) -> PropagationResult:
    """The labelling half of :func:`multilevel`, on SLIC ``levels`` [L, h, w] already computed:
    they depend on the image and the number of points only, so one set serves many point draws."""
    on_grid = points.resized(full_shape, levels.shape[1:])
    rows, cols = on_grid.rows, on_grid.cols
    labels = level_labels(levels, rows, cols, points.classes.astype(np.int64))  # [L, h, w]
    mask = join_from_finest(labels) if combine == "join" else mode_over_levels(labels)
    agreement = ((labels == mask) & (mask != IGNORE)).sum(axis=0).astype(np.uint8)
    return common.baseline_result(
        mask=common.resample_nearest(mask, full_shape),
        agreement=common.resample_nearest(agreement, full_shape),
        segments=common.resample_nearest(levels[:1], full_shape),
        timings={},
    )


def coralseg(
    image: np.ndarray, points: Points, config: MultilevelConfig = MultilevelConfig()
) -> PropagationResult:
    """CoralSeg multilevel superpixels, levels joined from the finest."""
    return multilevel(image, points, "join", config)


def fast_multilevel(
    image: np.ndarray, points: Points, config: MultilevelConfig = MultilevelConfig()
) -> PropagationResult:
    """Fast Multilevel: per-pixel mode over the levels that gave a label."""
    return multilevel(image, points, "mode", config)
