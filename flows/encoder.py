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
from prefect.tasks import exponential_backoff

from plas.catalog import load_catalog
from plas_flows import runtime
from plas_flows.params import TrainEncoderParams
from plas_flows.retry import is_transient


def _encoder_cache_key(context: Any, parameters: dict[str, Any]) -> str:
    return "plas-encoder-" + parameters["cache_key"]


@task(
    name="train-encoder",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_encoder_cache_key),
    persist_result=True,
    retries=2,
    retry_delay_seconds=exponential_backoff(backoff_factor=5),
    retry_condition_fn=is_transient,
)
def train_encoder_task(
    catalog_path: str, survey_ids: list[str], out: str, config_json: str, cache_key: str
) -> dict[str, Any]:
    """Train (resuming from the checkpoint beside ``out`` when present); the weights and scores."""
    from plas.config import EncoderTrainConfig
    from plas.encoder.catalog import train_encoder

    config = EncoderTrainConfig.model_validate_json(config_json)
    result = train_encoder(
        load_catalog(catalog_path), survey_ids, out, config, progress=get_run_logger().info
    )
    return {
        "weights": str(result.weights),
        "iterations_completed": result.iterations_completed,
        "resumed_from_iteration": result.resumed_from_iteration,
        "monitor_loss_before": result.monitor_loss_before,
        "monitor_loss_after": result.monitor_loss_after,
        "cache_key": cache_key,
    }


@flow(name="train-encoder", log_prints=True)
def train_encoder(params: TrainEncoderParams) -> dict[str, Any]:
    """Train the SSN encoder on the dense masks or the points of the catalog's surveys."""
    from plas.encoder.catalog import default_weights_path, encoder_training_key, training_surveys

    catalog = load_catalog(params.catalog)
    surveys = training_surveys(catalog, params.surveys)
    out = params.out or str(default_weights_path(catalog, surveys, params.config))
    storage = runtime.result_storage(catalog.storage.root)
    return train_encoder_task.with_options(result_storage=storage)(
        params.catalog,
        surveys,
        out,
        params.config.model_dump_json(),
        encoder_training_key(catalog, surveys, params.config),
    )
