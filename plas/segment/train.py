"""Train DeepLabv3+ on (propagated or dense) masks, resumable after a kill or a task retry.

Every epoch ends with an atomic ``last.pt`` (model, optimiser, loss scaler, epoch, RNG state,
best score, history) and, when validation mIoU improved, ``best.pt``; each gets a model card.
A new call with the same ``out_dir`` continues from ``last.pt``: the epoch counter goes on, and
because every crop is drawn from a generator seeded by (seed, epoch, index) the resumed run
sees the data it would have seen without the interruption. Learning rates are a function of the
step alone (:func:`learning_rate_factor`), so a resumed run follows the same schedule.

For a pretrained encoder (see :class:`~plas.config.TrainConfig`): the encoder learns at a tenth
of the decoder's rate, both rates warm up over the first epoch and then decay along a cosine,
and the encoder's batch-norm layers keep their ImageNet statistics, because a batch of 4 crops
estimates them badly; ``encoder_frozen_epochs`` lets the decoder learn on fixed ImageNet features
first. Measured on EilatMixx (bench/stage_two.py, dense masks, 8 epochs of 17 steps on 2 CPU
cores, one seed), these settings, the paper's plain Adam (1e-3 everywhere, constant, batch norm
trained) and a frozen encoder all reach 6-7 validation mIoU. Not for want of steps alone: such a
model scores 16 mIoU on its own training photos, but a linear classifier on the frozen encoder's
features (300 Adam steps, no decoder) scores about 60 there and still only 7-9 on held-out
photos (bench/stage_two_probe.py): these features tell little about a photo they were not
fitted on, nor about the right half of a tile whose left half they were fitted on (11 mIoU):
the fit is mostly memorised layout, not a pairing or resizing bug.

Two levers against the photo-to-photo shift, both off by default: a per-channel colour jitter
of the training crops (``channel_gain_jitter``, ``channel_offset_jitter``) and class weights in
the loss (``class_weighting``). In a 4-fold photo cross-validation on EilatMixx (8 epochs, one
seed) neither raised validation mIoU over the plain run's 7.8 (bench/stage_two.py ``--folds``).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from plas.config import TrainConfig, refuse_changed_settings
from plas.labels import IGNORE
from plas.segment.augment import ChannelJitter
from plas.segment.card import build_card, card_path, write_card
from plas.segment.data import CropDataset, EpochSampler, Sample, in_memory
from plas.segment.evaluate import evaluate_model
from plas.segment.loss import class_weights, pixel_counts
from plas.segment.model import (
    atomic_save,
    autocast,
    build_model,
    normalisation,
    pretrained_source,
    read_checkpoint,
    resolve_device,
    uses_grad_scaler,
)
from plas.segment.predict import InferenceSettings
from plas.store.outputs import OutputFolder, join
from plas.version import code_version

log = logging.getLogger(__name__)

LAST = "last.pt"
BEST = "best.pt"
CHECKPOINT_FORMAT = 2  # 2: records normalisation and the pretrained source


@dataclass(frozen=True)
class SegmentationData:
    """What to train on: split samples, the label set's class names, and a description of the
    data for the model card (catalogue version, surveys, label source ...; JSON values only)."""

    train: Sequence[Sample]
    validation: Sequence[Sample]
    class_names: Sequence[str]
    description: dict[str, Any] = field(default_factory=dict)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def card_data(self) -> dict[str, Any]:
        return {
            **self.description,
            "train_images": len(self.train),
            "validation_images": len(self.validation),
            "train_groups": sorted({s.group for s in self.train}),
            "validation_groups": sorted({s.group for s in self.validation}),
        }


@dataclass(frozen=True)
class EpochRecord:
    """One epoch: mean training loss per labelled pixel, validation scores (None without
    validation samples), and wall-clock seconds."""

    epoch: int
    loss: float
    seconds: float
    pa: float | None = None
    mpa: float | None = None
    miou: float | None = None

    def log_line(self, epochs: int) -> str:
        line = f"epoch {self.epoch}/{epochs} loss {self.loss:.4f}"
        if self.miou is not None:
            line += (
                f" val PA {100 * self.pa:.2f} mPA {100 * self.mpa:.2f} mIoU {100 * self.miou:.2f}"
            )
        return line + f" {self.seconds:.1f} s/epoch"


@dataclass(frozen=True)
class TrainResult:
    """Checkpoints as local files (``out_dir``: the output folder or its local cache) and where
    they are kept (``location``: the folder's URI)."""

    out_dir: Path
    location: str
    last_checkpoint: Path
    best_checkpoint: Path
    epochs_completed: int
    best_epoch: int
    best_miou: float | None
    history: list[EpochRecord]
    stopped_early: bool
    resumed_from_epoch: int  # 0 = started fresh

    @property
    def best_uri(self) -> str:
        return join(self.location, BEST)

    @property
    def last_uri(self) -> str:
        return join(self.location, LAST)


@dataclass
class _Progress:
    """The training state a checkpoint must carry besides the weights."""

    epoch: int = 0
    best_miou: float | None = None
    best_epoch: int = 0
    epochs_without_improvement: int = 0
    stopped_early: bool = False
    history: list[EpochRecord] = field(default_factory=list)
    pretrained: dict[str, Any] | None = None  # where the encoder's starting weights came from


def train_segmenter(
    data: SegmentationData,
    config: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = True,
    on_epoch_end: Callable[[EpochRecord], None] | None = None,
) -> TrainResult:
    """Train (or continue training) until ``config.epochs`` or early stopping; see module doc.

    A finished run called again returns at once: that is what makes a retried task cheap.
    ``out_dir`` may be a URL (``s3://...``): checkpoints are then written to a local cache and
    copied to it after every epoch, best before last, and a resumed run starts from the
    bucket's ``last.pt`` (:class:`~plas.store.outputs.OutputFolder`).
    """
    folder = OutputFolder(out_dir)
    if resume:
        for name in (BEST, card_path(Path(BEST)).name, LAST, card_path(Path(LAST)).name):
            folder.fetch(name)
    out_dir = folder.local
    device = resolve_device(config.device)
    resuming = resume and (out_dir / LAST).is_file()
    # Starting weights are only read for a fresh run; a resumed one takes the checkpoint's.
    model = build_model(config, data.num_classes, load_weights=not resuming)
    # Channels-last activations: about a fifth faster per step on a CPU (oneDNN), no change in
    # what is computed.
    model = model.to(device, memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(parameter_groups(model, config))
    scaler = torch.amp.GradScaler(device.type, enabled=uses_grad_scaler(device, config.precision))
    progress = _Progress()
    torch.manual_seed(config.seed)
    if resuming:
        progress = _restore(out_dir / LAST, config, data, model, optimizer, scaler)
        log.info("resuming %s after epoch %d", out_dir / LAST, progress.epoch)
    else:
        progress.pretrained = pretrained_source(config)
    resumed_from = progress.epoch
    if progress.stopped_early or progress.epoch >= config.epochs:
        return _result(folder, progress, resumed_from)

    dataset = CropDataset(
        data.train,
        crop_size=config.crop_size,
        normalisation=normalisation(config),
        scale=config.scale,
        crops_per_image=config.crops_per_image,
        seed=config.seed,
        channel_jitter=ChannelJitter(config.channel_gain_jitter, config.channel_offset_jitter),
    )
    weights = _loss_weights(dataset, data.num_classes, config, device)
    batch_size = min(config.batch_size, len(dataset))
    if batch_size < 2:
        raise ValueError("training needs at least 2 crops per epoch (batch norm); add images")
    sampler = EpochSampler(len(dataset), config.seed)
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=config.num_workers,
        persistent_workers=config.num_workers > 0,
        pin_memory=device.type == "cuda",
        drop_last=True,  # a batch of one would break batch norm in the ASPP pooling branch
    )
    validation = [in_memory(s) for s in data.validation]  # decoded once, scored every epoch
    settings = InferenceSettings(
        normalisation=normalisation(config),
        scale=config.scale,
        tile_size=config.tile_size,
        tile_overlap=config.tile_overlap,
        batch_size=config.batch_size,
        device=str(device),
        precision=config.precision,
    )
    for epoch in range(progress.epoch + 1, config.epochs + 1):
        started = time.perf_counter()
        sampler.set_epoch(epoch)
        schedule = _Schedule(config, len(loader), epoch)
        loss = _train_one_epoch(model, loader, optimizer, scaler, device, config, schedule, weights)
        scores = None
        if validation:
            scores = evaluate_model(model, validation, data.class_names, settings).scores
        record = EpochRecord(
            epoch=epoch,
            loss=loss,
            seconds=time.perf_counter() - started,
            pa=scores.pa if scores else None,
            mpa=scores.mpa if scores else None,
            miou=scores.miou if scores else None,
        )
        improved = _update(progress, record, config)
        folder.publish(_save(out_dir, model, optimizer, scaler, progress, config, data, improved))
        log.info(record.log_line(config.epochs))
        if on_epoch_end is not None:
            on_epoch_end(record)
        if progress.stopped_early:
            log.info(
                "early stop: no better validation mIoU for %d epochs",
                config.early_stopping_patience,
            )
            break
    return _result(folder, progress, resumed_from)


def parameter_groups(model: torch.nn.Module, config: TrainConfig) -> list[dict[str, Any]]:
    """Adam groups: the encoder at ``encoder_learning_rate``, the decoder and head at
    ``learning_rate``; each group's ``base_lr`` is what the schedule scales."""
    encoder_rate = config.encoder_learning_rate
    if encoder_rate is None:
        encoder_rate = config.learning_rate / (10 if config.pretrained == "imagenet" else 1)
    encoder = list(model.encoder.parameters())
    encoder_ids = {id(p) for p in encoder}
    rest = [p for p in model.parameters() if id(p) not in encoder_ids]
    return [
        {"params": encoder, "lr": encoder_rate, "base_lr": encoder_rate},
        {"params": rest, "lr": config.learning_rate, "base_lr": config.learning_rate},
    ]


def learning_rate_factor(step: int, total_steps: int, warmup_steps: int, schedule: str) -> float:
    """Multiplier of the base rates at ``step`` (0-based) of ``total_steps``: a linear rise over
    ``warmup_steps``, then constant or a cosine decay that reaches 0 after the last step."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    if schedule == "constant":
        return 1.0
    decay_steps = max(total_steps - warmup_steps, 1)
    progress = min((step - warmup_steps) / decay_steps, 1.0)
    return 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass(frozen=True)
class _Schedule:
    """The learning-rate factors of one epoch's steps."""

    config: TrainConfig
    steps_per_epoch: int
    epoch: int  # 1-based

    def factor(self, index: int) -> float:
        step = (self.epoch - 1) * self.steps_per_epoch + index
        total = self.config.epochs * self.steps_per_epoch
        warmup = round(self.config.warmup_epochs * self.steps_per_epoch)
        return learning_rate_factor(step, total, warmup, self.config.schedule)


def freezes_encoder_batchnorm(config: TrainConfig) -> bool:
    if config.encoder_batchnorm == "auto":
        return config.pretrained == "imagenet"
    return config.encoder_batchnorm == "frozen"


def _train_mode(model: torch.nn.Module, config: TrainConfig) -> None:
    """Training mode, with the encoder's batch-norm layers in eval mode when they are frozen
    (their running statistics stay; their scale and shift still learn)."""
    model.train()
    if freezes_encoder_batchnorm(config):
        for module in model.encoder.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.eval()


def _loss_weights(
    dataset: CropDataset, num_classes: int, config: TrainConfig, device: torch.device
) -> torch.Tensor | None:
    """Per-class cross-entropy weights from the training masks at the training scale; None
    when every pixel counts the same."""
    if config.class_weighting == "none":
        return None
    masks = (dataset.pair(i)[1] for i in range(len(dataset.samples)))
    weights = class_weights(
        pixel_counts(masks, num_classes), config.class_weighting, config.class_weight_max
    )
    log.info(
        "class weights (%s): %s", config.class_weighting, [round(float(w), 3) for w in weights]
    )
    return torch.from_numpy(weights).to(device)


def _train_one_epoch(model, loader, optimizer, scaler, device, config, schedule, weights) -> float:
    """Mean cross-entropy per labelled pixel (ignore = 255) over one epoch; with class
    ``weights``, the weighted mean (each pixel counts its class's weight)."""
    _train_mode(model, config)
    encoder_learns = schedule.epoch > config.encoder_frozen_epochs
    for parameter in model.encoder.parameters():
        parameter.requires_grad_(encoder_learns)
    loss_sum, labelled_sum = 0.0, 0
    for index, (images, masks) in enumerate(loader):  # [B, 3, S, S], [B, S, S]
        images = images.to(device, non_blocking=True, memory_format=torch.channels_last)
        masks = masks.to(device, non_blocking=True)
        known = masks != IGNORE
        labelled = float(weights[masks[known]].sum()) if weights is not None else int(known.sum())
        if labelled == 0:
            continue
        for group in optimizer.param_groups:
            group["lr"] = group["base_lr"] * schedule.factor(index)
        with autocast(device, config.precision):
            logits = model(images)  # [B, C, S, S]
        loss = F.cross_entropy(
            logits.float(), masks, weight=weights, ignore_index=IGNORE, reduction="sum"
        )
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss / labelled).backward()
        scaler.step(optimizer)
        scaler.update()
        loss_sum += float(loss.detach())
        labelled_sum += labelled
    if labelled_sum == 0:
        raise ValueError("no labelled pixel in any training crop of this epoch")
    return loss_sum / labelled_sum


