"""Where to label next: pixels where the ensemble disagrees most and no point is near.

The 2024 follow-up's idea: feature uncertainty plus spatial spread. A pixel's score is the local
ensemble disagreement plus, when features are given, how far its feature is from the nearest
labelled point's feature (normalised to [0, 1]); pixels within ``min_distance`` of an existing or
already chosen point are never proposed, and among the rest a greedy pick prefers high score and
large distance to every point, so suggestions spread over the image.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch
from scipy.ndimage import distance_transform_edt, uniform_filter

from plas.labels.points import Points
from plas.report.uncertainty import disagreement


def default_min_distance(shape: tuple[int, int], existing: int, wanted: int) -> float:
    """Half the grid spacing that ``existing + wanted`` points would have over the image."""
    return 0.5 * float(np.sqrt(shape[0] * shape[1] / max(existing + wanted, 1)))


def feature_uncertainty(features: torch.Tensor | np.ndarray, points: Points) -> np.ndarray:
    """Distance of each pixel's feature [C, H, W] to the nearest point's feature, scaled to
    [0, 1] by its maximum: float32 [H, W]; all ones when there is no point."""
    features = torch.as_tensor(features).float()
    channels, height, width = features.shape
    if len(points) == 0:
        return np.ones((height, width), np.float32)
    pixels = features.reshape(channels, -1).T  # [N, C]
    anchors = features[:, torch.as_tensor(points.rows), torch.as_tensor(points.cols)].T  # [P, C]
    nearest = torch.cat([torch.cdist(chunk, anchors).min(dim=1).values for chunk in pixels.split(65536)])
    nearest = nearest.reshape(height, width).numpy()
    top = float(nearest.max())
    return (nearest / top if top > 0 else nearest).astype(np.float32)


def suggest_points(
    agreement: np.ndarray,
    num_members: int,
    existing: Points,
    n: int,
    *,
    features: torch.Tensor | np.ndarray | None = None,
    min_distance: float | None = None,
    feature_weight: float = 0.5,
    spread_weight: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (int64 [<= n]) of up to ``n`` pixels to label next, best first.

    Fewer than ``n`` come back when the image has no room left ``min_distance`` away from every
    point. Deterministic: ties go to the first pixel in row-major order.
    """
    height, width = agreement.shape
    radius = default_min_distance((height, width), len(existing), n) if min_distance is None else min_distance
    window = max(1, int(round(radius)))
    score = uniform_filter(disagreement(agreement, num_members), size=window, mode="nearest")  # [H, W]
    if features is not None:
        score = score + feature_weight * feature_uncertainty(features, existing)
    spacing = default_min_distance((height, width), len(existing), n) * 2
    taken = np.zeros((height, width), bool)
    taken[existing.rows, existing.cols] = True
    distance = (
        distance_transform_edt(~taken) if taken.any() else np.full((height, width), np.inf)
    )  # [H, W] to the nearest point so far
    rows_grid, cols_grid = np.mgrid[:height, :width]
    chosen_rows, chosen_cols = [], []
    for _ in range(n):
        allowed = distance >= max(radius, 1e-9)
        if not allowed.any():
            break
        spread = np.minimum(distance, spacing) / spacing
        ranked = np.where(allowed, score + spread_weight * spread, -np.inf)
        row, col = np.unravel_index(int(np.argmax(ranked)), ranked.shape)
        chosen_rows.append(row)
        chosen_cols.append(col)
        distance = np.minimum(distance, np.hypot(rows_grid - row, cols_grid - col))
    return np.array(chosen_rows, np.int64), np.array(chosen_cols, np.int64)


def suggestions_frame(image: str, rows: np.ndarray, cols: np.ndarray) -> pd.DataFrame:
    """Suggested points as a points DataFrame for plas.labels.coralnet.write_coralnet_points;
    ``label_code`` is empty, so a CoralNet upload creates points to annotate, not annotations."""
    return pd.DataFrame({"image": image, "row": rows, "column": cols, "label_code": ""})
