"""Training samples and the torch Dataset that feeds DeepLabv3+.

A :class:`Sample` pairs an image source with a mask source. A source is either a path / fsspec
URL (read with :func:`plas.images.read_image` or :func:`plas.labels.masks.read_index_mask`) or a
zero-argument callable returning the array, so the same Dataset trains from a plain folder
(EilatMixx images + index masks) and from the catalogue + Zarr mask store (see
:mod:`plas.segment.catalog_data`). Callables must pickle (DataLoader workers): use small frozen
dataclasses such as :class:`PointMask`, never lambdas.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset, Sampler

from plas.images import IMAGE_SUFFIXES
from plas.labels import IGNORE
from plas.quarantine import Rejection
from plas.segment.augment import ChannelJitter, augment, random_crop
from plas.segment.encoders import Normalisation

ArraySource = str | Path | Callable[[], np.ndarray]


@dataclass(frozen=True)
class Sample:
    """One training/evaluation image: ``group`` is the split key (source photo, site, date)."""

    name: str
    image: ArraySource
    mask: ArraySource
    group: str
    image_id: str = ""
    survey: str = ""


@dataclass(frozen=True, eq=False)
class PointMask:
    """A mask that is ignore everywhere except at labelled points (held-out point evaluation)."""

    height: int
    width: int
    rows: np.ndarray = field(repr=False)  # int [P]
    cols: np.ndarray = field(repr=False)  # int [P]
    classes: np.ndarray = field(repr=False)  # int [P]

    def __call__(self) -> np.ndarray:
        mask = np.full((self.height, self.width), IGNORE, dtype=np.uint8)
        mask[self.rows, self.cols] = self.classes
        return mask


@dataclass(frozen=True, eq=False)
class InMemory:
    """An array already decoded (a propagated mask just computed, a cached validation image)."""

    array: np.ndarray = field(repr=False)

    def __call__(self) -> np.ndarray:
        return self.array


def in_memory(sample: Sample) -> Sample:
    """``sample`` with its image and mask decoded now and held in memory."""
    image, mask = load_pair(sample)
    return replace(sample, image=InMemory(image), mask=InMemory(mask))


def load_image(source: ArraySource) -> np.ndarray:
    """uint8 [H, W, 3] from a path, URL or callable."""
    if callable(source):
        return np.asarray(source(), dtype=np.uint8)
    from plas.images import read_image

    return read_image(source)


def load_mask(source: ArraySource) -> np.ndarray:
    """uint8 [H, W] class indices (255 = ignore) from a path, URL or callable."""
    if callable(source):
        return np.asarray(source(), dtype=np.uint8)
    from plas.labels.masks import read_index_mask

    return read_index_mask(source)


def load_pair(sample: Sample) -> tuple[np.ndarray, np.ndarray]:
    """Image and mask of ``sample``; a size mismatch is an error naming the sample."""
    image, mask = load_image(sample.image), load_mask(sample.mask)
    if image.shape[:2] != mask.shape:
        raise ValueError(
            f"{sample.name}: image is {image.shape[1]}x{image.shape[0]} but its mask is "
            f"{mask.shape[1]}x{mask.shape[0]}"
        )
    return image, mask


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    return max(1, round(height * scale)), max(1, round(width * scale))


def rescale_image(image: np.ndarray, scale: float) -> np.ndarray:
    """Area-averaged downscale of uint8 [H, W, 3] (no aliasing); scale 1 returns the input."""
    if scale == 1.0:
        return image
    height, width = scaled_size(*image.shape[:2], scale)
    resized = Image.fromarray(image).resize((width, height), Image.Resampling.BOX)
    return np.asarray(resized)


def rescale_mask(mask: np.ndarray, scale: float) -> np.ndarray:
    """Nearest-neighbour resize of a uint8 [H, W] class mask (classes are never blended)."""
    if scale == 1.0:
        return mask
    height, width = scaled_size(*mask.shape, scale)
    return np.asarray(Image.fromarray(mask).resize((width, height), Image.Resampling.NEAREST))


def folder_samples(
    images_dir: str | Path,
    masks_dir: str | Path,
    *,
    group_chars: int | None = 10,
) -> tuple[list[Sample], list[Rejection]]:
    """Pair every image with the index mask of the same stem (``<stem>.png``).

    ``group_chars``: the split key is the first N characters of the file name (EilatMixx: the
    source photo of a tile); None makes every image its own group. Images without a mask are
    returned as rejections; the rest carry on.
    """
    images_dir, masks_dir = Path(images_dir), Path(masks_dir)
    samples: list[Sample] = []
    rejections: list[Rejection] = []
    for path in sorted(images_dir.iterdir()):
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        mask_path = masks_dir / f"{path.stem}.png"
        if not mask_path.is_file():
            rejections.append(
                Rejection(str(images_dir), path.name, None, f"no mask {mask_path} for this image")
            )
            continue
        group = path.name[:group_chars] if group_chars else path.name
        samples.append(Sample(name=path.name, image=str(path), mask=str(mask_path), group=group))
    return samples, rejections


def split_by_group(
    samples: Sequence[Sample],
    *,
    validation_fraction: float = 0.25,
    validation_groups: Sequence[str] | None = None,
    seed: int = 0,
) -> tuple[list[Sample], list[Sample]]:
    """(train, validation) with every group wholly on one side: tiles of one photo never straddle.

    Either name the validation groups, or draw ``ceil(fraction * groups)`` of them with ``seed``
    (at least one, and at least one group left for training).
    """
    groups = sorted({sample.group for sample in samples})
    if validation_groups is None:
        if not 0.0 <= validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must be in [0, 1), got {validation_fraction}")
        count = math.ceil(validation_fraction * len(groups)) if validation_fraction else 0
        count = min(count, len(groups) - 1)
        order = np.random.default_rng(seed).permutation(len(groups))
        chosen = {groups[i] for i in order[:count]}
    else:
        chosen = set(validation_groups)
        unknown = chosen - set(groups)
        if unknown:
            raise ValueError(f"validation groups {sorted(unknown)} are not among {groups}")
    train = [s for s in samples if s.group not in chosen]
    validation = [s for s in samples if s.group in chosen]
    return train, validation


def group_folds(
    samples: Sequence[Sample], folds: int, *, seed: int = 0
) -> list[tuple[list[Sample], list[Sample]]]:
    """(train, validation) for each of ``folds`` folds: every group is validated in exactly one
    fold and is wholly on one side in every fold (cross-validation by source photo).

    The groups are shuffled as :func:`split_by_group` shuffles them with the same ``seed`` and
    dealt out in consecutive runs, so with ``folds = 1 / validation_fraction`` the first fold
    is that function's split: cross-validation scores include the fixed split's.
    """
    groups = sorted({sample.group for sample in samples})
    if not 2 <= folds <= len(groups):
        raise ValueError(f"folds must be between 2 and the {len(groups)} groups, got {folds}")
    order = np.random.default_rng(seed).permutation(len(groups))
    runs = np.array_split(order, folds)
    return [split_by_group(samples, validation_groups=[groups[i] for i in run]) for run in runs]


class CropDataset(Dataset):
    """Random augmented crops for training: ``crops_per_image`` per sample and epoch.

    Index ``epoch * len(self) + i`` (see :class:`EpochSampler`) draws crop ``i`` of that epoch
    from a generator seeded by (seed, epoch, i): what a crop looks like depends neither on the
    number of workers nor on whether the run was resumed. Decoded, rescaled pairs are cached per
    worker process (workers are persistent). Crops are normalised as the encoder expects.
    Only these training crops get ``channel_jitter``; validation and prediction read images
    as they are.
    """

    def __init__(
        self,
        samples: Sequence[Sample],
        *,
        crop_size: int,
        normalisation: Normalisation,
        scale: float = 1.0,
        crops_per_image: int = 1,
        seed: int = 0,
        cache: bool = True,
        channel_jitter: ChannelJitter = ChannelJitter(),
    ) -> None:
        if not samples:
            raise ValueError("no training samples")
        self.samples = list(samples)
        self.crop_size = crop_size
        self.normalisation = normalisation
        self.scale = scale
        self.crops_per_image = crops_per_image
        self.seed = seed
        self.cache = cache
        self.channel_jitter = channel_jitter
        self._cached: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.samples) * self.crops_per_image

    def pair(self, sample_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Rescaled (image uint8 [h, w, 3], mask uint8 [h, w]) of one sample."""
        if sample_index in self._cached:
            return self._cached[sample_index]
        image, mask = load_pair(self.samples[sample_index])
        pair = rescale_image(image, self.scale), rescale_mask(mask, self.scale)
        if self.cache:
            self._cached[sample_index] = pair
        return pair

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        epoch, item = divmod(index, len(self))
        rng = np.random.default_rng([self.seed, epoch, item])
        image, mask = self.pair(item % len(self.samples))
        image, mask = random_crop(image, mask, self.crop_size, rng)
        image, mask = augment(image, mask, rng, self.channel_jitter)
        return self.normalisation(image), torch.from_numpy(mask.astype(np.int64))  # [3,S,S], [S,S]


class EpochSampler(Sampler[int]):
    """Shuffled indices of one epoch, offset by ``epoch * size`` so the Dataset knows the epoch."""

    def __init__(self, size: int, seed: int) -> None:
        self.size = size
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.size

    def __iter__(self):
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.size)
        offset = self.epoch * self.size
        return iter(int(offset + i) for i in order)
