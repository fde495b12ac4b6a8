"""Random walker (Grady 2006), seeded by the point labels: the classic propagation of sparse
seeds, and the comparison a reviewer asks for.

Each pixel takes the class whose seeds a random walk from it reaches first with the highest
probability, with edge weights exp(-beta |I_a - I_b|^2) between 4-neighbours on CIELAB
(scikit-image's ``random_walker``). By default the linear system is solved exactly by sparse LU
(``solver: direct``): at the working resolution (longest side ``max_side``, 345 px) that took
0.5-0.6 s per image against 0.9-2.5 s for conjugate gradient with a Jacobi preconditioner at
tolerance 1e-3, whose inexact solution moved 0.1-7 % of the labels (12 EilatMixx tile-draws, AMD
EPYC). The labels are looked up at full resolution, as the multilevel baselines do.
Several points on one pixel vote (majority, ties to the lowest class index).
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from pydantic import Field
from skimage.color import rgb2lab
from skimage.segmentation import random_walker

from plas.baselines import common
from plas.config import Strict
from plas.engine.result import PropagationResult
from plas.labels import IGNORE
from plas.labels.points import Points


class RandomWalkerConfig(Strict):
    """Edge sharpness, solver tolerance and working resolution of the random walker."""

    beta: float = Field(
        30.0,
        gt=0,
        description="edge penalty on CIELAB (scikit-image divides it by 10 x the data's std); "
        "its default 130 breaks walks at mild noise: 0.85 accuracy where 30 gives 1.0 on the "
        "three-colour test scene",
    )
    solver: Literal["direct", "conjugate-gradient"] = Field(
        "direct", description="exact sparse LU, or Jacobi-preconditioned conjugate gradient"
    )
    tolerance: float = Field(1e-3, gt=0, description="solver conjugate-gradient: its tolerance")
    max_side: int | None = Field(
        345, ge=16, description="working resolution's longest side; None = full"
    )


def random_walker_labels(
    image: np.ndarray, points: Points, config: RandomWalkerConfig = RandomWalkerConfig()
) -> PropagationResult:
    """Dense mask by the seeded random walker; ``segments[0]`` is the mask itself (one region
    per class: the walker has no superpixels)."""
    common.check_inputs(image, points)
    height, width = image.shape[:2]
    start = time.perf_counter()
    if len(points) == 0:
        mask = np.full((height, width), IGNORE, np.uint8)
    else:
        shape = common.working_shape(height, width, config.max_side)
        on_grid = points.resized((height, width), shape)
        pixel = on_grid.rows.astype(np.int64) * shape[1] + on_grid.cols
        seed_pixels, point_seed = np.unique(pixel, return_inverse=True)
        seed_class = common.majority_labels(point_seed, points.classes, seed_pixels.size)
        classes = np.unique(seed_class)
        if classes.size == 1:
            small = np.full(shape, classes[0], np.uint8)
        else:
            seeds = np.zeros(shape[0] * shape[1], np.int32)
            seeds[seed_pixels] = np.searchsorted(classes, seed_class) + 1  # 0: unseeded
            lab = rgb2lab(common.resize_image(image, shape))
            walked = random_walker(
                lab,
                seeds.reshape(shape),
                beta=config.beta,
                mode="bf" if config.solver == "direct" else "cg_j",
                tol=config.tolerance,
                channel_axis=-1,
            )
            small = classes[walked - 1].astype(np.uint8)
        mask = common.resample_nearest(small, (height, width))
    return common.baseline_result(
        mask=mask,
        agreement=(mask != IGNORE).astype(np.uint8),
        segments=mask[None].astype(np.int32),
        timings={"random_walker": time.perf_counter() - start},
    )
