"""`reprocess_archive`: the whole pipeline for a catalog, as run nightly or by `plas run`.

ingest -> propagate -> store (consolidate) per survey, then train -> evaluate on the catalog's
dataset. Every stage is cached or incremental, so a nightly run on an unchanged archive does
almost no work, and a grown archive recomputes only the new images.
"""

from __future__ import annotations

from typing import Any

from prefect import flow, get_run_logger

from plas.catalog import load_catalog
from plas_flows import runtime
from plas_flows.evaluate import score_propagation_task
from plas_flows.ingest import ingest_task
from plas_flows.params import PropagateParams, ReprocessParams, TrainParams
from plas_flows.propagate import PropagationSummary, propagate_survey
from plas_flows.report import publish_run_report


@flow(name="reprocess-archive", log_prints=True)
def reprocess_archive(params: ReprocessParams) -> dict[str, Any]:
    """Ingest and propagate every named survey, then (optionally) train and evaluate."""
    logger = get_run_logger()
    catalog = load_catalog(params.catalog)
    survey_ids = params.surveys or [s.id for s in catalog.surveys]
    logger.info("Prefect: %s; surveys: %s", runtime.prefect_mode(), survey_ids)
    ingested: dict[str, Any] = {}
    propagated: dict[str, PropagationSummary] = {}
    stage_one: dict[str, Any] = {}
    with runtime.dask_client(catalog.compute.scheduler_address, catalog.compute.n_workers):
        for survey_id in survey_ids:
            ingested[survey_id] = ingest_task(params.catalog, survey_id)
            propagated[survey_id] = propagate_survey(
                PropagateParams(
                    catalog=params.catalog, survey=survey_id, batch_size=params.batch_size
                )
            )
            score = score_propagation_task.with_options(
                result_storage=runtime.result_storage(catalog.storage.root)
            )
            stage_one[survey_id] = score(params.catalog, survey_id)
    evaluation: dict[str, Any] | None = None
    if params.train:
        from plas_flows.train import train_and_evaluate

        evaluation = train_and_evaluate(TrainParams(catalog=params.catalog))
    publish_run_report(catalog, propagated, stage_one, evaluation)
    return {
        "storage_root": catalog.storage.root,
        "ingest": ingested,
        "propagation": {k: v.model_dump() for k, v in propagated.items()},
        "propagation_scores": stage_one,
        "evaluation": evaluation,
    }
