"""Superpixel Sampling Network iterations and losses (Jampani et al., ECCV 2018).

Pixels live in the space the engine measures membership in: X, Y in superpixel-grid units over
``sqrt(2) sigma_xy`` and the encoder's per-image normalised features over ``sqrt(2) sigma_feature``
(a member's bandwidths), so ``softmax(-|F_p - S_i|^2)`` is the engine's soft membership and an
encoder trained here sharpens the distances the engine uses. Every centre competes for every
pixel (with about 100 centres the full [N, K] matrix is cheap; SSN's 9-neighbour restriction is
only a speed-up).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from plas.config import EngineConfig, MemberConfig
from plas.engine.features import encode, pixel_xy
from plas.engine.grid import Grid
from plas.engine.superpixels import initial_centres
from plas.labels import IGNORE

# Guards the division by a superpixel's label mass and the log of a reconstructed probability.
EPS = 1e-8


@dataclass(frozen=True)
class SoftSuperpixels:
    """``assignment`` Q [B, N, K] (rows sum to 1) and ``centres`` S [B, K, D], the Q-weighted
    means of the pixel features after the last iteration."""

    assignment: torch.Tensor
    centres: torch.Tensor


def ssn_features(
    images: torch.Tensor,
    grid: Grid,
    encoder: Callable[[torch.Tensor], torch.Tensor],
    config: EngineConfig,
    bandwidths: MemberConfig,
) -> torch.Tensor:
    """Pixel vectors F of uint8 [B, H, W, 3] images, float [B, N, 2 + C_T]: X, Y, then the
    features as the engine builds them (:func:`plas.engine.features.encode`), both scaled by
    the bandwidths. Differentiable when ``encoder`` is a module in a grad context."""
    features = encode(images, grid, encoder, config)  # [B, N, C_T]
    xy = pixel_xy(grid, images.device) / (math.sqrt(2) * bandwidths.sigma_xy)  # [N, 2]
    scaled = features / (math.sqrt(2) * bandwidths.sigma_feature)
    return torch.cat((xy.expand(features.shape[0], -1, -1), scaled), dim=2)


def soft_superpixels(features: torch.Tensor, grid: Grid, iterations: int) -> SoftSuperpixels:
    """Soft k-means from the grid cells' means: ``iterations`` times Q = softmax over centres
    of -|F_p - S_i|^2, then S = Q-weighted means. ``features`` [B, N, D], X and Y first."""
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    centres = initial_centres(features[0, :, :2], features[:, :, 2:], grid)  # [B, K, D]
    for _ in range(iterations):
        # -|F - S|^2 = 2 F.S - |S|^2 - |F|^2, and |F|^2 is the same for every centre.
        logits = 2 * features @ centres.transpose(1, 2) - centres.square().sum(-1)[:, None, :]
        assignment = torch.softmax(logits, dim=-1)  # [B, N, K]
        mass = assignment.sum(dim=1)[:, :, None]  # [B, K, 1]
        centres = assignment.transpose(1, 2) @ features / (mass + EPS)
    return SoftSuperpixels(assignment, centres)


def label_loss(
    assignment: torch.Tensor, classes: torch.Tensor, source: torch.Tensor, target: torch.Tensor
) -> torch.Tensor:
    """Cross-entropy of the classes at ``target`` pixels reconstructed from the ``source``
    pixels through the soft assignment; 0 when there is nothing to score.

    Each superpixel's label distribution is the Q-weighted class histogram of the source pixels
    (column-normalised Q^T L); a pixel's reconstruction is Q times those, renormalised (a pixel
    whose superpixels hold no source pixel still gets a distribution). A target whose class no
    source pixel of its image has cannot be reconstructed by any encoder and is not scored.
    ``assignment`` Q [B, N, K], ``classes`` int64 [B, N] (255 = none), ``source`` / ``target``
    bool [B, N]. Dense masks: source = target = labelled pixels. Points: disjoint input and
    held-out points.
    """
    known = classes != IGNORE
    num_classes = int(classes[known].max()) + 1 if known.any() else 1
    labelled = source & known
    onehot = torch.zeros(*classes.shape, num_classes, dtype=assignment.dtype, device=classes.device)
    onehot[labelled] = F.one_hot(classes[labelled], num_classes).to(onehot.dtype)  # [B, N, C]
    histogram = assignment.transpose(1, 2) @ onehot  # [B, K, C]
    mass = assignment.transpose(1, 2) @ labelled[:, :, None].to(assignment.dtype)  # [B, K, 1]
    reconstructed = assignment @ (histogram / (mass + EPS))  # [B, N, C]
    present = onehot.sum(dim=1) > 0  # [B, C]
    scored = target & known & present.gather(1, classes.clamp_max(num_classes - 1))
    if not scored.any():
        return assignment.sum() * 0
    chosen = reconstructed[scored]  # [T, C]
    true = chosen.gather(1, classes[scored][:, None]).squeeze(1)
    return -(torch.log(true + EPS) - torch.log(chosen.sum(dim=1) + EPS)).mean()


def compactness_loss(features: torch.Tensor, superpixels: SoftSuperpixels) -> torch.Tensor:
    """Mean squared distance between each pixel's X, Y and its Q-reconstructed X, Y (Q times
    the centres' X, Y), in the scaled units of ``features`` [B, N, D]."""
    reconstructed = superpixels.assignment @ superpixels.centres[:, :, :2]  # [B, N, 2]
    return (features[:, :, :2] - reconstructed).square().sum(-1).mean()
