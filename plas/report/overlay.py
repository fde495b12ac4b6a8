"""Pictures a person can check a mask with: colour masks, point markers and blended overlays.

Colours come from the label set; a bare class count (no label set at hand) gets the label sets'
deterministic default colours, so the same class index has the same colour in every figure.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from plas.labels import IGNORE
from plas.labels.labelset import default_colours

if TYPE_CHECKING:
    from plas.labels.labelset import LabelSet
    from plas.labels.points import Points

UNLABELLED_COLOUR = (0, 0, 0)
POINT_OUTLINE_COLOUR = (255, 255, 255)
PANEL_GAP_COLOUR = (255, 255, 255)


def default_palette(num_classes: int) -> np.ndarray:
    """The label sets' default colours for class indices ``0..num_classes-1``: uint8 [N, 3]."""
    return np.array(default_colours(num_classes), np.uint8).reshape(num_classes, 3)


def palette_for(labelset: LabelSet | int) -> np.ndarray:
    """A 256-entry lookup table (uint8 [256, 3]) indexed by mask value.

    Classes take the label set's colour when it gives one and the default colours otherwise
    (or for a bare class count); 255 (unlabelled) and values beyond the label set map to black.
    """
    num_classes = labelset if isinstance(labelset, int) else len(labelset)
    given = () if isinstance(labelset, int) else tuple(getattr(labelset, "colours", None) or ())
    if not 0 <= num_classes <= IGNORE:
        raise ValueError(f"a mask palette holds 0..{IGNORE} classes, got {num_classes}")
    table = np.zeros((256, 3), np.uint8)
    table[:] = UNLABELLED_COLOUR
    table[:num_classes] = default_palette(num_classes)
    for index, colour in enumerate(given[:num_classes]):
        if colour is not None and len(colour) == 3:
            table[index] = np.clip(np.asarray(colour, dtype=np.int64), 0, 255)
    return table


def colour_mask(mask: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """Index mask uint8 [H, W] -> RGB uint8 [H, W, 3] through a :func:`palette_for` table."""
    if mask.ndim != 2:
        raise ValueError(f"an index mask is two-dimensional, got shape {mask.shape}")
    return palette[mask.astype(np.uint8, copy=False)]


def blend(
    image: np.ndarray, mask: np.ndarray, palette: np.ndarray, alpha: float = 0.5
) -> np.ndarray:
    """The image with each labelled pixel tinted by its class colour (unlabelled ones untouched)."""
    _check_same_size(image, mask)
    tinted = (1 - alpha) * image.astype(np.float32) + alpha * colour_mask(mask, palette)
    labelled = (mask != IGNORE)[..., None]  # [H, W, 1]
    return np.where(labelled, np.round(tinted), image).astype(np.uint8)


def draw_points(
    image: np.ndarray, points: Points, palette: np.ndarray, radius: int | None = None
) -> np.ndarray:
    """A copy of the image with each point drawn as a class-coloured square with a white rim."""
    height, width = image.shape[:2]
    if radius is None:
        radius = max(1, round(min(height, width) / 150))
    canvas = image.copy()
    if len(points) == 0:
        return canvas
    offsets = np.arange(-radius - 1, radius + 2)
    d_row, d_col = np.meshgrid(offsets, offsets, indexing="ij")  # [S, S]
    ring = np.maximum(np.abs(d_row), np.abs(d_col)) == radius + 1
    rows = points.rows[:, None, None] + d_row  # [P, S, S]
    cols = points.cols[:, None, None] + d_col
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    outline = inside & ring
    fill = inside & ~ring
    canvas[rows[outline], cols[outline]] = POINT_OUTLINE_COLOUR
    class_colours = np.broadcast_to(palette[points.classes][:, None, None, :], (*rows.shape, 3))
    canvas[rows[fill], cols[fill]] = class_colours[fill]
    return canvas


def overlay_panels(
    image: np.ndarray,
    mask: np.ndarray,
    palette: np.ndarray,
    points: Points | None = None,
    alpha: float = 0.5,
    gap: int = 4,
) -> np.ndarray:
    """Side by side: image | image with points (when given) | image blended with the mask."""
    _check_same_size(image, mask)
    panels = [image]
    if points is not None:
        panels.append(draw_points(image, points, palette))
    panels.append(blend(image, mask, palette, alpha))
    return hstack_panels(panels, gap)


def hstack_panels(panels: list[np.ndarray], gap: int = 4) -> np.ndarray:
    """RGB panels of one height joined left to right with a white gap between them."""
    height = panels[0].shape[0]
    if any(panel.shape[0] != height for panel in panels):
        raise ValueError(f"panels differ in height: {[panel.shape[0] for panel in panels]}")
    spacer = np.empty((height, gap, 3), np.uint8)
    spacer[:] = PANEL_GAP_COLOUR
    joined: list[np.ndarray] = []
    for index, panel in enumerate(panels):
        if index:
            joined.append(spacer)
        joined.append(panel)
    return np.concatenate(joined, axis=1)


def _check_same_size(image: np.ndarray, mask: np.ndarray) -> None:
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"an RGB image is [H, W, 3], got shape {image.shape}")
    if image.shape[:2] != mask.shape:
        raise ValueError(f"image size {image.shape[:2]} differs from mask size {mask.shape}")


COLOUR_SUFFIX = "_colour.png"
OVERLAY_SUFFIX = "_overlay.png"


def write_colour_outputs(
    folder: Path,
    stem: str,
    mask: np.ndarray,
    palette: np.ndarray,
    image: np.ndarray | None = None,
    points: Points | None = None,
) -> None:
    """``<stem>_colour.png`` and, given the image, ``<stem>_overlay.png`` in ``folder``."""
    from plas.images import write_png_atomic

    folder.mkdir(parents=True, exist_ok=True)
    write_png_atomic(folder / f"{stem}{COLOUR_SUFFIX}", colour_mask(mask, palette))
    if image is not None:
        panels = overlay_panels(image, mask, palette, points=points)
        write_png_atomic(folder / f"{stem}{OVERLAY_SUFFIX}", panels)
