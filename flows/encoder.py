"""Stage One's encoder as a flow: `train_encoder` (the train-encoder deployment).

The training task is cached by plas.encoder.catalog.encoder_training_key (data hash, training
and engine parameters, code version): the same surveys, labels and settings train once. A
retried or interrupted task resumes from the checkpoint beside the weights. Like Stage Two
training it runs in the flow's own process; put the Prefect worker on a GPU host for CUDA.
"""

from __future__ import annotations

from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import CacheKeyFnPolicy
from pydantic import BaseModel, Field

from plas.catalog import Catalog, load_catalog
from plas.config import EncoderTrainConfig
from plas_flows import runtime
from plas_flows.params import TrainEncoderParams
from plas_flows.retry import transient_retries


class EncoderTrainingSummary(BaseModel):
    """The trained encoder's weights and what the training did."""

    weights: str
    iterations_completed: int
    resumed_from_iteration: int = Field(description="0 = started fresh")
    monitor_loss_before: float = Field(description="loss on fixed monitor crops before training")
    monitor_loss_after: float
    cache_key: str


def _encoder_cache_key(context: Any, parameters: dict[str, Any]) -> str:
    return "plas-encoder-" + parameters["cache_key"]


@task(
    name="train-encoder",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_encoder_cache_key),
    persist_result=True,
    **transient_retries(backoff_factor=5),
)
def train_encoder_task(
    catalog: Catalog, survey_ids: list[str], out: str, config: EncoderTrainConfig, cache_key: str
) -> EncoderTrainingSummary:
    """Train (resuming from the checkpoint beside ``out`` when present); the weights and scores."""
    from plas.encoder.catalog import train_encoder

    result = train_encoder(catalog, survey_ids, out, config, progress=get_run_logger().info)
    return EncoderTrainingSummary(
        weights=str(result.weights),
        iterations_completed=result.iterations_completed,
        resumed_from_iteration=result.resumed_from_iteration,
        monitor_loss_before=result.monitor_loss_before,
        monitor_loss_after=result.monitor_loss_after,
        cache_key=cache_key,
    )


@flow(name="train-encoder", log_prints=True)
def train_encoder(params: TrainEncoderParams) -> EncoderTrainingSummary:
    """Train the SSN encoder on the dense masks or the points of the catalog's surveys."""
    from plas.encoder.catalog import default_weights_uri, encoder_training_key, training_surveys

    catalog = load_catalog(params.catalog)
    surveys = training_surveys(catalog, params.surveys)
    out = params.out or default_weights_uri(catalog, surveys, params.config)
    storage = runtime.result_storage(catalog.storage.root)
    return train_encoder_task.with_options(result_storage=storage)(
        catalog,
        surveys,
        out,
        params.config,
        encoder_training_key(catalog, surveys, params.config),
    )
