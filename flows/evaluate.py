"""`evaluate_segmenter`: score a checkpoint against dense masks (or held-out points) per survey.

Cached by (checkpoint SHA-256, evaluation images and ground truth, code version), so a nightly
run that did not retrain does not re-score.
"""

from __future__ import annotations

from typing import Any

from prefect import flow, task
from prefect.cache_policies import CacheKeyFnPolicy
from pydantic import BaseModel, Field

from plas.cache_keys import cache_key
from plas.catalog import Catalog, load_catalog
from plas.store.outputs import join
from plas_flows import runtime
from plas_flows.params import FlowParams
from plas_flows.retry import transient_retries


class EvaluateParams(FlowParams):
    model: str = Field(..., description="checkpoint to score (best.pt of a training run)")


class ScoreSummary(BaseModel):
    """Pooled scores (fractions) of masks against one survey's ground truth."""

    ground_truth: str = Field(description="'dense masks' or 'held-out points': not comparable")
    images: int = Field(description="images scored")
    labelled_pixels: int = Field(description="ground-truth pixels (or points) scored")
    pa: float = Field(description="pixel accuracy")
    mpa: float = Field(description="mean of the per-class pixel accuracies")
    miou: float = Field(description="mean of the per-class IoUs")
    per_class_iou: dict[str, float] = Field(description="class name -> IoU")


class SurveyEvaluation(ScoreSummary):
    """A checkpoint's scores on one survey, and the figure and tables written beside it."""

    split: str = Field(description="the split scored: test, or validation without test images")
    files: dict[str, str] = Field(description="figure, csv, markdown, json -> path")


class SegmenterEvaluation(BaseModel):
    """A checkpoint's scores on each evaluated survey."""

    checkpoint: str
    evaluations: dict[str, SurveyEvaluation] = Field(description="survey id -> scores")


def _evaluation_key(context: Any, parameters: dict[str, Any]) -> str:
    from plas.segment.catalog_data import evaluation_sets

    sets = evaluation_sets(parameters["catalog"])
    identity = sorted(
        [
            entry.survey,
            entry.split,
            entry.ground_truth,
            sorted(str(s.image_id or s.name) for s in entry.samples),
        ]
        for entry in sets
    )
    return cache_key("evaluate", parameters["model_sha256"], identity)


@task(
    name="evaluate-segmenter",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_evaluation_key),
    persist_result=True,
    **transient_retries(backoff_factor=2),
)
def evaluate_task(catalog: Catalog, model_path: str, model_sha256: str) -> SegmenterEvaluation:
    """Scores per evaluated survey (and figures + per-class tables beside the checkpoint)."""
    from plas.segment.catalog_data import evaluation_sets
    from plas.segment.evaluate import evaluate_segmenter as evaluate

    evaluations = {}
    for entry in evaluation_sets(catalog):
        out = join(model_path.rsplit("/", 1)[0], f"evaluation-{entry.split}", entry.survey)
        result = evaluate(
            model_path,
            entry.samples,
            ground_truth=entry.ground_truth,
            out_dir=out,
            device=catalog.training.device,
        )
        evaluations[entry.survey] = SurveyEvaluation(
            **result.summary(), split=entry.split, files=result.files
        )
    return SegmenterEvaluation(checkpoint=model_path, evaluations=evaluations)


@flow(name="evaluate-segmenter", log_prints=True)
def evaluate_segmenter(params: EvaluateParams) -> SegmenterEvaluation:
    from plas.store.outputs import file_sha256

    catalog = load_catalog(params.catalog)
    task_with_storage = evaluate_task.with_options(
        result_storage=runtime.result_storage(catalog.storage.root)
    )
    return task_with_storage(catalog, params.model, file_sha256(params.model))


def _score_key(context: Any, parameters: dict[str, Any]) -> str:
    """:func:`plas.stage_one.stored_masks_key`, on a worker: it reads the whole mask index."""
    from plas.stage_one import stored_masks_key

    catalog, survey = parameters["catalog"], parameters["survey"]
    (key,) = runtime.run_on_cluster(stored_masks_key, [(catalog.storage.root, survey)])
    return key


@task(
    name="score-propagation",
    task_run_name="score-propagation-{survey}",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_score_key),
    persist_result=True,
)
def score_propagation_task(catalog: Catalog, survey: str) -> ScoreSummary | None:
    """Stage One accuracy: propagated masks against the survey's dense ground truth, pooled;
    None when the survey has no dense masks. The masks are read on the workers, a share each."""
    from plas.metrics import evaluation_from_confusion
    from plas.stage_one import stored_mask_confusion
    from plas.store.parquet import read_labelset

    root = catalog.storage.root
    names = read_labelset(root, survey).names
    slots = runtime.worker_slots()
    shares = [(root, survey, len(names), share, slots) for share in range(slots)]
    parts = runtime.run_on_cluster(stored_mask_confusion, shares)
    images = sum(count for _, count in parts)
    if images == 0:
        return None
    matrix = sum(matrix for matrix, _ in parts)
    return ScoreSummary(**evaluation_from_confusion(matrix, images, names, "dense masks").summary())
