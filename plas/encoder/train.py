"""Train the SSN encoder on in-memory samples: seeded, resumable, cached, with a model card.

The encoder starts from what the engine would use (:func:`plas.engine.features.build_encoder`:
the seeded random initialisation, or ``engine.weights``) and keeps its batch-norm statistics
frozen (eval mode), so the function trained is exactly the engine's feature function and a short
training refines it rather than replacing it. Each iteration draws seeded random crops
(:mod:`plas.encoder.data`), runs the soft superpixel iterations and minimises label
reconstruction + ``compactness_weight`` x compactness with Adam.

With an ``out_dir``, ``<name>.last.pt`` (weights, optimiser, loss scaler, history) is written
atomically every ``checkpoint_interval`` iterations and a rerun continues from it; the final
``<name>.pt`` is a plain encoder state dict (what ``--weights`` and
``propagation.engine.weights`` load) with ``<name>.card.json`` beside it. The card records the
cache key (data hash, parameters, code version): a call whose key matches returns at once.
``out_dir`` may be a URL (:class:`~plas.store.outputs.OutputFolder`): each checkpoint is copied
up as it is written, so a run resumed on another machine continues from the bucket's.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from plas.cache_keys import cache_key
from plas.config import EncoderTrainConfig, PropagationConfig, refuse_changed_settings
from plas.encoder.data import (
    CropBatch,
    EncoderSample,
    check_samples,
    crop_side,
    draw_batch,
    rescaled,
    samples_hash,
)
from plas.encoder.ssn import compactness_loss, label_loss, soft_superpixels, ssn_features
from plas.engine.features import build_encoder
from plas.engine.grid import Grid, grid_for
from plas.segment.card import build_card, card_path, write_card
from plas.segment.model import atomic_save, autocast, resolve_device, uses_grad_scaler
from plas.store.outputs import OutputFolder, file_sha256, split_file_uri
from plas.version import code_version

log = logging.getLogger(__name__)

WEIGHTS = "encoder.pt"
MODEL = "SSN encoder (plas.engine.features.SSNEncoder)"
# Settings a resumed run may change: train longer, checkpoint or log at another pace, move device.
_RESUMABLE_CHANGES = {"iterations", "checkpoint_interval", "log_interval", "device"}


@dataclass(frozen=True)
class IterationRecord:
    """One optimiser step: total, label and compactness loss, and wall-clock seconds."""

    iteration: int
    loss: float
    label: float
    compactness: float
    seconds: float


@dataclass(frozen=True)
class EncoderTrainResult:
    """The trained ``state_dict`` (also at the URI ``weights`` when written), the iterations
    done, the iteration a resumed run started after (0 = fresh), whether the cache answered,
    the history (empty on a cache hit: it is in the card), the cache key, and the loss on fixed
    crops before and after training."""

    state_dict: dict[str, torch.Tensor] = field(repr=False)
    weights: str | None
    iterations_completed: int
    resumed_from_iteration: int
    cache_hit: bool
    history: list[IterationRecord]
    cache_key: str
    monitor_loss_before: float
    monitor_loss_after: float

    @property
    def seconds_per_iteration(self) -> float | None:
        return _mean([r.seconds for r in self.history])


def training_key(data_hash: str, config: EncoderTrainConfig, propagation: PropagationConfig) -> str:
    """Cache key of a training: the data, every parameter, the starting encoder and the code."""
    return cache_key("encoder", data_hash, _parameters(config, propagation))


def cached_result(weights: str | Path, key: str) -> EncoderTrainResult | None:
    """The finished training at ``weights`` (a local path or a URL) when its card carries
    ``key``, else None."""
    folder, name = split_file_uri(weights)
    return _cached_result(OutputFolder(folder), name, key)


def _cached_result(folder: OutputFolder, name: str, key: str) -> EncoderTrainResult | None:
    local = folder.fetch(name)
    card = folder.fetch(card_path(Path(name)).name)
    if local is None or card is None:
        return None
    recorded = json.loads(card.read_text())
    if recorded.get("cache_key") != key or recorded.get("checkpoint_sha256") != file_sha256(local):
        return None
    state = torch.load(local, map_location="cpu", weights_only=True)
    metrics = recorded["metrics"]
    done = int(metrics["iterations"])
    return EncoderTrainResult(
        state,
        folder.uri_of(name),
        done,
        done,
        True,
        [],
        key,
        metrics["monitor_loss_before"],
        metrics["monitor_loss_after"],
    )


def fit_encoder(
    samples: Sequence[EncoderSample],
    config: EncoderTrainConfig,
    out_dir: str | Path | None = None,
    resume: bool = True,
    *,
    propagation: PropagationConfig = PropagationConfig(),
    data_hash: str | None = None,
    description: dict[str, Any] | None = None,
    class_names: Sequence[str] = (),
    weights_name: str = WEIGHTS,
    progress: Callable[[str], None] = log.info,
) -> EncoderTrainResult:
    """Train the encoder of ``propagation.engine`` on ``samples``; see the module doc.

    ``data_hash`` names the samples when the caller knows them more cheaply than by hashing
    their bytes (the catalogue's image ids); ``description`` and ``class_names`` go into the
    card. Without ``out_dir`` nothing is written and nothing is cached.
    """
    data_hash = data_hash or samples_hash(samples)
    key = training_key(data_hash, config, propagation)
    folder = OutputFolder(out_dir) if out_dir is not None else None
    if folder is not None and (hit := _cached_result(folder, weights_name, key)) is not None:
        progress(f"cache hit: {hit.weights} was trained on the same data with the same settings")
        return hit
    if propagation.engine.feature_mode != "ssn":
        raise ValueError("only the 'ssn' feature mode has an encoder to train")
    check_samples(samples, config.labels)
    prepared = [rescaled(s, config.scale) for s in samples]
    side = crop_side(prepared, config.crop_size)
    device = resolve_device(config.device)
    weights = folder.local_path(weights_name) if folder is not None else None
    checkpoint = weights.with_suffix(".last.pt") if weights is not None else None
    if folder is not None and resume:
        folder.fetch(checkpoint.name)  # an interrupted run's, from the bucket

    encoder = build_encoder(propagation.engine, device)  # eval: batch norm statistics stay fixed
    optimizer = torch.optim.Adam(encoder.parameters(), lr=config.learning_rate)
    scaler = torch.amp.GradScaler(device.type, enabled=uses_grad_scaler(device, config.precision))
    history: list[IterationRecord] = []
    initial: float | None = None
    if resume and checkpoint is not None and checkpoint.is_file():
        history, initial = _restore(
            checkpoint, config, propagation, data_hash, encoder, optimizer, scaler
        )
        progress(f"resuming {checkpoint} after iteration {len(history)}")
    resumed_from = len(history)

    losses = _Objective(
        encoder, grid_for(side, side, config.num_superpixels), config, propagation, device
    )
    # Fixed crops (iteration 0's draw; training draws from 1 on) scored before and after: the
    # per-iteration loss of a few random crops is too noisy to show progress.
    monitor = draw_batch(
        prepared, side, config.monitor_crops, config.held_out_fraction, config.seed, 0
    )
    initial = initial if initial is not None else _monitor_loss(losses, monitor, config.batch_size)
    for iteration in range(resumed_from + 1, config.iterations + 1):
        started = time.perf_counter()
        batch = draw_batch(
            prepared, side, config.batch_size, config.held_out_fraction, config.seed, iteration
        )
        loss, label, compact = losses(batch)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        history.append(
            IterationRecord(
                iteration, loss.item(), label.item(), compact.item(), time.perf_counter() - started
            )
        )
        if iteration % config.log_interval == 0 or iteration == config.iterations:
            progress(_log_line(history, config))
        if checkpoint is not None and (
            iteration % config.checkpoint_interval == 0 or iteration == config.iterations
        ):
            _save_checkpoint(
                checkpoint,
                encoder,
                optimizer,
                scaler,
                history,
                initial,
                config,
                propagation,
                data_hash,
            )
            folder.publish([checkpoint.name])
    final = _monitor_loss(losses, monitor, config.batch_size)
    progress(f"loss on {config.monitor_crops} fixed crops: {initial:.4f} before, {final:.4f} after")

    state = {k: v.detach().cpu() for k, v in encoder.state_dict().items()}
    if weights is not None:
        atomic_save(state, weights)
        data = {
            **(description or {}),
            "data_hash": data_hash,
            "images": len(samples),
            "labels": config.labels,
        }
        card = build_card(
            weights,
            data=data,
            parameters=_parameters(config, propagation),
            metrics=_metrics(history, initial, final),
            class_names=list(class_names),
            model=MODEL,
        )
        write_card(weights, {**card, "cache_key": key})
        # The card last: a run killed between the two leaves no card, so no false cache hit.
        folder.publish([weights.name, card_path(weights).name])
    return EncoderTrainResult(
        state,
        folder.uri_of(weights_name) if folder is not None else None,
        len(history),
        resumed_from,
        False,
        history,
        key,
        initial,
        final,
    )


class _Objective:
    """The SSN loss of a batch of crops: the encoder (under mixed precision: fp16 AMP on CUDA
    for 'auto'), then the soft iterations and the losses in float32. Returns (total, label,
    compactness)."""

    def __init__(
        self,
        encoder: nn.Module,
        grid: Grid,
        config: EncoderTrainConfig,
        propagation: PropagationConfig,
        device: torch.device,
    ) -> None:
        self.encoder, self.grid, self.config = encoder, grid, config
        self.propagation, self.device = propagation, device

    def _encode(self, xylab: torch.Tensor) -> torch.Tensor:
        # Contiguous input: on the CPU the convolutions' backward pass is about 1.5x slower in
        # the channels_last layout that the engine's inference uses.
        with autocast(self.device, self.config.precision):
            return self.encoder(xylab.contiguous())

    def __call__(self, batch: CropBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        features = ssn_features(
            batch.images.to(self.device),
            self.grid,
            self._encode,
            self.propagation.engine,
            self.propagation.single,
        ).float()
        superpixels = soft_superpixels(features, self.grid, self.config.ssn_iterations)
        parts = batch.source.shape[0]  # every part scored against the same assignment
        label = label_loss(
            superpixels.assignment.repeat(parts, 1, 1),
            batch.classes.to(self.device).repeat(parts, 1),
            batch.source.flatten(0, 1).to(self.device),
            batch.target.flatten(0, 1).to(self.device),
        )
        compact = compactness_loss(features, superpixels)
        return label + self.config.compactness_weight * compact, label, compact


def _parameters(config: EncoderTrainConfig, propagation: PropagationConfig) -> dict[str, Any]:
    """Everything that shapes the result: the training settings, the engine's feature settings,
    the bandwidths of the distance, and the starting weights (by content)."""
    engine = propagation.engine
    start = engine.weights
    return {
        **config.model_dump(mode="json"),
        "engine": engine.model_dump(
            mode="json", include={"feature_mode", "lab_input", "feature_channels", "seed"}
        ),
        "bandwidths": propagation.single.model_dump(
            mode="json", include={"sigma_feature", "sigma_xy"}
        ),
        "initial_weights": None
        if start is None
        else {"path": str(start), "sha256": file_sha256(start)},
        "optimizer": "Adam",
    }


def _mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _log_line(history: list[IterationRecord], config: EncoderTrainConfig) -> str:
    recent = history[-config.log_interval :]
    return (
        f"iteration {history[-1].iteration}/{config.iterations} "
        f"loss {_mean([r.loss for r in recent]):.4f} "
        f"(label {_mean([r.label for r in recent]):.4f}, "
        f"compactness {_mean([r.compactness for r in recent]):.4f}) "
        f"{_mean([r.seconds for r in recent]):.2f} s/iteration"
    )


def _monitor_loss(losses: _Objective, batch: CropBatch, chunk: int) -> float:
    """Mean loss over the fixed crops, ``chunk`` crops per forward pass (memory stays that of
    a training batch)."""
    with torch.no_grad():
        values = [
            losses(batch.crops(start, start + chunk))[0].item()
            for start in range(0, batch.images.shape[0], chunk)
        ]
    return sum(values) / len(values)


def _metrics(history: list[IterationRecord], initial: float, final: float) -> dict[str, Any]:
    """Loss on the fixed crops before and after, the training loss at the start and the end
    (means over a tenth of the run), speed, and the history."""
    window = max(1, len(history) // 10)
    return {
        "iterations": len(history),
        "monitor_loss_before": initial,
        "monitor_loss_after": final,
        "initial_loss": _mean([r.loss for r in history[:window]]),
        "final_loss": _mean([r.loss for r in history[-window:]]),
        "seconds_per_iteration": _mean([r.seconds for r in history]),
        "history": [asdict(r) for r in history],
    }


def _save_checkpoint(
    path, encoder, optimizer, scaler, history, initial, config, propagation, data_hash
):
    atomic_save(
        {
            "code_version": code_version(),
            "data_hash": data_hash,
            "config": config.model_dump(mode="json"),
            "parameters": _parameters(config, propagation),
            "encoder": {k: v.detach().cpu() for k, v in encoder.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "scaler": scaler.state_dict(),
            "history": [asdict(r) for r in history],
            "monitor_loss_before": initial,
        },
        path,
    )


def _restore(path, config, propagation, data_hash, encoder, optimizer, scaler):
    """Load ``path`` into the encoder, optimiser and scaler; refuse other data or settings."""
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    refuse_changed_settings(
        path,
        checkpoint["parameters"],
        _parameters(config, propagation),
        _RESUMABLE_CHANGES,
        ["training data"] if checkpoint["data_hash"] != data_hash else [],
    )
    encoder.load_state_dict(checkpoint["encoder"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    scaler.load_state_dict(checkpoint["scaler"])
    history = [IterationRecord(**r) for r in checkpoint["history"]]
    return history, float(checkpoint["monitor_loss_before"])
