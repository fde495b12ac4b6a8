"""`predict_survey`: run a trained segmenter over a whole survey into the Zarr store
(kind "predicted", beside the propagated masks).

Cached by (model SHA-256, the survey's image ids, code version); inside, images already
predicted are skipped, so a retry or a grown survey only predicts what is missing.
"""

from __future__ import annotations

from typing import Any

from prefect import flow, task
from prefect.cache_policies import CacheKeyFnPolicy
from pydantic import BaseModel, Field

from plas.cache_keys import cache_key
from plas.catalog import Catalog, load_catalog
from plas_flows import runtime
from plas_flows.params import SurveyParams
from plas_flows.retry import transient_retries


class PredictParams(SurveyParams):
    model: str = Field(..., description="checkpoint to run (best.pt of a training run)")


class PredictionSummary(BaseModel):
    """What one prediction run over a survey did."""

    survey: str
    written: int
    skipped: int = Field(description="already predicted: not run again")
    rejected: list[str] = Field(description="unreadable images, also put in quarantine")
    seconds: float


def _prediction_key(context: Any, parameters: dict[str, Any]) -> str:
    return cache_key(
        "predict", parameters["model_sha256"], parameters["survey"], parameters["image_ids"]
    )


@task(
    name="predict-survey",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_prediction_key),
    persist_result=True,
    **transient_retries(backoff_factor=2),
)
def predict_task(
    catalog: Catalog, survey: str, model_path: str, model_sha256: str, image_ids: list[str]
) -> PredictionSummary:
    from plas.segment.predict import predict_survey as predict
    from plas.store.masks import MaskStore
    from plas.store.parquet import append_quarantine

    report = predict(catalog.storage.root, survey, model_path, device=catalog.training.device)
    if report.rejections:  # unreadable images: recorded, not retried
        append_quarantine(catalog.storage.root, survey, report.rejections)
    MaskStore(catalog.storage.root).compact_index()
    return PredictionSummary(
        survey=survey,
        written=report.written,
        skipped=report.skipped,
        rejected=[str(r) for r in report.rejections],
        seconds=report.seconds,
    )


@flow(name="predict-survey", log_prints=True)
def predict_survey(params: PredictParams) -> PredictionSummary:
    from plas.store.outputs import file_sha256
    from plas.store.parquet import read_images

    catalog = load_catalog(params.catalog)
    image_ids = sorted(read_images(catalog.storage.root, params.survey)["image_id"])
    predict = predict_task.with_options(result_storage=runtime.result_storage(catalog.storage.root))
    return predict(catalog, params.survey, params.model, file_sha256(params.model), image_ids)
