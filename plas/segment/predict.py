"""Inference: overlapping tiles with averaged logits, so any image size fits in memory.

The model runs at the resolution it was trained at (``TrainConfig.scale``); the averaged logits
are resized back to the full image before the argmax, so a predicted mask always matches the
pixel grid of its photo (and of its propagated mask in the store).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from plas.segment.data import rescale_image
from plas.segment.encoders import Normalisation
from plas.segment.model import INPUT_MULTIPLE, autocast


@dataclass(frozen=True)
class InferenceSettings:
    """How to run a trained model: the input normalisation and scale it was trained with,
    tiling, device, precision."""

    normalisation: Normalisation
    scale: float = 1.0
    tile_size: int = 512
    tile_overlap: int = 64
    batch_size: int = 4
    device: str = "cpu"
    precision: str = "auto"

    @classmethod
    def from_checkpoint(cls, meta: dict, device: str, batch_size: int = 4) -> InferenceSettings:
        config = meta["config"]
        return cls(
            normalisation=Normalisation.from_dict(meta["normalisation"]),
            scale=float(config["scale"]),
            tile_size=int(config["tile_size"]),
            tile_overlap=int(config["tile_overlap"]),
            batch_size=batch_size,
            device=device,
            precision=str(config["precision"]),
        )


@dataclass(frozen=True)
class Prediction:
    """mask uint8 [H, W] (class index), confidence uint8 [H, W] (top softmax probability x 100)."""

    mask: np.ndarray
    confidence: np.ndarray


def tile_origins(length: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles of side ``tile`` covering ``length`` with at least ``overlap``."""
    if length <= tile:
        return [0]
    stride = tile - overlap
    count = math.ceil((length - tile) / stride) + 1
    return [min(i * stride, length - tile) for i in range(count)]


def _round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


def _tile_batches(
    image: torch.Tensor, tile_h: int, tile_w: int, overlap: int, batch_size: int
) -> Iterator[tuple[list[tuple[int, int]], torch.Tensor]]:
    """Batches of (origins, tiles [B, 3, th, tw]) over a padded image [3, Hp, Wp]."""
    rows = tile_origins(image.shape[1], tile_h, overlap)
    cols = tile_origins(image.shape[2], tile_w, overlap)
    origins = [(r, c) for r in rows for c in cols]
    for start in range(0, len(origins), batch_size):
        chunk = origins[start : start + batch_size]
        tiles = torch.stack([image[:, r : r + tile_h, c : c + tile_w] for r, c in chunk])
        yield chunk, tiles


@torch.no_grad()
def predict_logits(
    model: torch.nn.Module, image: np.ndarray, settings: InferenceSettings
) -> torch.Tensor:
    """Averaged logits float32 [C, H, W] at the full size of ``image`` (uint8 [H, W, 3])."""
    device = torch.device(settings.device)
    height, width = image.shape[:2]
    small = settings.normalisation(rescale_image(image, settings.scale))  # [3, h, w]
    h, w = small.shape[1:]
    tile_h = min(settings.tile_size, _round_up(h, INPUT_MULTIPLE))
    tile_w = min(settings.tile_size, _round_up(w, INPUT_MULTIPLE))
    pad_h, pad_w = max(tile_h - h, 0), max(tile_w - w, 0)
    padded = F.pad(small[None], (0, pad_w, 0, pad_h), mode="replicate")[0]  # [3, Hp, Wp]
    logit_sum: torch.Tensor | None = None
    counts = torch.zeros(padded.shape[1:], device=device)
    was_training = model.training
    model.eval()
    for origins, tiles in _tile_batches(
        padded, tile_h, tile_w, settings.tile_overlap, settings.batch_size
    ):
        with autocast(device, settings.precision):
            logits = model(tiles.to(device)).float()  # [B, C, th, tw]
        if logit_sum is None:
            logit_sum = torch.zeros((logits.shape[1], *padded.shape[1:]), device=device)
        for (r, c), tile_logits in zip(origins, logits, strict=True):
            logit_sum[:, r : r + tile_h, c : c + tile_w] += tile_logits
            counts[r : r + tile_h, c : c + tile_w] += 1
    model.train(was_training)
    assert logit_sum is not None
    averaged = (logit_sum / counts)[:, :h, :w]  # [C, h, w]
    if (h, w) != (height, width):
        averaged = F.interpolate(
            averaged[None], size=(height, width), mode="bilinear", align_corners=False
        )[0]
    return averaged