def _update(progress: _Progress, record: EpochRecord, config: TrainConfig) -> bool:
    """Fold one epoch into the progress; True when it is the new best (by validation mIoU, or
    every epoch when there is no validation set)."""
    progress.epoch = record.epoch
    progress.history.append(record)
    improved = record.miou is None or progress.best_miou is None or record.miou > progress.best_miou
    if improved:
        progress.best_miou = record.miou
        progress.best_epoch = record.epoch
        progress.epochs_without_improvement = 0
    else:
        progress.epochs_without_improvement += 1
    patience = config.early_stopping_patience
    progress.stopped_early = (
        patience is not None and progress.epochs_without_improvement >= patience
    )
    return improved


def _save(out_dir, model, optimizer, scaler, progress, config, data, improved) -> list[str]:
    """Write the epoch's checkpoints and cards; returns their names in write order."""
    model_state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    meta = {
        "format": CHECKPOINT_FORMAT,
        "code_version": code_version(),
        "config": config.model_dump(mode="json"),
        "normalisation": normalisation(config).as_dict(),
        "pretrained": progress.pretrained,
        "num_classes": data.num_classes,
        "class_names": list(data.class_names),
        "data": json.loads(json.dumps(data.card_data())),
        "epoch": progress.epoch,
        "best_miou": progress.best_miou,
        "best_epoch": progress.best_epoch,
        "epochs_without_improvement": progress.epochs_without_improvement,
        "stopped_early": progress.stopped_early,
        "history": [asdict(r) for r in progress.history],
    }
    last = {
        **meta,
        "model": model_state,
        "optimizer": optimizer.state_dict(),
        "scaler": scaler.state_dict(),
        "rng": _rng_state(),
    }
    # best.pt before last.pt: a kill in between leaves last.pt one epoch behind, and resuming
    # redoes that epoch, so last.pt never names a best epoch that best.pt does not hold.
    written = []
    if improved:
        atomic_save({**meta, "model": model_state}, out_dir / BEST)
        _write_card(out_dir / BEST, meta, data, progress.history[-1])
        written += [BEST, card_path(out_dir / BEST).name]
    atomic_save(last, out_dir / LAST)
    _write_card(out_dir / LAST, meta, data, progress.history[-1])
    return [*written, LAST, card_path(out_dir / LAST).name]


