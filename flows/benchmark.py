"""`benchmark_methods`: the side-by-side propagation benchmark (plas.report.benchmark) as a flow
that publishes its table, mIoU-vs-points plot and qualitative grid as Prefect artifacts."""

from __future__ import annotations

import base64
import math
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE
from pydantic import BaseModel, Field

from plas.catalog import Catalog, load_catalog
from plas.report import DEFAULT_METHODS, DEFAULT_POINTS
from plas.store.outputs import local_file
from plas_flows.params import SurveyParams


class BenchmarkParams(SurveyParams):
    methods: list[str] = Field(list(DEFAULT_METHODS), description="methods to compare")
    points: list[int] = Field(list(DEFAULT_POINTS), description="points per image to sample")
    limit: int | None = Field(None, ge=1, description="first N images only")
    max_side: int | None = Field(None, ge=16, description="downscale images to this longest side")
    out: str | None = Field(
        None, description="output folder; None = <storage root>/benchmarks/<survey>"
    )


class BenchmarkSummary(BaseModel):
    """The benchmark table and where its files were written."""

    rows: list[dict[str, str | int | float | None]] = Field(
        description="one per method and points per image: method, points_per_image, images, "
        "seconds_per_image, pa, mpa, miou and iou_<code> per class (None: class absent)"
    )
    markdown: str = Field(description="the table as Markdown, scores in %")
    files: dict[str, str] = Field(description="table_parquet, table_markdown, plot, grid -> path")


@task(name="run-benchmark", cache_policy=NO_CACHE)
def benchmark_task(catalog: Catalog, params: BenchmarkParams) -> BenchmarkSummary:
    """Load the survey's images and dense masks, run every method, write the outputs."""
    from plas.report.benchmark import (
        load_benchmark_data,
        run_benchmark,
        table_markdown,
        write_benchmark,
    )

    logger = get_run_logger()
    data = load_benchmark_data(catalog, params.survey, limit=params.limit, max_side=params.max_side)
    result = run_benchmark(
        data, methods=params.methods, points_per_image=params.points, progress=logger.info
    )
    out = params.out or f"{catalog.storage.root}/benchmarks/{params.survey}"
    paths = write_benchmark(result, out)
    return BenchmarkSummary(
        rows=[_jsonable_row(row) for row in result.table.to_dict(orient="records")],
        markdown=table_markdown(result.table, result.labelset),
        files=paths,
    )


def _jsonable_row(row: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}


def _embedded_png(path: str) -> str:
    return "data:image/png;base64," + base64.b64encode(local_file(path).read_bytes()).decode()


@flow(name="benchmark-methods", log_prints=True)
def benchmark_methods(params: BenchmarkParams) -> BenchmarkSummary:
    """Compare propagation methods on a survey with dense masks and publish the results."""
    outcome = benchmark_task(load_catalog(params.catalog), params)
    key = "benchmark-" + "".join(c if c.isalnum() else "-" for c in params.survey.lower())
    create_table_artifact(outcome.rows, key=key, description=f"Benchmark on {params.survey}")
    figures = [
        f"![{name}]({_embedded_png(path)})"
        for name, path in outcome.files.items()
        if path.endswith(".png")
    ]
    create_markdown_artifact(
        "\n\n".join([f"# Benchmark: {params.survey}", outcome.markdown, *figures]),
        key=key + "-report",
        description=f"Benchmark table, mIoU vs points and a qualitative grid for {params.survey}",
    )
    return outcome
