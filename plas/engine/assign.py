"""Hard superpixels: every full-resolution pixel to its most probable centre, then connected
segments with the small ones merged away (except those that hold a point label)."""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage.measure import label as label_components

from plas.engine.features import FullResolutionFeatures
from plas.engine.superpixels import feature_scale

TILE = 32  # pixels per side of a block that shares one candidate list
CANDIDATES = 32  # centres scored per block, nearest first in X, Y
CERTIFICATE_MARGIN = 1e-2  # float32 slack before a pixel is re-scored against every centre


def assign_pixels(
    source: FullResolutionFeatures,
    centres: torch.Tensor,
    sigma_xy: torch.Tensor,
    sigma_t: torch.Tensor,
) -> torch.Tensor:
    """Index of the most probable centre of every pixel for each member: int32 [M, H * W].

    argmax_i mu_pi is the argmax of the linear score F_p . w_i + b_i (:func:`membership_logits`).
    Each TILE x TILE block of pixels scores only the CANDIDATES centres nearest to it in X, Y.
    The feature term is <= 0, so an outside centre can only win where its position term alone
    beats the best candidate's full logit; such pixels (a few %) are scored against every
    centre. The result is the full argmax, without an [N, K] score tensor per member.
    ``centres [M, K, 2 + C_T]``, sigmas [M].
    """
    members, k, dims = centres.shape
    device = centres.device
    scale = feature_scale(centres, sigma_xy, sigma_t)  # [M, 1, D]
    inv_xy, inv_t = scale[:, 0, 0], scale[:, 0, -1]  # [M]
    weights = centres * scale  # [M, K, D]
    bias = -0.5 * (centres.square() * scale).sum(-1)  # [M, K]
    count = min(CANDIDATES, k)
    width, tiles_x = source.width, math.ceil(source.width / TILE)
    padded = tiles_x * TILE
    x_edges = torch.cat((source.x, source.x[-1:].expand(padded - width))).view(tiles_x, TILE)
    x_range = x_edges.amin(1), x_edges.amax(1)  # [tiles_x] each
    labels = torch.empty(source.height, width, members, dtype=torch.int32, device=device)
    band = torch.zeros(TILE, padded, dims + 2, device=device)  # X, Y, T, |X|^2, |T|^2
    for start, xy, features in source.bands(rows=TILE):
        rows, top = xy.shape[0] // width, start // width
        band[rows:] = 0
        band[:rows, :width, :2] = xy.view(rows, width, 2)
        band[:rows, :width, 2:dims] = features.view(rows, width, -1)
        band[:rows, :width, dims] = xy.square().sum(-1).view(rows, width)
        band[:rows, :width, dims + 1] = features.square().sum(-1).view(rows, width)
        tiled = (
            band.view(TILE, tiles_x, TILE, dims + 2)
            .transpose(0, 1)
            .reshape(tiles_x, TILE * TILE, dims + 2)
        )
        pixels, norms = tiled[..., :dims], tiled[..., dims:]
        y_range = source.y[top], source.y[top + rows - 1]
        gap = _squared_gap(centres[..., :2], x_range, y_range)  # [M, tiles_x, K]
        nearest = gap.topk(min(count + 1, k), dim=-1, largest=False)
        candidates = nearest.indices[..., :count].transpose(0, 1)  # [tiles_x, M, L]
        member_of = torch.arange(members, device=device)[None, :, None]
        scores = torch.baddbmm(
            bias[member_of, candidates].reshape(tiles_x, 1, members * count),
            pixels,
            weights[member_of, candidates].reshape(tiles_x, members * count, dims).transpose(1, 2),
        ).view(tiles_x, TILE * TILE, members, count)
        best, local = scores.max(dim=-1)  # [tiles_x, T*T, M]
        winner = torch.gather(candidates, 2, local.transpose(1, 2)).transpose(1, 2)
        if count < k:
            # The per-pixel terms the scores leave out, to compare with a position-only bound.
            constant = 0.5 * (norms[..., :1] * inv_xy + norms[..., 1:] * inv_t)  # [tiles_x, T*T, M]
            outside = -0.5 * nearest.values[..., count].T * inv_xy  # [tiles_x, M]
            doubtful = best - constant <= outside[:, None, :] + CERTIFICATE_MARGIN
            for member in range(members):
                tile, position = torch.nonzero(doubtful[..., member], as_tuple=True)
                if tile.numel():
                    full = torch.addmm(bias[member], pixels[tile, position], weights[member].T)
                    winner[tile, position, member] = full.argmax(-1)
        untiled = winner.view(tiles_x, TILE, TILE, members).transpose(0, 1)
        labels[top : top + rows] = untiled.reshape(TILE, padded, members)[:rows, :width].int()
    return labels.view(-1, members).T


