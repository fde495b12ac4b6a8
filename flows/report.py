"""The markdown report a person reads in the Prefect UI at the end of a run.

Metrics of the trained model, the propagation counts per survey, and a few
image | points | mask overlays (written as PNG under ``<storage root>/reports`` and embedded
small in the artifact).
"""

from __future__ import annotations

from prefect.artifacts import create_markdown_artifact

from plas.catalog import Catalog
from plas.report.run_overlays import SurveyOverlay, write_survey_overlays
from plas_flows import runtime
from plas_flows.evaluate import ScoreSummary
from plas_flows.propagate import PropagationSummary
from plas_flows.train import TrainEvaluation

OVERLAYS_PER_SURVEY = 2


def survey_overlays(catalog: Catalog, survey: str) -> list[SurveyOverlay]:
    """The report's overlays of one survey, drawn on a worker while the cluster is open."""
    (overlays,) = runtime.run_on_cluster(
        write_survey_overlays, [(catalog.storage.root, survey, OVERLAYS_PER_SURVEY)]
    )
    return overlays


def publish_run_report(
    propagated: dict[str, PropagationSummary],
    stage_one: dict[str, ScoreSummary | None],
    evaluation: TrainEvaluation | None,
    overlays: dict[str, list[SurveyOverlay]],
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
    for survey, shown in overlays.items():
        for overlay in shown:
            lines += [
                f"**{survey} / {overlay.image_name}** (`{overlay.path}`)",
                "",
                f"![{overlay.image_name}](data:image/png;base64,{overlay.small_png_base64})",
                "",
            ]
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
