"""Dense masks: read index PNGs and colour-coded masks, draw sparse points from them, colour them.

Pixel values are class indices into the survey's label set; 255 = unlabelled / ignore.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence

import numpy as np
from PIL import Image

from plas.images import ImageError, decoder_reason
from plas.labels import IGNORE
from plas.labels.labelset import Colour, LabelSet
from plas.labels.points import Points
from plas.seeds import derive_seed
from plas.sources import Source, describe, read_bytes

Palette = LabelSet | Sequence[Colour] | Mapping[Colour, int]


def _open(source: Source, name: str) -> Image.Image:
    label = describe(source, name)
    try:
        image = Image.open(io.BytesIO(read_bytes(source)))
        image.load()
    except Exception as error:  # noqa: BLE001
        raise ImageError(label, f"not a readable mask ({decoder_reason(error)})") from None
    return image


def read_index_mask(path: Source, *, name: str = "") -> np.ndarray:
    """``uint8 [H, W]`` class indices from a single-channel (or palette) PNG.

    An RGB file is accepted only when its three channels agree (a grey mask saved as RGB);
    otherwise it is a colour mask and needs :func:`read_colour_mask`.
    """
    label = describe(path, name)
    image = _open(path, name)
    if image.mode in ("L", "P", "1"):
        return np.asarray(image, dtype=np.uint8).copy()
    if image.mode in ("I", "I;16", "I;16B", "I;16L"):
        values = np.asarray(image)
        if values.min() < 0 or values.max() > 255:
            raise ImageError(
                label, f"index mask values {values.min()}..{values.max()} exceed 0..255"
            )
        return values.astype(np.uint8)
    if image.mode in ("RGB", "RGBA", "LA"):
        rgb = np.asarray(image.convert("RGB"))
        if np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 0], rgb[..., 2]):
            return rgb[..., 0].copy()
        raise ImageError(
            label, "an RGB mask with differing channels is a colour mask, not an index mask"
        )
    raise ImageError(label, f"unsupported mask mode {image.mode}")


def _palette_lookup(palette: Palette) -> dict[Colour, int]:
    if isinstance(palette, LabelSet):
        palette = palette.colours
    if isinstance(palette, Mapping):
        return {tuple(int(v) for v in colour): int(index) for colour, index in palette.items()}  # type: ignore[misc]
    return {tuple(int(v) for v in colour): index for index, colour in enumerate(palette)}  # type: ignore[misc]


def read_colour_mask(
    path: Source,
    palette: Palette,
    *,
    threshold: int | None | str = "auto",
    name: str = "",
) -> np.ndarray:
    """``uint8 [H, W]`` class indices from an RGB colour-coded mask.

    ``palette``: a LabelSet (its colours), colours in class order, or a colour -> class mapping.
    ``threshold``: each channel becomes 0 or 255 at this value before matching (SUIM masks need
    128: their anti-aliased edges hold in-between colours); ``"auto"`` thresholds at 128 when every
    palette channel is 0 or 255, else matches exactly. Unmatched pixels become 255.
    """
    lookup = _palette_lookup(palette)
    if threshold == "auto":
        binary = all(v in (0, 255) for colour in lookup for v in colour)
        threshold = 128 if binary else None
    rgb = np.asarray(_open(path, name).convert("RGB"), dtype=np.uint8)  # [H, W, 3]
    if threshold is not None:
        rgb = np.where(rgb >= int(threshold), 255, 0).astype(np.uint8)
    keys = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
    palette_keys = np.array([(r << 16) | (g << 8) | b for r, g, b in lookup], dtype=np.int32)
    classes = np.array(list(lookup.values()), dtype=np.uint8)
    order = np.argsort(palette_keys)
    palette_keys, classes = palette_keys[order], classes[order]
    at = np.clip(np.searchsorted(palette_keys, keys), 0, len(palette_keys) - 1)
    return np.where(palette_keys[at] == keys, classes[at], IGNORE).astype(np.uint8)


def sample_points(mask: np.ndarray, n: int, seed: int, ignore: int = IGNORE) -> Points:
    """``n`` points drawn uniformly, without replacement, from the pixels of ``mask`` (``uint8
    [H, W]``) that are not ``ignore``; all of them when fewer. Points come back in row-major order.

    The generator is seeded from ``seed`` and the mask's pixels (:func:`plas.seeds.derive_seed`),
    so the same mask and seed give the same points wherever they are drawn (ingest, ``plas
    sample-points``, benchmarks), and two masks of one run never share a sample pattern."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"sample_points needs a [H, W] mask, got shape {mask.shape}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    candidates = np.flatnonzero(mask.ravel() != ignore)
    rng = np.random.default_rng(derive_seed(seed, mask.astype(np.uint8, copy=False)))
    if n < candidates.size:
        candidates = np.sort(rng.choice(candidates, size=n, replace=False))
    rows, cols = np.divmod(candidates, mask.shape[1])
    return Points(rows=rows, cols=cols, classes=mask.ravel()[candidates])


def points_at(mask: np.ndarray, rows: np.ndarray, cols: np.ndarray, ignore: int = IGNORE) -> Points:
    """The mask's labels at the given pixels, as an annotator would give them: pixels that are
    ``ignore`` are dropped (no one can label them), the rest keep their order."""
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    classes = np.asarray(mask)[rows, cols]
    keep = classes != ignore
    return Points(rows=rows[keep], cols=cols[keep], classes=classes[keep])
