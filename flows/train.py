"""Stage Two as flows: `train_segmenter`, and `train_and_evaluate` (the train-evaluate deployment).

Training is cached by (dataset hash, training parameters, code version): the same images, labels
and split train once. A retried or interrupted training task resumes from the last checkpoint
(plas.segment.train keeps one every epoch) instead of restarting. Training runs in the flow's
own process, not on a Dask worker: PyTorch data-loader processes cannot start inside Dask's
daemonic worker processes; put the Prefect worker on a GPU host to train on a GPU.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import CacheKeyFnPolicy
from prefect.tasks import exponential_backoff

from plas.cache_keys import cache_key
from plas.catalog import load_catalog
from plas_flows import runtime
from plas_flows.evaluate import evaluate_task
from plas_flows.params import TrainParams
from plas_flows.retry import is_transient


def training_key(dataset_hash: str, config_json: str) -> str:
    return cache_key("train", dataset_hash, config_json)


def _train_cache_key(context: Any, parameters: dict[str, Any]) -> str:
    return training_key(parameters["dataset_hash"], parameters["config_json"])


@task(
    name="train-segmenter",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_train_cache_key),
    persist_result=True,
    retries=2,
    retry_delay_seconds=exponential_backoff(backoff_factor=5),
    retry_condition_fn=is_transient,
)
def train_task(
    catalog_path: str, out_dir: str, dataset_hash: str, config_json: str
) -> dict[str, Any]:
    """Train (resuming from ``out_dir/last.pt`` when present) and return the checkpoints."""
    from plas.config import TrainConfig
    from plas.segment.catalog_data import training_data
    from plas.segment.train import train_segmenter as train

    logger = get_run_logger()
    config = TrainConfig.model_validate_json(config_json)
    data = training_data(load_catalog(catalog_path))
    result = train(
        data,
        config,
        out_dir,
        resume=True,
        on_epoch_end=lambda record: logger.info(record.log_line(config.epochs)),
    )
    return {
        "checkpoint": str(result.best_checkpoint),
        "last_checkpoint": str(result.last_checkpoint),
        "epochs_completed": result.epochs_completed,
        "best_epoch": result.best_epoch,
        "best_validation_miou": result.best_miou,
        "resumed_from_epoch": result.resumed_from_epoch,
        "train_images": len(data.train),
        "validation_images": len(data.validation),
        "dataset_hash": dataset_hash,
    }


def model_dir(storage_root: str, dataset_hash: str, out: str | None) -> str:
    """Where checkpoints go: the given folder, else one per dataset under the storage root."""
    from plas.segment.card import model_dir

    return out or str(model_dir(storage_root, "propagated", dataset_hash))


@flow(name="train-segmenter", log_prints=True)
def train_segmenter(params: TrainParams) -> dict[str, Any]:
    """Train DeepLabv3+ on the propagated masks of the catalog's training surveys."""
    from plas.segment.catalog_data import training_data

    catalog = load_catalog(params.catalog)
    dataset_hash = training_data(catalog).description["dataset_hash"]
    storage = runtime.result_storage(catalog.storage.root)
    return train_task.with_options(result_storage=storage)(
        params.catalog,
        model_dir(catalog.storage.root, dataset_hash, params.out),
        dataset_hash,
        catalog.training.model_dump_json(),
    )


@flow(name="train-and-evaluate", log_prints=True)
def train_and_evaluate(params: TrainParams) -> dict[str, Any]:
    """Train, then score the best checkpoint on the catalog's evaluation surveys."""
    trained = train_segmenter(params)
    catalog = load_catalog(params.catalog)
    storage = runtime.result_storage(catalog.storage.root)
    evaluate = evaluate_task.with_options(result_storage=storage)
    evaluations = evaluate(params.catalog, trained["checkpoint"], _sha256(trained["checkpoint"]))
    return {**trained, "evaluations": evaluations}


def _sha256(path: str) -> str:
    from plas.segment.card import file_sha256

    return file_sha256(Path(path))
