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

# Pixels per side of a block that shares one candidate list, and centres scored per block,
# nearest first in X, Y. The result is the full argmax whatever they are (up to float ties:
# 3e-6 of pixels). With 16 and 16 the certificate failed for 2-44 % of a tile's pixels, which
# were then scored against every centre: 0.28 s/image on average, 0.49 on the worst tile, where
# 32 and 32 took 0.19-0.20 with almost none re-scored (EilatMixx 690x460, ensemble, 12 tiles,
# one thread, Intel Xeon Ice Lake; an AMD EPYC had measured 0.175 against 0.216 earlier).
TILE = 32
CANDIDATES = 32
CERTIFICATE_MARGIN = 1e-2  # float32 slack before a pixel is re-scored against every centre


def assign_pixels(
    source: FullResolutionFeatures,
    centres: torch.Tensor,
    sigma_xy: torch.Tensor,
    sigma_t: torch.Tensor,
) -> torch.Tensor:
    """Index of the most probable centre of every pixel for each member: int32 [M, H * W].

    argmax_i mu_pi is the argmax of the linear score F_p . w_i + b_i, with w_i = s S_i and
    b_i = -|S_i|^2 s / 2 (the per-pixel terms of the distance cancel). Each TILE x TILE block of
    pixels scores only the CANDIDATES centres nearest to it in X, Y. The feature term of a logit
    is <= 0, so an outside centre can only win where its position term alone beats the best
    candidate's full logit; such pixels (a few %) are scored against every centre. The result is
    the full argmax, without an [N, K] score tensor per member.

    Scores are laid out [tile, member x candidate, pixel] so the argmax over candidates runs
    along a strided axis with the pixels vectorised. A block's pixel rows [T, X, Y, 1] are
    gathered straight into a buffer whose last column is 1, so one GEMM of depth C_T + 3 gives
    the whole score (the last block repeats the image's last column as padding).
    ``centres [M, K, 2 + C_T]``, sigmas [M].
    """
    members, k, dims = centres.shape
    channels = dims - 2
    device = centres.device
    scale = feature_scale(centres, sigma_xy, sigma_t)  # [M, 1, D]
    inv_xy, inv_t = scale[:, 0, 0], scale[:, 0, -1]  # [M]
    weights = centres * scale  # [M, K, D]
    bias = -0.5 * (centres.square() * scale).sum(-1)  # [M, K]
    # The score's coefficients in the order of a pixel row [T, X, Y, 1]: one GEMM per band.
    coefficients = torch.cat((weights[..., 2:], weights[..., :2], bias[..., None]), dim=-1)
    count = min(CANDIDATES, k)
    width, tiles_x = source.width, math.ceil(source.width / TILE)
    slot_columns = torch.arange(tiles_x * TILE, device=device).clamp_max(width - 1)
    slot_columns = slot_columns.view(tiles_x, TILE)  # image column of every slot of a block
    x_range = source.x[slot_columns].amin(1), source.x[slot_columns].amax(1)  # [tiles_x] each
    member_of = torch.arange(members, device=device)[None, :, None]
    labels = torch.empty(members, source.height * width, dtype=torch.int32, device=device)
    # Buffers for the largest band, viewed smaller for the last: no per-band allocation. The
    # pixel rows' last column stays 1; T and X, Y are gathered into the others in place.
    band_slots = tiles_x * TILE * TILE
    row_buffer = torch.ones(band_slots, channels + 3, device=device)
    score_buffer = torch.empty(band_slots * members * count, device=device)
    for start, xy, features in source.bands(rows=TILE):
        rows, top = xy.shape[0] // width, start // width
        band_rows = torch.arange(rows, device=device)[None, :, None] * width
        slots = (band_rows + slot_columns[:, None, :]).reshape(-1)  # [tiles_x * rows * TILE]
        pixel_rows = row_buffer[: slots.numel()]
        torch.index_select(features, 0, slots, out=pixel_rows[:, :channels])
        torch.index_select(xy, 0, slots, out=pixel_rows[:, channels : channels + 2])
        pixel_rows = pixel_rows.view(tiles_x, rows * TILE, -1)  # [tiles_x, pixels, T X Y 1]
        pixel_t, pixel_xy = pixel_rows[..., :channels], pixel_rows[..., channels : channels + 2]
        y_range = source.y[top], source.y[top + rows - 1]
        gap = _squared_gap(centres[..., :2], x_range, y_range)  # [M, tiles_x, K]
        nearest = gap.topk(min(count + 1, k), dim=-1, largest=False)
        candidates = nearest.indices[..., :count].transpose(0, 1)  # [tiles_x, M, L]
        chosen = coefficients[member_of, candidates].reshape(tiles_x, members * count, -1)
        scores = score_buffer[: tiles_x * members * count * rows * TILE]
        scores = torch.bmm(
            chosen,
            pixel_rows.transpose(1, 2),
            out=scores.view(tiles_x, members * count, rows * TILE),
        )  # [tiles_x, M * L, pixels]
        best, local = scores.view(tiles_x, members, count, -1).max(dim=2)  # [tiles_x, M, pixels]
        winner = torch.gather(candidates, 2, local)
        if count < k:
            # The per-pixel terms the scores leave out, to compare with a position-only bound.
            xy_norms = pixel_xy.square().sum(-1)[:, None, :]  # [tiles_x, 1, pixels]
            t_norms = torch.linalg.vector_norm(pixel_t, dim=-1).square_()[:, None, :]
            constant = 0.5 * (xy_norms * inv_xy[:, None] + t_norms * inv_t[:, None])
            outside = -0.5 * nearest.values[..., count].T * inv_xy  # [tiles_x, M]
            doubtful = best - constant <= outside[..., None] + CERTIFICATE_MARGIN
            for member in range(members):
                tile, position = torch.nonzero(doubtful[:, member], as_tuple=True)
                if tile.numel():
                    full = pixel_rows[tile, position] @ coefficients[member].T
                    winner[tile, member, position] = full.argmax(-1)
        labels[:, start + slots] = winner.transpose(0, 1).reshape(members, -1).int()
    return labels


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
    segments = (
        label_components(labels, background=-1, connectivity=1).astype(np.int64, copy=False) - 1
    )
    protected_pixels = np.asarray(protected_pixels, dtype=np.int64)
    while True:
        count = int(segments.max()) + 1
        sizes = np.bincount(segments.ravel(), minlength=count)
        mergeable = sizes < min_size
        mergeable[segments.ravel()[protected_pixels]] = False
        if not mergeable.any() or count == 1:
            break
        source, target, border = kept_borders(segments, mergeable)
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


