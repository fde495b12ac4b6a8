"""Stage Two as flows: `train_segmenter`, and `train_and_evaluate` (the train-evaluate deployment).

Training is cached by (dataset hash, training parameters, code version): the same images, labels
and split train once. A retried or interrupted training task resumes from the last checkpoint
(plas.segment.train keeps one every epoch) instead of restarting. Training runs in the flow's
own process, not on a Dask worker: PyTorch data-loader processes cannot start inside Dask's
daemonic worker processes; put the Prefect worker on a GPU host to train on a GPU.
"""

from __future__ import annotations

from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import CacheKeyFnPolicy
from pydantic import BaseModel, Field

from plas.cache_keys import cache_key
from plas.catalog import Catalog, load_catalog
from plas_flows import runtime
from plas_flows.evaluate import SurveyEvaluation, evaluate_task
from plas_flows.params import TrainParams
from plas_flows.retry import transient_retries


class TrainingSummary(BaseModel):
    """The checkpoints of a training run and how it went."""

    checkpoint: str = Field(description="best.pt: the epoch with the best validation mIoU")
    last_checkpoint: str = Field(description="last.pt: where a retried run resumes")
    epochs_completed: int
    best_epoch: int
    best_validation_miou: float | None = Field(description="None without validation images")
    resumed_from_epoch: int = Field(description="0 = started fresh")
    train_images: int
    validation_images: int
    dataset_hash: str


class TrainEvaluation(TrainingSummary):
    """A training run and the scores of its best checkpoint."""

    evaluations: dict[str, SurveyEvaluation] = Field(description="survey id -> scores")


def training_key(dataset_hash: str, config_json: str) -> str:
    return cache_key("train", dataset_hash, config_json)


def _train_cache_key(context: Any, parameters: dict[str, Any]) -> str:
    config_json = parameters["catalog"].training.model_dump_json()
    return training_key(parameters["dataset_hash"], config_json)


@task(
    name="train-segmenter",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_train_cache_key),
    persist_result=True,
    **transient_retries(backoff_factor=5),
)
def train_task(catalog: Catalog, out_dir: str, dataset_hash: str) -> TrainingSummary:
    """Train (resuming from ``out_dir/last.pt`` when present) and return the checkpoints."""
    from plas.segment.catalog_data import training_data
    from plas.segment.train import train_segmenter as fit

    logger = get_run_logger()
    config = catalog.training
    data = training_data(catalog)
    result = fit(
        data,
        config,
        out_dir,
        resume=True,
        on_epoch_end=lambda record: logger.info(record.log_line(config.epochs)),
    )
    return TrainingSummary(
        checkpoint=result.best_uri,
        last_checkpoint=result.last_uri,
        epochs_completed=result.epochs_completed,
        best_epoch=result.best_epoch,
        best_validation_miou=result.best_miou,
        resumed_from_epoch=result.resumed_from_epoch,
        train_images=len(data.train),
        validation_images=len(data.validation),
        dataset_hash=dataset_hash,
    )


def model_dir(storage_root: str, dataset_hash: str, out: str | None) -> str:
    """Where checkpoints go: the given folder, else one per dataset under the storage root."""
    from plas.segment.card import model_dir

    return out or model_dir(storage_root, "propagated", dataset_hash)


@flow(name="train-segmenter", log_prints=True)
def train_segmenter(params: TrainParams) -> TrainingSummary:
    """Train DeepLabv3+ on the propagated masks of the catalog's training surveys."""
    return train(load_catalog(params.catalog), params)


@flow(name="train-and-evaluate", log_prints=True)
def train_and_evaluate(params: TrainParams) -> TrainEvaluation:
    """Train, then score the best checkpoint on the catalog's evaluation surveys."""
    return train_then_evaluate(load_catalog(params.catalog), params)


def train(catalog: Catalog, params: TrainParams) -> TrainingSummary:
    """:func:`train_segmenter` in a flow that has read the catalogue already."""
    from plas.segment.catalog_data import training_data

    dataset_hash = training_data(catalog).description["dataset_hash"]
    storage = runtime.result_storage(catalog.storage.root)
    return train_task.with_options(result_storage=storage)(
        catalog, model_dir(catalog.storage.root, dataset_hash, params.out), dataset_hash
    )


def train_then_evaluate(catalog: Catalog, params: TrainParams) -> TrainEvaluation:
    """:func:`train_and_evaluate` in a flow that has read the catalogue already."""
    trained = train(catalog, params)
    storage = runtime.result_storage(catalog.storage.root)
    evaluate = evaluate_task.with_options(result_storage=storage)
    scored = evaluate(catalog, trained.checkpoint, _sha256(trained.checkpoint))
    return TrainEvaluation(**trained.model_dump(), evaluations=scored.evaluations)


def _sha256(path: str) -> str:
    from plas.store.outputs import file_sha256

    return file_sha256(path)
