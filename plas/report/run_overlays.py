"""The overlays a run report shows: a few stored masks of a survey drawn over their images.

Each is written as a PNG under ``<storage root>/reports/<survey>/`` and returned with a small
copy for embedding. It reads the survey's catalogue and masks, so a flow runs it on a worker:
its filtered read of the points table decodes the whole table, which held the flow process
29 MB more at 2,000 images.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass
from itertools import islice

import numpy as np
from PIL import Image

from plas.images import read_image, write_png
from plas.labels.points import Points
from plas.report.overlay import overlay_panels, palette_for
from plas.store import parquet
from plas.store.masks import MaskStore


@dataclass(frozen=True)
class SurveyOverlay:
    """One image | points | mask panel: the image's name, where the panel is, and a copy at
    most ``width`` pixels wide as base64 PNG."""

    image_name: str
    path: str
    small_png_base64: str


def write_survey_overlays(
    root: str, survey: str, count: int, width: int = 480
) -> list[SurveyOverlay]:
    """Panels for the first ``count`` images (by name) that have a stored mask."""
    store = MaskStore(root)
    images = parquet.read_images(root, survey).sort_values("name")
    stored = (i for i in images.itertuples(index=False) if store.has(survey, i.image_id))
    shown = list(islice(stored, count))
    points = parquet.read_table(
        root, "points", survey, ["image_id", "row", "column", "class_index"],
        image_ids=[image.image_id for image in shown],
    )  # fmt: skip
    palette = palette_for(parquet.read_labelset(root, survey))
    overlays = []
    for image in shown:
        mask, _ = store.read(survey, image.image_id)
        rows = points[points.image_id == image.image_id]
        panel = overlay_panels(
            read_image(image.uri, name=image.uri),
            mask,
            palette,
            Points(
                rows=rows["row"].to_numpy(np.int32),
                cols=rows["column"].to_numpy(np.int32),
                classes=rows["class_index"].to_numpy(np.int32),
            ),
        )
        path = f"{root}/reports/{survey}/{image.name.rsplit('.', 1)[0]}_overlay.png"
        write_png(path, panel)
        overlays.append(SurveyOverlay(image.name, path, _small_png_base64(panel, width)))
    return overlays


def _small_png_base64(panel: np.ndarray, width: int) -> str:
    picture = Image.fromarray(panel)
    scale = width / picture.width
    if scale < 1:
        picture = picture.resize((width, max(1, round(picture.height * scale))))
    buffer = io.BytesIO()
    picture.save(buffer, format="PNG", optimize=True)
    return base64.b64encode(buffer.getvalue()).decode()