def _squared_gap(
    centre_xy: torch.Tensor,
    x_range: tuple[torch.Tensor, torch.Tensor],
    y_range: tuple[torch.Tensor, torch.Tensor],
) -> torch.Tensor:
    """Smallest squared X, Y distance from each centre [M, K, 2] to each tile's box: [M, T, K]."""
    x_low, x_high = x_range[0][None, :, None], x_range[1][None, :, None]
    cx, cy = centre_xy[:, None, :, 0], centre_xy[:, None, :, 1]
    gap_x = (x_low - cx).clamp_min(0) + (cx - x_high).clamp_min(0)
    gap_y = (y_range[0] - cy).clamp_min(0) + (cy - y_range[1]).clamp_min(0)
    return gap_x.square() + gap_y.square()


def connected_segments(
    labels: np.ndarray, protected_pixels: np.ndarray, min_size: int
) -> np.ndarray:
    """Connected segments (4-connectivity) of a hard assignment [H, W], ids 0..S-1 (int32).

    A segment smaller than ``min_size`` pixels merges into the neighbour it shares the longest
    border with, repeatedly, until none is left, except a segment holding one of the flat
    ``protected_pixels`` (a point label): it is never merged away, so no label is lost.
    """
    segments = label_components(labels, background=-1, connectivity=1).astype(np.int64) - 1
    protected_pixels = np.asarray(protected_pixels, dtype=np.int64)
    while True:
        count = int(segments.max()) + 1
        sizes = np.bincount(segments.ravel(), minlength=count)
        mergeable = sizes < min_size
        mergeable[segments.ravel()[protected_pixels]] = False
        if not mergeable.any() or count == 1:
            break
        source, target, border = _borders(segments, mergeable)
        if source.size == 0:
            break
        # Longest shared border first, then the larger neighbour, then the lower id.
        order = np.lexsort((target, -sizes[target], -border, source))
        source, target = source[order], target[order]
        first = np.flatnonzero(np.r_[True, source[1:] != source[:-1]])
        edges = coo_matrix(
            (np.ones(first.size), (source[first], target[first])), shape=(count, count)
        )
        _, merged = connected_components(edges, directed=False)
        segments = merged[segments]
    return segments.astype(np.int32)


def _borders(segments: np.ndarray, mergeable: np.ndarray):
    """(segment, neighbour, shared border length) for every mergeable segment's neighbours."""
    pairs = []
    for a, b in (
        (segments[:, :-1], segments[:, 1:]),
        (segments[:-1, :], segments[1:, :]),
    ):
        a, b = a.ravel(), b.ravel()
        differ = a != b
        a, b = a[differ], b[differ]
        pairs.append(np.stack((a, b))[:, mergeable[a]])
        pairs.append(np.stack((b, a))[:, mergeable[b]])
    pairs = np.concatenate(pairs, axis=1)
    count = mergeable.size
    keys, border = np.unique(pairs[0] * count + pairs[1], return_counts=True)
    return keys // count, keys % count, border
