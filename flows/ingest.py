"""`ingest_survey`: archive -> Parquet catalogues, as a retryable Prefect task.

Not cached by Prefect: ingest is itself incremental (an image is identified by the hash of its
bytes, so re-ingesting adds nothing and a grown archive adds only the new images), and it must
look at the archive every time to see what grew.
"""

from __future__ import annotations

from typing import Any

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.tasks import exponential_backoff

from plas.catalog import load_catalog
from plas_flows.params import SurveyParams
from plas_flows.retry import is_transient


@task(
    name="ingest-survey",
    task_run_name="ingest-{survey_id}",
    cache_policy=NO_CACHE,
    retries=2,
    retry_delay_seconds=exponential_backoff(backoff_factor=2),
    retry_condition_fn=is_transient,
)
def ingest_task(catalog_path: str, survey_id: str) -> dict[str, Any]:
    from plas.ingest import ingest_survey as ingest

    report = ingest(load_catalog(catalog_path), survey_id)
    return report_dict(report)


def report_dict(report: Any) -> dict[str, Any]:
    """The ingest counts as plain JSON values; the rejections themselves are in quarantine."""
    values = {k: v for k, v in vars(report).items() if isinstance(v, int | float | str)}
    values["summary"] = report.summary()
    return values


@flow(name="ingest-survey")
def ingest_survey(params: SurveyParams) -> dict[str, Any]:
    """Ingest one survey of the catalog (images, points, label set; quarantine for bad items)."""
    return ingest_task(params.catalog, params.survey)
