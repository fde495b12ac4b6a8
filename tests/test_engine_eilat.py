"""The engine on real EilatMixx tiles: an mIoU floor, and a clear win over a trivial baseline.

Three tiles from three source photos, downscaled to 345x230 (a quarter of the tiles' side, to keep
CI fast) with 100 points each (about the density of 300 points at 690x460, the benchmark setting).
Measured with the default settings: mIoU 0.555 (PA 0.82), against 0.461 for "every pixel takes
its nearest point" and 0.122 for "every pixel is the majority point class". A broken engine
(wrong losses, shuffled classes, lost points, a collapsed assignment) falls below the floor or
below the nearest-point baseline.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from plas import propagate
from plas.labels.masks import read_index_mask, sample_points
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores

TILES = ("1v6kubz3rj00.png", "LFT_0178.JPG01.png", "knah923ri110.png")
SIZE = (345, 230)
POINTS_PER_IMAGE = 100
DRAWS = (0, 1, 2)  # point-sampling seeds
NUM_CLASSES = 10
MIOU_FLOOR = 0.50
MIN_GAIN_OVER_MAJORITY = 0.25


pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.slow]


@pytest.fixture(scope="module")
def tiles(eilat_dir: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for name in TILES:
        image = Image.open(eilat_dir / "images" / name).convert("RGB")
        mask = Image.fromarray(read_index_mask(eilat_dir / "labels" / name))
        out.append(
            (
                np.asarray(image.resize(SIZE, Image.Resampling.BOX)),
                np.asarray(mask.resize(SIZE, Image.Resampling.NEAREST)),
            )
        )
    return out


def nearest_point_mask(shape: tuple[int, int], points: Points) -> np.ndarray:
    """Every pixel takes the class of its nearest point (the cheapest dense baseline)."""
    is_point = np.zeros(shape, bool)
    is_point[points.rows, points.cols] = True
    classes = np.zeros(shape, np.uint8)
    classes[points.rows, points.cols] = points.classes
    _, (rows, cols) = ndimage.distance_transform_edt(~is_point, return_indices=True)
    return classes[rows, cols]


def pooled_miou(masks: list[np.ndarray], truths: list[np.ndarray]) -> float:
    pooled = sum(confusion_matrix(m, t, NUM_CLASSES) for m, t in zip(masks, truths, strict=True))
    return scores(pooled).miou


def test_ensemble_on_real_tiles_clears_the_floor_and_beats_trivial_baselines(
    tiles: list[tuple[np.ndarray, np.ndarray]],
) -> None:
    # Three point draws per tile, pooled: on one draw of 100 points on 3 small tiles the gap to
    # nearest point is within sampling noise (seed 0: 0.569 vs 0.571; seeds 1, 2: 0.536 vs
    # 0.513, 0.582 vs 0.538), so a single draw would test the draw, not the engine.
    images = [image for image, _ in tiles for _ in DRAWS]
    truths = [mask for _, mask in tiles for _ in DRAWS]
    points = [
        sample_points(mask, POINTS_PER_IMAGE, seed=seed) for _, mask in tiles for seed in DRAWS
    ]
    results = propagate(images, points, batch_size=len(tiles))
    masks = [result.mask for result in results]
    for mask, truth in zip(masks, truths, strict=True):
        assert mask.shape == truth.shape and mask.dtype == np.uint8
        assert (mask == 255).mean() < 0.01  # every pixel gets a class on these tiles

    majority = [
        np.full_like(truth, np.bincount(p.classes, minlength=NUM_CLASSES).argmax())
        for truth, p in zip(truths, points, strict=True)
    ]
    nearest = [nearest_point_mask(t.shape, p) for t, p in zip(truths, points, strict=True)]
    engine_miou = pooled_miou(masks, truths)
    majority_miou = pooled_miou(majority, truths)
    nearest_miou = pooled_miou(nearest, truths)
    assert engine_miou >= MIOU_FLOOR, f"mIoU {engine_miou:.3f} below the floor {MIOU_FLOOR}"
    assert engine_miou >= majority_miou + MIN_GAIN_OVER_MAJORITY, (
        f"mIoU {engine_miou:.3f} barely beats every-pixel-is-the-majority-class {majority_miou:.3f}"
    )
    assert engine_miou > nearest_miou, (
        f"mIoU {engine_miou:.3f} does not beat every-pixel-takes-its-nearest-point "
        f"{nearest_miou:.3f}"
    )
