"""Encoder training samples held in memory, and the seeded random crops drawn from them.

Crops of iteration ``i`` come from a generator seeded by (seed, i), so a resumed run draws what
an uninterrupted one would have drawn, and so does the held-out split of the points. Points are
split into several disjoint held-out parts at once (two halves at the default 0.5), each
predicted from all the other points: the encoder pass is the expensive part and is shared, so
every point is scored each iteration for the price of one split.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from plas.cache_keys import stable_hash
from plas.labels import IGNORE
from plas.labels.points import Points
from plas.segment.data import rescale_image, rescale_mask, scaled_size


@dataclass(frozen=True, eq=False)
class EncoderSample:
    """One image (uint8 [H, W, 3]) and its labels: a dense uint8 [H, W] mask (255 = unlabelled)
    or the image's sparse :class:`~plas.labels.points.Points`."""

    image: np.ndarray = field(repr=False)
    labels: np.ndarray | Points = field(repr=False)
    name: str = ""

    @property
    def kind(self) -> str:
        return "points" if isinstance(self.labels, Points) else "dense"


@dataclass(frozen=True)
class CropBatch:
    """``images`` uint8 [B, S, S, 3]; per pixel ``classes`` int64 [B, S * S] (255 = none);
    ``source`` and ``target`` bool [P, B, S * S]: per part P of the split, where labels go in
    and where they are scored (dense masks: one part, both every labelled pixel)."""

    images: torch.Tensor
    classes: torch.Tensor
    source: torch.Tensor
    target: torch.Tensor

    def crops(self, start: int, stop: int) -> CropBatch:
        """Crops ``start`` to ``stop`` (exclusive) of the batch."""
        part = slice(start, stop)
        return CropBatch(
            self.images[part], self.classes[part], self.source[:, part], self.target[:, part]
        )


def check_samples(samples: Sequence[EncoderSample], labels: str) -> None:
    """Every sample has labels of the configured kind, of the image's size."""
    if not samples:
        raise ValueError("encoder training needs at least one sample")
    for index, sample in enumerate(samples):
        name = sample.name or f"sample {index}"
        if sample.image.ndim != 3 or sample.image.shape[2] != 3 or sample.image.dtype != np.uint8:
            raise ValueError(
                f"{name}: image must be uint8 [H, W, 3], got {sample.image.dtype} "
                f"{sample.image.shape}"
            )
        if sample.kind != labels:
            raise ValueError(f"{name}: labels are {sample.kind} but the config asks for {labels}")
        if sample.kind == "dense" and sample.labels.shape != sample.image.shape[:2]:
            raise ValueError(
                f"{name}: mask {sample.labels.shape} and image "
                f"{sample.image.shape[:2]} differ in size"
            )


def rescaled(sample: EncoderSample, scale: float) -> EncoderSample:
    """The sample at ``scale``: image area-averaged, mask nearest, points moved to the pixel
    they fall in."""
    if scale == 1.0:
        return sample
    image = rescale_image(sample.image, scale)
    if isinstance(sample.labels, Points):
        full, shape = sample.image.shape[:2], scaled_size(*sample.image.shape[:2], scale)
        labels: np.ndarray | Points = sample.labels.resized(full, shape)
    else:
        labels = rescale_mask(sample.labels, scale)
    return EncoderSample(image, labels, sample.name)


def samples_hash(samples: Sequence[EncoderSample]) -> str:
    """SHA-256 over every image's and label's bytes, in order: the data part of the cache key."""
    arrays = []
    for sample in samples:
        arrays.append(sample.image)
        if isinstance(sample.labels, Points):
            arrays += [sample.labels.rows, sample.labels.cols, sample.labels.classes]
        else:
            arrays.append(sample.labels)
    return stable_hash(*arrays)


def crop_side(samples: Sequence[EncoderSample], crop_size: int) -> int:
    """One crop side for every batch: ``crop_size``, or the smallest image side if smaller."""
    return min([crop_size] + [min(s.image.shape[:2]) for s in samples])


def held_out_parts(held_out_fraction: float) -> int:
    """How many disjoint held-out parts of that share one split of the points yields."""
    return max(1, math.floor(1 / held_out_fraction + 1e-9))


def draw_batch(
    samples: Sequence[EncoderSample],
    side: int,
    batch_size: int,
    held_out_fraction: float,
    seed: int,
    iteration: int,
) -> CropBatch:
    """``batch_size`` random ``side``-square crops for ``iteration`` (see the module doc)."""
    rng = np.random.default_rng([seed, iteration])
    parts = held_out_parts(held_out_fraction)
    images, classes, sources, targets = [], [], [], []
    for _ in range(batch_size):
        sample = samples[int(rng.integers(len(samples)))]
        height, width = sample.image.shape[:2]
        top, left = int(rng.integers(height - side + 1)), int(rng.integers(width - side + 1))
        images.append(sample.image[top : top + side, left : left + side])
        if isinstance(sample.labels, Points):
            crop, source, target = _point_crop(
                sample.labels, top, left, side, held_out_fraction, parts, rng
            )
        else:
            crop = sample.labels[top : top + side, left : left + side].reshape(-1)
            source = target = (crop != IGNORE)[None]  # one part: every labelled pixel
        classes.append(crop)
        sources.append(source)
        targets.append(target)
    return CropBatch(
        images=torch.from_numpy(np.stack(images)),
        classes=torch.from_numpy(np.stack(classes)).long(),
        source=torch.from_numpy(np.stack(sources, axis=1)),
        target=torch.from_numpy(np.stack(targets, axis=1)),
    )


def _point_crop(
    points: Points,
    top: int,
    left: int,
    side: int,
    fraction: float,
    parts: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat label map of the points inside the crop (one point per pixel), and a fresh split:
    the shuffled points cut into ``parts`` held-out parts of ``fraction`` of them, each part's
    input being every other point (so at 0.5 both halves are predicted from each other). A
    crop with a single point only feeds it in. Input and held-out masks are [parts, S * S]."""
    rows, cols = points.rows - top, points.cols - left
    inside = (rows >= 0) & (rows < side) & (cols >= 0) & (cols < side)
    pixels, first = np.unique(rows[inside] * side + cols[inside], return_index=True)
    labels = np.full(side * side, IGNORE, np.uint8)
    labels[pixels] = points.classes[inside][first]
    count = len(pixels)
    held = min(max(round(fraction * count), 1), count - 1) if count >= 2 else 0
    order = pixels[rng.permutation(count)]
    target = np.zeros((parts, side * side), bool)
    source = np.zeros((parts, side * side), bool)
    for part in range(parts):
        chosen = order[part * held : (part + 1) * held]
        if len(chosen) == 0:
            break
        target[part, chosen] = True
        source[part, pixels] = True
        source[part, chosen] = False
    return labels, source, target
