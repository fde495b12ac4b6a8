"""SSN superpixels (Jampani et al., ECCV 2018), the paper's third comparison: hard superpixels
from the encoder, each taking the majority class of its points.

The soft iterations are the trainer's own (:func:`plas.encoder.ssn.soft_superpixels`), run in
inference mode on the engine's processing resolution (``EngineConfig.max_side``) with its
number of superpixels; every pixel of that image takes the centre with the largest Q. A
superpixel without points takes the class of the labelled superpixel whose centre (mean X, Y
and features, in the scaled space of the iterations) is nearest. Labels are looked up at full
resolution. Works with the seeded random encoder or trained weights (``EngineConfig.weights``).
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torch import nn

from plas.baselines import common
from plas.config import EngineConfig, MemberConfig
from plas.encoder.ssn import soft_superpixels, ssn_features
from plas.engine.features import inference_encoder
from plas.engine.grid import grid_for
from plas.engine.result import PropagationResult
from plas.labels import IGNORE
from plas.labels.points import Points

# SSN's test-time iteration count (it trains with 5).
INFERENCE_ITERATIONS = 10


def ssn_superpixels(
    image: np.ndarray,
    points: Points,
    *,
    encoder: nn.Module,
    config: EngineConfig = EngineConfig(),
    bandwidths: MemberConfig = MemberConfig(),
    device: str | torch.device = "cpu",
    iterations: int = INFERENCE_ITERATIONS,
) -> PropagationResult:
    """Dense mask from hard SSN superpixels; ``segments[0]`` = each pixel's superpixel."""
    common.check_inputs(image, points)
    full_shape = image.shape[:2]
    shape = common.working_shape(*full_shape, config.max_side)
    device = torch.device(device)
    start = time.perf_counter()
    grid = grid_for(*shape, config.num_superpixels)
    tensor = torch.from_numpy(np.array(common.resize_image(image, shape))).to(device)[
        None
    ]  # a writable copy
    with torch.inference_mode():
        fast = inference_encoder(encoder, config.precision, device)
        features = ssn_features(tensor, grid, fast, config, bandwidths)  # [1, N, D]
        superpixels = soft_superpixels(features, grid, iterations)
        segments = superpixels.assignment[0].argmax(dim=1).cpu().numpy()  # [N]
        centres = superpixels.centres[0].cpu().numpy()  # [K, D]
    segmented = time.perf_counter()
    on_grid = points.resized(full_shape, shape)
    rows, cols = on_grid.rows, on_grid.cols
    labels = common.majority_labels(
        segments[rows * shape[1] + cols], points.classes, grid.num_cells
    )
    labels = nearest_labelled(labels, centres)
    mask = labels[segments].reshape(shape)
    return common.baseline_result(
        mask=common.resample_nearest(mask, full_shape),
        agreement=common.resample_nearest((mask != IGNORE).astype(np.uint8), full_shape),
        segments=common.resample_nearest(segments.reshape(1, *shape).astype(np.int32), full_shape),
        timings={"superpixels": segmented - start, "vote": time.perf_counter() - segmented},
    )


def nearest_labelled(labels: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``labels`` uint8 [K] with every unlabelled superpixel given the label of the labelled one
    whose centre (``centres`` [K, D]) is nearest; all 255 stays all 255."""
    labelled = labels != IGNORE
    if labelled.all() or not labelled.any():
        return labels
    gaps = ((centres[~labelled, None, :] - centres[None, labelled, :]) ** 2).sum(-1)  # [U, L]
    filled = labels.copy()
    filled[~labelled] = labels[labelled][gaps.argmin(axis=1)]
    return filled