def predict_image(
    model: torch.nn.Module, image: np.ndarray, settings: InferenceSettings
) -> Prediction:
    """Class mask and confidence of one uint8 [H, W, 3] image."""
    probabilities = torch.softmax(predict_logits(model, image, settings), dim=0)  # [C, H, W]
    confidence, classes = probabilities.max(dim=0)
    return Prediction(
        mask=classes.to(torch.uint8).cpu().numpy(),
        confidence=torch.round(confidence * 100).to(torch.uint8).cpu().numpy(),
    )


def predict_images(
    model: torch.nn.Module, images: Iterable[np.ndarray], settings: InferenceSettings
) -> Iterator[Prediction]:
    """Predictions for a stream of images, lazily (one image's logits in memory at a time)."""
    for image in images:
        yield predict_image(model, image, settings)


@dataclass(frozen=True)
class SurveyPredictionReport:
    """What :func:`predict_survey` did; unreadable images are rejections, the rest carry on."""

    survey: str
    written: int
    skipped: int
    rejections: list
    seconds: float


def predict_survey(
    root: str,
    survey: str,
    model_path: str,
    *,
    device: str = "auto",
    overwrite: bool = False,
    batch_size: int = 4,
) -> SurveyPredictionReport:
    """Run a trained model over every ingested image of ``survey`` and write the masks into the
    store beside the propagated ones (kind ``predicted``). The agreement array of a predicted
    mask holds the model's confidence (top softmax probability, percent). Images already
    predicted are skipped unless ``overwrite``, so a retried task finishes the rest."""
    import time
    from pathlib import Path

    from plas.images import ImageError, read_image
    from plas.quarantine import Rejection
    from plas.segment.model import load_segmenter, resolve_device
    from plas.store.masks import MaskStore, labelset_attrs
    from plas.store.outputs import file_sha256
    from plas.store.parquet import read_images, read_labelset

    started = time.perf_counter()
    resolved = str(resolve_device(device))
    model, meta = load_segmenter(model_path, resolved)
    labelset = read_labelset(root, survey)
    if tuple(labelset.names) != tuple(meta["class_names"]):
        raise ValueError(
            f"{model_path}: the model's classes {meta['class_names']} differ from survey "
            f"{survey}'s label set {list(labelset.names)}"
        )
    settings = InferenceSettings.from_checkpoint(meta, resolved, batch_size)
    attrs = {
        "method": "deeplabv3plus",
        "parameters": {
            "model": Path(model_path).name,
            "model_sha256": file_sha256(Path(model_path)),
            "encoder": meta["config"]["encoder"],
            "normalisation": meta["normalisation"],
            "trained_epochs": meta["epoch"],
            "scale": settings.scale,
            "tile_size": settings.tile_size,
            "tile_overlap": settings.tile_overlap,
        },
        "agreement_meaning": "confidence: top softmax probability in percent",
        "labelset": labelset_attrs(labelset),
    }
    store = MaskStore(root)
    written = skipped = 0
    rejections = []
    for row in read_images(root, survey).itertuples():
        if not overwrite and store.has(survey, row.image_id, kind="predicted"):
            skipped += 1
            continue
        try:
            image = read_image(row.uri, name=row.name)
        except ImageError as error:
            rejections.append(Rejection(row.uri, row.name, None, error.reason))
            continue
        prediction = predict_image(model, image, settings)
        store.write(
            survey, row.image_id, prediction.mask, prediction.confidence, attrs, kind="predicted"
        )
        written += 1
    return SurveyPredictionReport(
        survey, written, skipped, rejections, time.perf_counter() - started
    )
