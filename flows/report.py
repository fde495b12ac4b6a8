"""The markdown report a person reads in the Prefect UI at the end of a run.

Metrics of the trained model, the propagation counts per survey, and a few
image | points | mask overlays (written as PNG under ``<storage root>/reports`` and embedded
small in the artifact).
"""

from __future__ import annotations

import base64
import io
from itertools import islice

import numpy as np
from prefect.artifacts import create_markdown_artifact

from plas.catalog import Catalog
from plas_flows.evaluate import ScoreSummary
from plas_flows.propagate import PropagationSummary
from plas_flows.train import TrainEvaluation

OVERLAYS_PER_SURVEY = 2
OVERLAY_WIDTH = 480


def publish_run_report(
    catalog: Catalog,
    propagated: dict[str, PropagationSummary],
    stage_one: dict[str, ScoreSummary | None],
    evaluation: TrainEvaluation | None,
) -> str:
    """Create the run's markdown artifact and return its text."""
    lines = ["# PLAS run report", "", "## Propagation", ""]
    lines += [
        "| survey | images | points | masks written | from cache / stored | quarantined | s/image |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for survey, s in propagated.items():
        lines.append(
            f"| {survey} | {s.images} | {s.points} | {s.computed} | "
            f"{s.already_stored} | {s.quarantined} | {s.engine_seconds_per_image:.3f} |"
        )
    lines += ["", "## Propagated masks against dense ground truth", ""]
    lines += [_score_line(survey, score) for survey, score in stage_one.items() if score] or [
        "No survey has dense masks."
    ]
    lines += ["", "## Segmenter", ""]
    lines += _metrics_lines(evaluation)
    lines += ["", "## Overlays (image | points | mask)", ""]
    for survey in propagated:
        lines += _overlay_lines(catalog, survey)
    markdown = "\n".join(lines)
    create_markdown_artifact(
        markdown, key="plas-run-report", description="PLAS run: metrics and overlays"
    )
    return markdown


def _score_line(survey: str, result: ScoreSummary) -> str:
    line = (
        f"- **{survey}** ({result.ground_truth}, {result.images} images): "
        f"PA {100 * result.pa:.2f}, mPA {100 * result.mpa:.2f}, mIoU {100 * result.miou:.2f}"
    )
    if result.per_class_iou:
        line += "\n  - per-class IoU: " + ", ".join(
            f"{k} {100 * v:.1f}" for k, v in result.per_class_iou.items()
        )
    return line


def _metrics_lines(evaluation: TrainEvaluation | None) -> list[str]:
    if evaluation is None:
        return ["Not trained in this run."]
    lines = [_score_line(survey, result) for survey, result in evaluation.evaluations.items()]
    lines.append(f"- checkpoint: `{evaluation.checkpoint}`")
    return lines


def _overlay_lines(catalog: Catalog, survey: str) -> list[str]:
    from plas.images import read_image, write_png
    from plas.labels.labelset import LabelSet
    from plas.labels.points import Points
    from plas.report.overlay import overlay_panels, palette_for
    from plas.store import parquet
    from plas.store.masks import MaskStore

    root = catalog.storage.root
    store = MaskStore(catalog.storage.root)
    images = parquet.read_images(root, survey).sort_values("name")
    stored = (i for i in images.itertuples(index=False) if store.has(survey, i.image_id))
    shown = list(islice(stored, OVERLAYS_PER_SURVEY))
    # Only the shown images' points: the whole table's grew the flow with the survey.
    points = parquet.read_table(
        root, "points", survey, ["image_id", "row", "column", "class_index"],
        image_ids=[image.image_id for image in shown],
    )  # fmt: skip
    labelset: LabelSet = parquet.read_labelset(root, survey)
    palette = palette_for(labelset)
    lines = []
    for image in shown:
        mask, _ = store.read(survey, image.image_id)
        pixels = read_image(image.uri, name=image.uri)
        rows = points[points.image_id == image.image_id]
        panel = overlay_panels(
            pixels,
            mask,
            palette,
            Points(
                rows=rows["row"].to_numpy(np.int32),
                cols=rows["column"].to_numpy(np.int32),
                classes=rows["class_index"].to_numpy(np.int32),
            ),
        )
        path = f"{root}/reports/{survey}/{image.name.rsplit('.', 1)[0]}_overlay.png"
        _ensure_parent(path)
        write_png(path, panel)
        lines.append(f"**{survey} / {image.name}** (`{path}`)")
        lines.append("")
        lines.append(f"![{image.name}](data:image/png;base64,{_small_png_base64(panel)})")
        lines.append("")
    return lines


def _ensure_parent(path: str) -> None:
    import fsspec

    fs, local = fsspec.core.url_to_fs(path)
    fs.makedirs(local.rsplit("/", 1)[0], exist_ok=True)


def _small_png_base64(panel: np.ndarray) -> str:
    from PIL import Image

    picture = Image.fromarray(panel)
    scale = OVERLAY_WIDTH / picture.width
    if scale < 1:
        picture = picture.resize((OVERLAY_WIDTH, max(1, round(picture.height * scale))))
    buffer = io.BytesIO()
    picture.save(buffer, format="PNG", optimize=True)
    return base64.b64encode(buffer.getvalue()).decode()
