"""`ingest_survey`: archive -> Parquet catalogues, as a retryable Prefect task.

Not cached by Prefect: ingest is itself incremental (an image is identified by the hash of its
bytes, so re-ingesting adds nothing and a grown archive adds only the new images), and it must
look at the archive every time to see what grew.
"""

from __future__ import annotations

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from pydantic import BaseModel, Field

from plas.catalog import Catalog, load_catalog
from plas_flows import runtime
from plas_flows.params import SurveyParams
from plas_flows.retry import transient_retries


class IngestSummary(BaseModel):
    """What one survey's ingest did; the rejections themselves are in its quarantine table."""

    survey: str
    images_added: int
    images_skipped: int = Field(description="already catalogued (same bytes)")
    points_added: int
    points_excluded: int = Field(description="dropped by the survey's label rules")
    masks_added: int
    rejected: int
    newly_quarantined: int
    seconds: float
    bytes: int = Field(description="image bytes read")
    summary: str = Field(description="the report as a person reads it")


@task(
    name="ingest-survey",
    task_run_name="ingest-{survey_id}",
    cache_policy=NO_CACHE,
    **transient_retries(backoff_factor=2),
)
def ingest_task(catalog: Catalog, survey_id: str) -> IngestSummary:
    from plas.ingest import ingest_survey as ingest

    # On a worker when a cluster is open: the tables it builds grow with the survey; its dense
    # masks are stored by every worker.
    (report,) = runtime.run_on_cluster(
        ingest, [(catalog, survey_id, runtime.run_from_task, runtime.worker_slots())]
    )
    return IngestSummary.model_validate({**vars(report), "summary": report.summary()})


@flow(name="ingest-survey")
def ingest_survey(params: SurveyParams) -> IngestSummary:
    """Ingest one survey of the catalog (images, points, label set; quarantine for bad items)."""
    return ingest_task(load_catalog(params.catalog), params.survey)
