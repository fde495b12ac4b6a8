"""Colour masks and overlays: label-set colours win, defaults are stable, points land where told."""

from __future__ import annotations

import numpy as np
import pytest

from plas.labels.labelset import LabelSet
from plas.labels.points import Points
from plas.report.overlay import (
    UNLABELLED_COLOUR,
    blend,
    colour_mask,
    default_palette,
    draw_points,
    overlay_panels,
    palette_for,
)


def test_default_palette_is_deterministic_and_distinct() -> None:
    first, again = default_palette(20), default_palette(20)
    assert first.dtype == np.uint8 and first.shape == (20, 3)
    assert np.array_equal(first, again)
    assert len({tuple(colour) for colour in first}) == 20
    # A shorter palette is a prefix of a longer one: class 3 keeps its colour whatever N is.
    assert np.array_equal(default_palette(5), first[:5])
    assert np.array_equal(palette_for(20)[:20], first)


def test_labelset_colours_are_used_and_missing_ones_defaulted() -> None:
    given = LabelSet(codes=("a", "b"), names=("A", "B"), colours=((10, 20, 30), (40, 50, 60)))
    table = palette_for(given)
    assert table.shape == (256, 3)
    assert tuple(table[0]) == (10, 20, 30) and tuple(table[1]) == (40, 50, 60)
    assert tuple(table[255]) == UNLABELLED_COLOUR

    bare = LabelSet.from_codes(["a", "b", "c"])  # no colours given: the label set defaults them
    assert np.array_equal(palette_for(bare)[:3], default_palette(3))
    assert tuple(palette_for(bare)[3]) == UNLABELLED_COLOUR


def test_colour_mask_maps_each_index_and_unlabelled() -> None:
    table = palette_for(3)
    mask = np.array([[0, 1], [2, 255]], np.uint8)
    rgb = colour_mask(mask, table)
    assert rgb.shape == (2, 2, 3)
    for (row, col), value in np.ndenumerate(mask):
        assert np.array_equal(rgb[row, col], table[value])
    assert tuple(rgb[1, 1]) == UNLABELLED_COLOUR


def test_blend_leaves_unlabelled_pixels_untouched() -> None:
    image = np.full((4, 4, 3), 200, np.uint8)
    mask = np.full((4, 4), 255, np.uint8)
    mask[:2] = 0
    out = blend(image, mask, palette_for(1), alpha=0.5)
    assert np.array_equal(out[2:], image[2:])
    expected = np.round(0.5 * 200 + 0.5 * palette_for(1)[0].astype(np.float32))
    assert np.array_equal(out[0, 0], expected.astype(np.uint8))


def test_draw_points_marks_the_point_pixels_including_the_border() -> None:
    image = np.zeros((30, 40, 3), np.uint8)
    table = palette_for(2)
    points = Points(rows=np.array([0, 15]), cols=np.array([0, 39]), classes=np.array([0, 1]))
    out = draw_points(image, points, table, radius=1)
    assert np.array_equal(out[0, 0], table[0])
    assert np.array_equal(out[15, 39], table[1])
    assert np.array_equal(out[2, 2], [255, 255, 255])  # the rim of the corner point
    assert np.array_equal(out[10, 10], [0, 0, 0])  # far from both points
    assert np.array_equal(image, np.zeros_like(image))  # the input is not drawn on


def test_overlay_panels_layout() -> None:
    image = np.zeros((10, 12, 3), np.uint8)
    mask = np.zeros((10, 12), np.uint8)
    points = Points(rows=np.array([5]), cols=np.array([5]), classes=np.array([0]))
    three = overlay_panels(image, mask, palette_for(1), points=points, gap=2)
    assert three.shape == (10, 3 * 12 + 2 * 2, 3)
    two = overlay_panels(image, mask, palette_for(1), gap=2)
    assert two.shape == (10, 2 * 12 + 2, 3)
    with pytest.raises(ValueError, match="differs from mask size"):
        overlay_panels(image, mask[:5], palette_for(1))
