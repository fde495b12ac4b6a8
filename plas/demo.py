"""The built-in demo survey: generated reef-like photos with dense ground truth.

It lets the main job run end to end on a fresh machine with no data at hand, and still end
with real metrics: every image has a dense index mask, and the sparse points given to the
pipeline (a CoralNet-format export) are drawn from those masks, as an annotator would place them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image
from scipy import ndimage

from plas.labels.coralnet import write_coralnet_points
from plas.labels.masks import sample_points


@dataclass(frozen=True)
class DemoClass:
    code: str
    name: str
    colour: tuple[int, int, int]  # mean RGB of the class in the generated photo
    texture: float  # amplitude of its fine-grained texture


DEMO_CLASSES: tuple[DemoClass, ...] = (
    DemoClass("Sand", "Sand", (196, 186, 150), 10.0),
    DemoClass("Acrop", "Acropora (branching)", (150, 120, 80), 28.0),
    DemoClass("Porit", "Porites (massive)", (120, 140, 95), 14.0),
    DemoClass("Macro", "Macroalgae", (60, 100, 55), 22.0),
    DemoClass("CCA", "Crustose coralline algae", (170, 95, 130), 12.0),
)

DEMO_FILES = ("images", "masks", "points.csv", "labelset.csv")


def demo_survey_exists(folder: Path) -> bool:
    return all((Path(folder) / name).exists() for name in DEMO_FILES)


def write_demo_survey(
    folder: str | Path,
    n_images: int = 6,
    seed: int = 0,
    size: tuple[int, int] = (240, 320),
    points_per_image: int = 100,
) -> Path:
    """Write ``images/``, ``masks/``, ``points.csv`` and ``labelset.csv`` under ``folder``.

    Deterministic for a seed, so reruns of the demo hit the pipeline's caches.
    """
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "masks").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows = []
    for index in range(n_images):
        name = f"demo_{index:03d}.png"
        mask = _class_map(rng, size)
        Image.fromarray(_render(rng, mask)).save(folder / "images" / name)
        Image.fromarray(mask).save(folder / "masks" / name)
        points = sample_points(mask, points_per_image, seed=seed * 1000 + index)
        for row, col, cls in zip(points.rows, points.cols, points.classes, strict=True):
            rows.append((name, int(row), int(col), DEMO_CLASSES[int(cls)].code))
    table = pd.DataFrame(rows, columns=["image", "row", "column", "label_code"])
    write_coralnet_points(table, folder / "points.csv")
    pd.DataFrame(
        {"Name": [c.name for c in DEMO_CLASSES], "Short Code": [c.code for c in DEMO_CLASSES]}
    ).to_csv(folder / "labelset.csv", index=False)
    return folder


def _class_map(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """Blobby regions: each pixel takes the class whose smoothed random field is highest."""
    height, width = size
    fields = rng.normal(size=(len(DEMO_CLASSES), height, width))
    smooth = np.stack([_smooth_unit(f, sigma=min(size) / 12) for f in fields])
    smooth[0] += 0.3  # sand is the most common substrate, as on most reef flats
    return np.argmax(smooth, axis=0).astype(np.uint8)


def _smooth_unit(field: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-smoothed noise rescaled to unit spread, so sigma sets size and not contrast."""
    smooth = ndimage.gaussian_filter(field, sigma=sigma)
    return (smooth - smooth.mean()) / smooth.std()


def _render(rng: np.random.Generator, mask: np.ndarray) -> np.ndarray:
    """A photo-like RGB image: class colours, per-class texture and uneven light."""
    height, width = mask.shape
    colours = np.array([c.colour for c in DEMO_CLASSES], dtype=np.float64)
    texture = np.array([c.texture for c in DEMO_CLASSES])
    noise = ndimage.gaussian_filter(rng.normal(size=(height, width, 3)), sigma=(1.2, 1.2, 0))
    image = colours[mask] + texture[mask][..., None] * noise * 2.5
    light = _smooth_unit(rng.normal(size=(height, width)), sigma=min(height, width) / 3)
    image *= (1 + 0.12 * light)[..., None]
    return np.clip(image, 0, 255).astype(np.uint8)