def segment_borders(segments: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(segment, neighbour, shared border length in pixel edges), each pair in both directions,
    over 4-neighbours of ``segments [H, W]`` (ids 0..S-1)."""
    pairs = []
    for a, b in (
        (segments[:, :-1], segments[:, 1:]),
        (segments[:-1, :], segments[1:, :]),
    ):
        a, b = a.ravel(), b.ravel()
        differ = a != b
        a, b = a[differ], b[differ]
        pairs.extend((np.stack((a, b)), np.stack((b, a))))
    return _counted_pairs(np.concatenate(pairs, axis=1), int(segments.max()) + 1)


def kept_borders(
    segments: np.ndarray, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`segment_borders`' pairs whose first segment ``keep [S]`` marks, found from those
    segments' own pixels: a merge step keeps the small segments, about 12 % of the pixels at
    690x460, and visiting only theirs takes 6 ms where scanning the image takes 10."""
    height, width = segments.shape
    flat = segments.ravel()
    pixels = np.flatnonzero(keep[flat])
    rows, cols = np.divmod(pixels, width)
    pairs = []
    for inside, offset in (
        (cols < width - 1, 1),
        (cols > 0, -1),
        (rows < height - 1, width),
        (rows > 0, -width),
    ):
        at = pixels[inside]
        own, other = flat[at], flat[at + offset]
        differ = own != other
        pairs.append(np.stack((own[differ], other[differ])))
    return _counted_pairs(np.concatenate(pairs, axis=1), int(segments.max()) + 1)


def _counted_pairs(pairs: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distinct (first, second) columns of ``pairs [2, n]`` (ids < ``count``), in order, and
    how often each occurs."""
    pairs = pairs.astype(np.int64)
    keys, border = np.unique(pairs[0] * count + pairs[1], return_counts=True)
    return keys // count, keys % count, border
