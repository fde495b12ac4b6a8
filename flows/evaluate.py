"""`evaluate_segmenter`: score a checkpoint against dense masks (or held-out points) per survey.

Cached by (checkpoint SHA-256, evaluation images and ground truth, code version), so a nightly
run that did not retrain does not re-score.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, task
from prefect.cache_policies import CacheKeyFnPolicy
from prefect.tasks import exponential_backoff
from pydantic import Field

from plas.cache_keys import cache_key
from plas.catalog import load_catalog
from plas_flows import runtime
from plas_flows.params import FlowParams
from plas_flows.retry import is_transient


class EvaluateParams(FlowParams):
    model: str = Field(..., description="checkpoint to score (best.pt of a training run)")


def _evaluation_key(context: Any, parameters: dict[str, Any]) -> str:
    from plas.segment.catalog_data import evaluation_sets

    sets = evaluation_sets(load_catalog(parameters["catalog_path"]))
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
    retries=2,
    retry_delay_seconds=exponential_backoff(backoff_factor=2),
    retry_condition_fn=is_transient,
)
def evaluate_task(
    catalog_path: str, model_path: str, model_sha256: str
) -> dict[str, dict[str, Any]]:
    """Scores per evaluated survey (and figures + per-class tables beside the checkpoint)."""
    from plas.segment.catalog_data import evaluation_sets
    from plas.segment.evaluate import evaluate_segmenter as evaluate

    catalog = load_catalog(catalog_path)
    results = {}
    for entry in evaluation_sets(catalog):
        out = Path(model_path).parent / f"evaluation-{entry.split}" / entry.survey
        result = evaluate(
            model_path,
            entry.samples,
            ground_truth=entry.ground_truth,
            out_dir=out,
            device=catalog.training.device,
        )
        results[entry.survey] = {**result.summary(), "split": entry.split, "files": result.files}
    return results


@flow(name="evaluate-segmenter", log_prints=True)
def evaluate_segmenter(params: EvaluateParams) -> dict[str, dict[str, Any]]:
    from plas.segment.card import file_sha256

    catalog = load_catalog(params.catalog)
    task_with_storage = evaluate_task.with_options(
        result_storage=runtime.result_storage(catalog.storage.root)
    )
    return task_with_storage(params.catalog, params.model, file_sha256(Path(params.model)))


def _score_key(context: Any, parameters: dict[str, Any]) -> str:
    """What the score depends on: every propagated mask's key and every ground-truth write, so
    an unchanged rerun reads no mask (1,000 images: four store reads each)."""
    from plas.stage_one import survey_jobs
    from plas.store.masks import MaskStore

    catalog, survey = load_catalog(parameters["catalog_path"]), parameters["survey"]
    truth = MaskStore(catalog.storage.root).index(kind="ground_truth", survey=survey)
    writes = sorted(zip(truth["image_id"], truth["written_at"].astype(str), strict=True))
    jobs = sorted(job.key for job in survey_jobs(catalog, survey))
    return cache_key("score-propagation", survey, jobs, writes)


@task(
    name="score-propagation",
    task_run_name="score-propagation-{survey}",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_score_key),
    persist_result=True,
)
def score_propagation_task(catalog_path: str, survey: str) -> dict[str, Any] | None:
    """Stage One accuracy: propagated masks against the survey's dense ground truth, pooled;
    None when the survey has no dense masks."""
    from plas.segment.evaluate import evaluation_from_confusion, pooled_confusion
    from plas.store.masks import MaskStore
    from plas.store.parquet import read_images, read_labelset

    root = load_catalog(catalog_path).storage.root
    store = MaskStore(root)
    ids = [
        i
        for i in read_images(root, survey)["image_id"]
        if store.has(survey, i) and store.has(survey, i, kind="ground_truth")
    ]
    if not ids:
        return None
    pairs = ((store.read(survey, i)[0], store.read(survey, i, kind="ground_truth")[0]) for i in ids)
    names = read_labelset(root, survey).names
    matrix, images = pooled_confusion(pairs, len(names))
    return evaluation_from_confusion(matrix, images, names, "dense masks").summary()
