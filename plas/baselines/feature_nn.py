"""Feature nearest neighbour: every pixel takes the class of the point whose encoder feature is
closest (Euclidean) to its own.

The idea of the 2024 follow-up work (which used DINOv2 features); here the project's own encoder
(plas.engine.features), since no pretrained weights can be downloaded. With ``position_weight``
> 0 the distance also counts pixel position, in the space PLAS's soft membership uses:
features / sigma_feature and x, y in superpixel-grid units / sigma_xy (weighted). With a
random-init encoder the features alone are weak on reef photos; the joint space is much
stronger (method "feature-xy-nn"). Features are computed on the engine's processing resolution
(``EngineConfig.max_side``) and the labels looked up at full resolution.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from plas.baselines import common
from plas.config import EngineConfig, MemberConfig
from plas.engine.features import pixel_features
from plas.engine.grid import grid_for
from plas.engine.result import PropagationResult
from plas.labels import IGNORE
from plas.labels.points import Points

PIXELS_PER_CHUNK = 65536


def nearest_feature_index(features: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """For each pixel feature [N, C], the index of the closest anchor feature [P, C]: int64 [N].

    |f - a|^2 = |f|^2 - 2 f.a + |a|^2 and |f|^2 is the same for every anchor, so the argmin of
    |a|^2 - 2 f.a suffices; chunked so that the [chunk, P] matrix stays small.
    """
    anchor_norms = (anchors * anchors).sum(dim=1)  # [P]
    return torch.cat(
        [
            (anchor_norms[None, :] - 2.0 * chunk @ anchors.T).argmin(dim=1)  # [chunk]
            for chunk in features.split(PIXELS_PER_CHUNK)
        ]
    )


def feature_nearest_neighbour(
    image: np.ndarray,
    points: Points,
    *,
    encoder: torch.nn.Module,
    config: EngineConfig = EngineConfig(),
    device: str | torch.device = "cpu",
    position_weight: float = 0.0,
    bandwidths: MemberConfig = MemberConfig(),
) -> PropagationResult:
    """Dense mask by nearest point in feature space (plus position when ``position_weight`` >
    0, scaled by ``bandwidths``); ``segments[0]`` = the index of that point."""
    common.check_inputs(image, points)
    start = time.perf_counter()
    space = feature_space(
        image, encoder=encoder, config=config, device=device,
        position_weight=position_weight, bandwidths=bandwidths,
    )  # fmt: skip
    featured = time.perf_counter()
    result = nearest_in_space(space, points, image.shape[:2])
    result.timings = {"features": featured - start, "nearest": time.perf_counter() - featured}
    return result


def feature_space(
    image: np.ndarray,
    *,
    encoder: torch.nn.Module,
    config: EngineConfig = EngineConfig(),
    device: str | torch.device = "cpu",
    position_weight: float = 0.0,
    bandwidths: MemberConfig = MemberConfig(),
) -> torch.Tensor:
    """The space the nearest point is looked up in, float32 [D, h, w] at the working size: the
    encoder features / sigma_feature and, when ``position_weight`` > 0, x, y / sigma_xy (weighted).
    It depends on the image only, so one image's space serves any number of point sets."""
    shape = common.working_shape(*image.shape[:2], config.max_side)
    with torch.no_grad():
        features = pixel_features(
            common.resize_image(image, shape), encoder, config, device
        ).float()
        if position_weight > 0:
            position = _grid_xy(shape, config, features.device) / bandwidths.sigma_xy  # [2, h, w]
            features = torch.cat([features / bandwidths.sigma_feature, position_weight * position])
    return features


def nearest_in_space(
    space: torch.Tensor, points: Points, full_shape: tuple[int, int]
) -> PropagationResult:
    """Every pixel of a ``full_shape`` image takes the class of the point nearest to it in
    ``space`` ([D, h, w] from :func:`feature_space`)."""
    if len(points) == 0:
        mask = np.full(full_shape, IGNORE, np.uint8)
        return common.baseline_result(
            mask, np.zeros_like(mask), np.full((1, *full_shape), -1, np.int32), {"nearest": 0.0}
        )
    shape = tuple(space.shape[1:])
    with torch.no_grad():
        on_grid = points.resized(full_shape, shape)
        rows, cols = on_grid.rows, on_grid.cols
        at = {"device": space.device}
        anchors = space[:, torch.as_tensor(rows, **at), torch.as_tensor(cols, **at)].T  # [P, D]
        pixels = space.flatten(1).T  # [h*w, D]
        nearest = nearest_feature_index(pixels, anchors).reshape(shape).cpu().numpy()  # [h, w]
    nearest = common.resample_nearest(nearest, full_shape).astype(np.int32)
    mask = points.classes.astype(np.uint8)[nearest]
    return common.baseline_result(
        mask=mask, agreement=np.ones(full_shape, np.uint8), segments=nearest[None], timings={}
    )


def _grid_xy(shape: tuple[int, int], config: EngineConfig, device: torch.device) -> torch.Tensor:
    """Pixel row and column in superpixel-grid units, as the engine scales them: [2, h, w]."""
    grid = grid_for(shape[0], shape[1], config.num_superpixels)
    rows = torch.arange(shape[0], device=device, dtype=torch.float32) * grid.y_scale  # [h]
    cols = torch.arange(shape[1], device=device, dtype=torch.float32) * grid.x_scale  # [w]
    return torch.stack(torch.meshgrid(rows, cols, indexing="ij"))
