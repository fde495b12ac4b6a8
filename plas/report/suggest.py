"""Where to label next: representatives of what no labelled point covers yet.

The engine gives an unlabelled region the class of a similar labelled one, so a region like no
labelled point (a rare class, a distant patch of substrate) is what it gets wrong, and a point
there helps most; another point beside one that exists adds little. Suggestions therefore cover
the image in the engine's own joint space: position in superpixel-grid units over ``sigma_xy``
and encoder features over ``sigma_feature`` (scaled by ``feature_weight``), as in
:mod:`plas.engine.propagate`. Pixels on a regular lattice are clustered by k-means in which the
existing points are fixed centres and ``n`` new centres move (seeded k-means++ start); each new
centre's cluster is a region that no existing point represents, and its suggestion is the
cluster's medoid: the lattice pixel nearest the cluster mean, at least ``min_distance`` pixels
from every point. Larger clusters come first.

Measured by bench/suggest_points.py (47 EilatMixx tiles at 690x460, PLAS ensemble, 5 draws of 25
random points): +25 suggested gave 55.8 mIoU (std 0.9) with ``feature_weight`` chosen by 4-fold
photo-level cross-validation, +25 random 53.4 (std 1.4), +2.5 paired by draw (+0.6 to +3.7).
Weights 1.5, 3 and 6 score within 0.4 of each other; position alone (weight 0) was no better than
random in a smaller trial. The disagreement score this replaces (ensemble disagreement + feature
distance + spread) clustered its picks along boundaries inside labelled regions and did worse
than random points (53.5 vs 54.6-55.7 on other held-out tiles).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from plas.config import MemberConfig
from plas.engine.grid import Grid, grid_for
from plas.labels.points import Points

DEFAULT_MEMBER = MemberConfig()
LATTICE_PIXELS = 4000  # pixels clustered per image: enough for 50+ regions, fast on a CPU
KMEANS_ITERATIONS = 15


def default_min_distance(shape: tuple[int, int], existing: int, wanted: int) -> float:
    """Half the grid spacing that ``existing + wanted`` points would have over the image."""
    return 0.5 * float(np.sqrt(shape[0] * shape[1] / max(existing + wanted, 1)))


def lattice(
    shape: tuple[int, int], count: int = LATTICE_PIXELS
) -> tuple[np.ndarray, np.ndarray, int]:
    """Rows and columns (int64 [N], row-major) of about ``count`` pixels on a square lattice,
    and its step in pixels."""
    height, width = shape
    step = max(1, int(np.ceil(np.sqrt(height * width / count))))
    rows, cols = np.mgrid[step // 2 : height : step, step // 2 : width : step]
    return rows.ravel().astype(np.int64), cols.ravel().astype(np.int64), step


def window_means(
    features: torch.Tensor, rows: np.ndarray, cols: np.ndarray, size: int
) -> torch.Tensor:
    """Mean feature [N, C] of the ``size`` x ``size`` window around each pixel (shifted inside
    the image at its border), from [C, H, W]: clusters then follow regions, not pixel noise."""
    _, height, width = features.shape
    tops, lefts = np.clip(rows - size // 2, 0, height - 1), np.clip(cols - size // 2, 0, width - 1)
    return torch.stack(
        [features[:, top : top + size, left : left + size].mean(dim=(1, 2)) for top, left in zip(tops, lefts)]
    ) if len(rows) else features.new_zeros(0, features.shape[0])  # fmt: skip


def joint_space(
    rows: np.ndarray,
    cols: np.ndarray,
    features: torch.Tensor,
    grid: Grid,
    sigma_xy: float,
    sigma_feature: float,
    feature_weight: float,
) -> torch.Tensor:
    """[x, y] / sigma_xy and feature_weight * T / sigma_feature of pixels with features [N, C]:
    [N, 2 + C], x and y in superpixel-grid units as in the engine."""
    xy = torch.stack(
        (torch.as_tensor(cols) * grid.x_scale, torch.as_tensor(rows) * grid.y_scale), dim=1
    )
    return torch.cat((xy.float() / sigma_xy, features * (feature_weight / sigma_feature)), dim=1)


def _kmeans_new_centres(
    samples: torch.Tensor, fixed: torch.Tensor, n: int, seed: int
) -> torch.Tensor:
    """Cluster index of every sample ([N], int64; < len(fixed) means an existing point's cluster)
    after k-means with ``fixed`` [P, D] centres held still and ``n`` new ones moving."""
    generator = torch.Generator().manual_seed(seed)
    nearest = (
        torch.cdist(samples, fixed).min(dim=1).values ** 2
        if len(fixed)
        else torch.ones(len(samples))
    )  # [N] squared distance to the nearest centre so far
    new = []
    for _ in range(n):
        if float(nearest.sum()) <= 0:
            break
        pick = int(torch.multinomial(nearest, 1, generator=generator))
        new.append(samples[pick])
        nearest = torch.minimum(nearest, ((samples - samples[pick]) ** 2).sum(dim=1))
    centres = torch.cat((fixed, torch.stack(new))) if new else fixed
    assigned = torch.cdist(samples, centres).argmin(dim=1)
    for _ in range(KMEANS_ITERATIONS):
        for j in range(len(fixed), len(centres)):
            members = assigned == j
            if members.any():
                centres[j] = samples[members].mean(dim=0)
        update = torch.cdist(samples, centres).argmin(dim=1)
        if torch.equal(update, assigned):
            break
        assigned = update
    return assigned


def suggest_points(
    features: torch.Tensor | np.ndarray,
    existing: Points,
    n: int,
    *,
    num_superpixels: int = 100,
    sigma_xy: float = DEFAULT_MEMBER.sigma_xy,
    sigma_feature: float = DEFAULT_MEMBER.sigma_feature,
    feature_weight: float = 3.0,
    min_distance: float | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (int64 [<= n]) of up to ``n`` pixels to label next, best first.

    ``features``: the image's encoder features T, [C, H, W] (plas.engine.features.pixel_features);
    ``num_superpixels`` and the sigmas: the engine's, which fix the units of the joint space.
    Fewer than ``n`` come back when no cluster has a pixel ``min_distance`` away from every
    point. Deterministic for a given ``seed``.
    """
    features = torch.as_tensor(features).float()
    _, height, width = features.shape
    radius = (
        default_min_distance((height, width), len(existing), n)
        if min_distance is None
        else min_distance
    )
    rows, cols, step = lattice((height, width))
    embed = dict(grid=grid_for(height, width, num_superpixels), sigma_xy=sigma_xy,
                 sigma_feature=sigma_feature, feature_weight=feature_weight)  # fmt: skip
    samples = joint_space(rows, cols, window_means(features, rows, cols, step), **embed)  # [N, D]
    point_rows, point_cols = existing.rows.astype(np.int64), existing.cols.astype(np.int64)
    fixed = joint_space(
        point_rows, point_cols, window_means(features, point_rows, point_cols, step), **embed
    )
    assigned = _kmeans_new_centres(samples, fixed, n, seed).numpy()
    taken_rows, taken_cols = list(existing.rows), list(existing.cols)
    chosen_rows, chosen_cols = [], []
    sizes = np.bincount(assigned, minlength=len(existing) + n)[len(existing) :]  # new clusters
    for cluster in len(existing) + np.argsort(-sizes, kind="stable")[: np.count_nonzero(sizes)]:
        members = np.flatnonzero(assigned == cluster)
        spread = ((samples[members] - samples[members].mean(dim=0)) ** 2).sum(dim=1).numpy()
        for member in members[np.argsort(spread, kind="stable")]:
            row, col = rows[member], cols[member]
            if (
                not taken_rows
                or np.hypot(np.subtract(taken_rows, row), np.subtract(taken_cols, col)).min()
                >= radius
            ):
                chosen_rows.append(row)
                chosen_cols.append(col)
                taken_rows.append(row)
                taken_cols.append(col)
                break
    return np.array(chosen_rows, np.int64), np.array(chosen_cols, np.int64)


def suggestions_frame(image: str, rows: np.ndarray, cols: np.ndarray) -> pd.DataFrame:
    """Suggested points as a points DataFrame for plas.labels.coralnet.write_coralnet_points;
    ``label_code`` is empty, so a CoralNet upload creates points to annotate, not annotations."""
    return pd.DataFrame({"image": image, "row": rows, "column": cols, "label_code": ""})
