"""Image decoding: orientation, modes, and refusal of truncated, corrupt and oversized files."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from plas.images import ImageError, image_size, read_image, verify_image, write_png


def _jpeg_bytes(array: np.ndarray, **save) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="JPEG", quality=95, **save)
    return buffer.getvalue()


def bomb_png(width: int = 100_000, height: int = 100_000) -> bytes:
    """A tiny PNG whose header claims ``width x height`` pixels."""
    buffer = io.BytesIO()
    Image.new("L", (8, 8)).save(buffer, format="PNG")
    data = bytearray(buffer.getvalue())
    ihdr = struct.pack(">II", width, height) + bytes(data[24:29])
    data[16:29] = ihdr
    data[29:33] = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return bytes(data)


def test_real_jpeg(moorea_dir):
    path = next(iter(sorted((moorea_dir / "images").glob("*.jpg"))))
    image = read_image(path)
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image_size(path) == image.shape[:2]


def test_exif_orientation_applied():
    array = np.zeros((20, 40, 3), np.uint8)
    array[:, :10] = 255  # left band white
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise for display
    data = _jpeg_bytes(array, exif=exif.tobytes())
    image = read_image(data)
    assert image.shape == (40, 20, 3)
    assert image[:10].mean() > 200 and image[-10:].mean() < 50  # the band is now on top
    assert image_size(data) == (40, 20) == verify_image(data)


@pytest.mark.parametrize("mode", ["L", "RGBA", "P", "I;16"])
def test_modes_become_rgb(mode):
    source = Image.new("RGB", (6, 4), (120, 120, 120)).convert(mode if mode != "I;16" else "L")
    if mode == "I;16":
        source = Image.fromarray(np.full((4, 6), 65535, np.uint16))
    buffer = io.BytesIO()
    source.save(buffer, format="PNG")
    image = read_image(buffer.getvalue())
    assert image.shape == (4, 6, 3) and image.dtype == np.uint8
    if mode == "I;16":
        assert image.min() == 255


def test_tiff_reads(tmp_path):
    path = tmp_path / "x.tif"
    Image.new("RGB", (7, 5), (1, 2, 3)).save(path)
    assert read_image(path)[0, 0].tolist() == [1, 2, 3]


def test_truncated_jpeg_refused():
    data = _jpeg_bytes(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    with pytest.raises(ImageError, match=r"cut\.jpg: truncated"):
        read_image(data[: len(data) // 2], name="cut.jpg")
    with pytest.raises(ImageError, match="truncated"):
        verify_image(data[: len(data) // 2])


def test_corrupt_refused():
    with pytest.raises(ImageError, match="junk.png: not a readable image"):
        read_image(b"not an image at all", name="junk.png")


def test_pixel_limit_refuses_bomb_before_decoding():
    with pytest.raises(ImageError, match="too many pixels"):
        read_image(bomb_png(), max_pixels=50_000_000, name="bomb.png")
    assert read_image(bomb_png(8, 8), max_pixels=64).shape == (8, 8, 3)


def test_write_png_round_trip(tmp_path):
    mask = np.arange(12, dtype=np.uint8).reshape(3, 4)
    write_png(tmp_path / "sub" / "m.png", mask)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "sub" / "m.png")), mask)
    with pytest.raises(ValueError, match="uint8"):
        write_png(tmp_path / "bad.png", mask.astype(np.int64))
