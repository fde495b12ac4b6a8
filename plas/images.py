"""Decode survey images into RGB arrays, defensively.

Survey archives hold JPEG, PNG and TIFF from many cameras: EXIF orientation must be applied (or a
point's row/column lands on the wrong pixel), greyscale/RGBA/16-bit images must become 8-bit RGB,
and a truncated file or a decompression bomb must be refused with a reason, never half-decoded.
"""

from __future__ import annotations

import io
import os
import re
import warnings
from collections.abc import Iterable
from pathlib import Path

import fsspec
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from plas.sources import Source, describe, read_bytes

# What counts as an image (or mask) file everywhere: folders, archives, the CLI. Lower case.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


def decoder_reason(error: Exception) -> str:
    """The decoder's message without object addresses, so one bad file always reads the same."""
    if isinstance(error, UnidentifiedImageError):
        return "unknown or corrupt image format"
    return re.sub(r"\s*<[^>]*>", "", str(error)).strip() or type(error).__name__


class ImageError(ValueError):
    """An image that cannot be used; the message names the file and the reason."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


def image_size(source: Source, *, name: str = "") -> tuple[int, int]:
    """(height, width) as displayed (after EXIF rotation), read from the header only."""
    label = describe(source, name)
    try:
        with Image.open(io.BytesIO(read_bytes(source))) as image:
            width, height = image.size
            orientation = image.getexif().get(0x0112, 1)
    except Exception as error:  # noqa: BLE001 - any decoder failure means "not an image"
        raise ImageError(label, f"not a readable image ({decoder_reason(error)})") from None
    return (width, height) if orientation in (5, 6, 7, 8) else (height, width)


def _decoded(data: bytes, label: str, max_pixels: int | None) -> Image.Image:
    """A fully decoded Pillow image, after the pixel limit was checked on the header."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            image = Image.open(io.BytesIO(data))
    except Image.DecompressionBombError as error:
        raise ImageError(label, f"too many pixels (possible decompression bomb): {error}") from None
    except Exception as error:  # noqa: BLE001
        raise ImageError(label, f"not a readable image ({decoder_reason(error)})") from None
    width, height = image.size
    if max_pixels is not None and width * height > max_pixels:
        image.close()
        raise ImageError(
            label,
            f"too many pixels: {width}x{height} = {width * height:,} > limit {max_pixels:,} "
            "(possible decompression bomb)",
        )
    try:
        image.load()
    except Exception as error:  # noqa: BLE001
        image.close()
        reason = decoder_reason(error)
        kind = "truncated" if "truncated" in reason.lower() else "corrupt"
        raise ImageError(label, f"{kind} image ({reason})") from None
    return image


def read_image(source: Source, *, max_pixels: int | None = None, name: str = "") -> np.ndarray:
    """Decode ``source`` to ``uint8 [H, W, 3]`` with EXIF orientation applied.

    Raises :class:`ImageError` for corrupt or truncated files and for images with more than
    ``max_pixels`` pixels (checked from the header, before any pixel is decoded).
    """
    label = describe(source, name)
    with _decoded(read_bytes(source), label, max_pixels) as image:
        try:
            return _to_rgb(ImageOps.exif_transpose(image))
        except Exception as error:  # noqa: BLE001
            raise ImageError(label, f"corrupt image ({decoder_reason(error)})") from None


def verify_image(
    source: Source, *, max_pixels: int | None = None, name: str = ""
) -> tuple[int, int]:
    """(height, width) as displayed, after decoding every pixel once (which is what proves a
    file is not truncated), without building the RGB array; raises :class:`ImageError`."""
    label = describe(source, name)
    with _decoded(read_bytes(source), label, max_pixels) as image:
        width, height = image.size
        orientation = image.getexif().get(0x0112, 1)
    return (width, height) if orientation in (5, 6, 7, 8) else (height, width)


def _to_rgb(image: Image.Image) -> np.ndarray:
    """8-bit RGB from any Pillow mode; 16-bit and float images are scaled, alpha dropped."""
    if image.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
        values = np.asarray(image, dtype=np.float64)
        top = 65535.0 if image.mode.startswith("I;16") else max(float(values.max()), 1.0)
        grey = np.clip(values / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    if image.mode == "P" and "transparency" in image.info:
        image = image.convert("RGBA")
    return np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))


def write_png(path: str | Path, array: np.ndarray) -> None:
    """Write ``uint8 [H, W]`` (index/grey) or ``uint8 [H, W, 3]`` (RGB) as a PNG (path or URL)."""
    array = np.asarray(array)
    if array.dtype != np.uint8:
        raise ValueError(f"write_png needs uint8, got {array.dtype}")
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (3, 4)):
        raise ValueError(f"write_png needs [H, W] or [H, W, 3|4], got shape {array.shape}")
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    target = str(path)
    if "://" not in target:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
    with fsspec.open(target, "wb") as handle:
        handle.write(buffer.getvalue())


def write_png_atomic(path: Path, array: np.ndarray) -> None:
    """Write a PNG under a temporary name and rename it, so a crash never leaves a half mask
    that a later run would skip as done."""
    partial = path.with_name(f".{path.stem}.partial.png")
    write_png(partial, array)
    os.replace(partial, path)


def list_images(folder: Path) -> dict[str, Path]:
    """Image (or mask) files directly in ``folder`` by file name, sorted."""
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder")
    return {
        path.name: path
        for path in sorted(folder.iterdir())
        if path.is_file()
        and path.suffix.lower() in IMAGE_SUFFIXES
        and not path.name.startswith(".")
    }


def match_images(
    names: Iterable[str], images: dict[str, Path]
) -> tuple[dict[str, Path], list[str]]:
    """Point-file image names -> image files: the exact file name, else a unique stem match
    (CoralNet names may carry another extension than the files at hand)."""
    by_stem: dict[str, list[Path]] = {}
    for path in images.values():
        by_stem.setdefault(path.stem, []).append(path)
    matched: dict[str, Path] = {}
    missing: list[str] = []
    for name in names:
        base = Path(name).name
        candidates = by_stem.get(Path(base).stem, [])
        if base in images:
            matched[name] = images[base]
        elif len(candidates) == 1:
            matched[name] = candidates[0]
        else:
            missing.append(name)
    return matched, missing