def _write_card(checkpoint: Path, meta: dict, data: SegmentationData, record: EpochRecord) -> None:
    metrics = {
        "epoch": record.epoch,
        "train_loss": record.loss,
        "validation": None
        if record.miou is None
        else {"pa": record.pa, "mpa": record.mpa, "miou": record.miou},
        "best_epoch": meta["best_epoch"],
        "best_validation_miou": meta["best_miou"],
        "seconds_per_epoch": record.seconds,
        "history": meta["history"],
    }
    parameters = {
        **meta["config"],
        "num_classes": meta["num_classes"],
        "optimizer": "Adam",
        "normalisation": meta["normalisation"],
        "pretrained_source": meta["pretrained"],
    }
    card = build_card(
        checkpoint,
        data=meta["data"],
        parameters=parameters,
        metrics=metrics,
        class_names=meta["class_names"],
    )
    write_card(checkpoint, card)


def _rng_state() -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


# Settings that may change between a run and its resumption (more epochs, other loaders ...).
_RESUMABLE_CHANGES = {
    "epochs",
    "early_stopping_patience",
    "num_workers",
    "device",
    "tile_size",
    "tile_overlap",
}


def _restore(path, config, data, model, optimizer, scaler) -> _Progress:
    checkpoint = read_checkpoint(path)
    classes = checkpoint["num_classes"]
    # A setting added after the checkpoint was written ran at its default (off) in that run.
    defaults = {name: spec.default for name, spec in TrainConfig.model_fields.items()}
    refuse_changed_settings(
        path,
        {**defaults, **checkpoint["config"]},
        config.model_dump(mode="json"),
        _RESUMABLE_CHANGES,
        [f"num_classes: {classes} -> {data.num_classes}"] if classes != data.num_classes else [],
    )
    model.load_state_dict(checkpoint["model"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    scaler.load_state_dict(checkpoint["scaler"])
    torch.set_rng_state(checkpoint["rng"]["torch"])
    if "cuda" in checkpoint["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"])
    return _Progress(
        epoch=int(checkpoint["epoch"]),
        best_miou=checkpoint["best_miou"],
        best_epoch=int(checkpoint["best_epoch"]),
        epochs_without_improvement=int(checkpoint["epochs_without_improvement"]),
        stopped_early=bool(checkpoint["stopped_early"]),
        history=[EpochRecord(**r) for r in checkpoint["history"]],
        pretrained=checkpoint.get("pretrained"),
    )


def _result(folder: OutputFolder, progress: _Progress, resumed_from: int) -> TrainResult:
    return TrainResult(
        out_dir=folder.local,
        location=folder.uri,
        last_checkpoint=folder.local_path(LAST),
        best_checkpoint=folder.local_path(BEST),
        epochs_completed=progress.epoch,
        best_epoch=progress.best_epoch,
        best_miou=progress.best_miou,
        history=list(progress.history),
        stopped_early=progress.stopped_early,
        resumed_from_epoch=resumed_from,
    )
