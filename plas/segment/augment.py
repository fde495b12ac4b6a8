"""Training crops and the paper's photometric/geometric augmentation.

Raine et al. train DeepLabv3+ with random horizontal and vertical flips and a random gain and
gamma in [0.8, 1.2]. :class:`ChannelJitter` adds a per-channel gain and offset (off by default):
EilatMixx's photos differ in white balance and exposure, so that a class's colour in one photo
is another class's in the next. Every random draw comes from a generator the caller passes in,
so a crop is a pure function of (seed, epoch, index) and a resumed run sees the same data it
would have seen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plas.labels import IGNORE

GAIN_RANGE = (0.8, 1.2)
GAMMA_RANGE = (0.8, 1.2)


def random_crop(
    image: np.ndarray, mask: np.ndarray, size: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A ``size`` x ``size`` window; sides shorter than ``size`` are padded (image 0, mask ignore).

    image uint8 [H, W, 3], mask uint8 [H, W] -> uint8 [S, S, 3], uint8 [S, S].
    """
    if image.shape[:2] != mask.shape:
        raise ValueError(f"image {image.shape[:2]} and mask {mask.shape} differ in size")
    height, width = mask.shape
    pad_h, pad_w = max(0, size - height), max(0, size - width)
    if pad_h or pad_w:
        image = np.pad(image, ((0, pad_h), (0, pad_w), (0, 0)))
        mask = np.pad(mask, ((0, pad_h), (0, pad_w)), constant_values=IGNORE)
        height, width = mask.shape
    top = int(rng.integers(0, height - size + 1))
    left = int(rng.integers(0, width - size + 1))
    return image[top : top + size, left : left + size], mask[top : top + size, left : left + size]


@dataclass(frozen=True)
class ChannelJitter:
    """A white-balance shift: each channel ``c`` becomes ``g_c * x + o_c`` (x in [0, 1]), with
    ``g_c`` drawn from [1 - gain, 1 + gain] and ``o_c`` from [-offset, offset]. Zero for both
    draws nothing, so crops are exactly those without it."""

    gain: float = 0.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.gain < 1.0 and 0.0 <= self.offset < 1.0):
            raise ValueError(f"channel gain and offset must be in [0, 1), got {self}")

    @property
    def active(self) -> bool:
        return self.gain > 0 or self.offset > 0

    def __call__(self, scaled: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """float32 [H, W, 3] in [0, 1] -> the same, shifted per channel and clipped."""
        if not self.active:
            return scaled
        gains = rng.uniform(1.0 - self.gain, 1.0 + self.gain, size=3).astype(np.float32)
        offsets = rng.uniform(-self.offset, self.offset, size=3).astype(np.float32)
        return np.clip(scaled * gains + offsets, 0.0, 1.0)


def augment(
    image: np.ndarray,
    mask: np.ndarray,
    rng: np.random.Generator,
    channel_jitter: ChannelJitter = ChannelJitter(),
) -> tuple[np.ndarray, np.ndarray]:
    """Random h/v flips (image and mask together), then gain and gamma, and the channel jitter
    if any, on the image only.

    image uint8 [H, W, 3], mask uint8 [H, W] -> float32 [H, W, 3] in [0, 1], uint8 [H, W].
    """
    if rng.random() < 0.5:
        image, mask = image[:, ::-1], mask[:, ::-1]
    if rng.random() < 0.5:
        image, mask = image[::-1], mask[::-1]
    gain = rng.uniform(*GAIN_RANGE)
    gamma = rng.uniform(*GAMMA_RANGE)
    scaled = image.astype(np.float32) / 255.0
    scaled = np.clip(gain * scaled, 0.0, 1.0) ** gamma
    scaled = channel_jitter(scaled, rng)
    return scaled.astype(np.float32), np.ascontiguousarray(mask)
