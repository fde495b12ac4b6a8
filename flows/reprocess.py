"""`reprocess_archive`: the whole pipeline for a catalog, as run nightly or by `plas run`.

ingest -> propagate per survey, then train -> evaluate on the catalog's
dataset. Every stage is cached or incremental, so a nightly run on an unchanged archive does
almost no work, and a grown archive recomputes only the new images. The catalogue is read once,
here, and every stage gets that one validated copy.
"""

from __future__ import annotations

from prefect import flow, get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner
from pydantic import BaseModel, Field

from plas.catalog import load_catalog
from plas.report.run_overlays import SurveyOverlay
from plas_flows import runtime
from plas_flows.evaluate import ScoreSummary, score_propagation_task
from plas_flows.ingest import IngestSummary, ingest_task
from plas_flows.params import PropagateParams, ReprocessParams, TrainParams
from plas_flows.propagate import SHARDS_IN_FLIGHT, PropagationSummary, propagate
from plas_flows.report import publish_run_report, survey_overlays
from plas_flows.train import TrainEvaluation, train_then_evaluate


class ReprocessSummary(BaseModel):
    """What a whole-archive run did, per survey, and the segmenter it trained."""

    storage_root: str
    ingest: dict[str, IngestSummary] = Field(description="survey id -> ingest counts")
    propagation: dict[str, PropagationSummary] = Field(description="survey id -> mask counts")
    propagation_scores: dict[str, ScoreSummary | None] = Field(
        description="survey id -> propagated masks against dense ground truth; None: no masks"
    )
    evaluation: TrainEvaluation | None = Field(description="None when not trained in this run")


@flow(
    name="reprocess-archive",
    task_runner=ThreadPoolTaskRunner(max_workers=SHARDS_IN_FLIGHT),  # propagate()'s shards
    log_prints=True,
)
def reprocess_archive(params: ReprocessParams) -> ReprocessSummary:
    """Ingest and propagate every named survey, then (optionally) train and evaluate."""
    logger = get_run_logger()
    catalog = load_catalog(params.catalog)
    survey_ids = params.surveys or [s.id for s in catalog.surveys]
    logger.info("Prefect: %s; surveys: %s", runtime.prefect_mode(), survey_ids)
    ingested: dict[str, IngestSummary] = {}
    propagated: dict[str, PropagationSummary] = {}
    stage_one: dict[str, ScoreSummary | None] = {}
    overlays: dict[str, list[SurveyOverlay]] = {}
    score = score_propagation_task.with_options(
        result_storage=runtime.result_storage(catalog.storage.root)
    )
    with runtime.dask_client(catalog.compute.scheduler_address, catalog.compute.n_workers):
        for survey_id in survey_ids:
            ingested[survey_id] = ingest_task(catalog, survey_id)
            propagated[survey_id] = propagate(
                catalog,
                PropagateParams(
                    catalog=params.catalog, survey=survey_id, batch_size=params.batch_size
                ),
            )
            stage_one[survey_id] = score(catalog, survey_id)
            overlays[survey_id] = survey_overlays(catalog, survey_id)
    evaluation: TrainEvaluation | None = None
    if params.train:
        evaluation = train_then_evaluate(catalog, TrainParams(catalog=params.catalog))
    publish_run_report(propagated, stage_one, evaluation, overlays)
    return ReprocessSummary(
        storage_root=catalog.storage.root,
        ingest=ingested,
        propagation=propagated,
        propagation_scores=stage_one,
        evaluation=evaluation,
    )
