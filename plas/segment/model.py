"""DeepLabv3+ (segmentation-models-pytorch) built offline, and its checkpoint files.

smp is always called with ``encoder_weights=None`` so nothing is downloaded; ImageNet or earlier
weights come only from an installed package (:mod:`plas.segment.pretrained`) or local files, all
read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import segmentation_models_pytorch as smp
import torch

from plas.config import TrainConfig
from plas.segment.encoders import IMAGENET, Normalisation, encoder_spec
from plas.store.outputs import local_file

# Inputs are padded to a multiple of this (the encoder's deepest stride), then cropped back.
INPUT_MULTIPLE = 32


def build_model(
    config: TrainConfig, num_classes: int, *, load_weights: bool = True
) -> torch.nn.Module:
    """DeepLabv3+ with a seeded random init, then (``load_weights``) the encoder's starting
    weights (``config.pretrained``) and the optional local full-model weights."""
    if num_classes < 1 or num_classes > 255:
        raise ValueError(f"num_classes must be in 1..255 (255 = ignore), got {num_classes}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = smp.DeepLabV3Plus(
            encoder_name=encoder_spec(config.encoder).smp_name,
            encoder_weights=None,
            classes=num_classes,
        )
    if load_weights:
        load_starting_weights(model, config)
    return model


def load_starting_weights(model: torch.nn.Module, config: TrainConfig) -> None:
    """The weights a fresh run starts from: a local encoder file, else (``pretrained:
    imagenet``) the installed package's; then a full-model file over everything."""
    if config.encoder_weights is not None:
        load_encoder_weights(model, config.encoder_weights)
    elif config.pretrained == "imagenet":
        from plas.segment.pretrained import load_imagenet

        load_imagenet(model.encoder)  # TrainConfig admits only efficientnet-lite0 here
    if config.model_weights is not None:
        state = model_state_from_file(config.model_weights)
        _load_strict(model, state, config.model_weights)


def pretrained_source(config: TrainConfig) -> dict[str, Any] | None:
    """Where the encoder's starting weights came from, for the checkpoint and model card."""
    if config.encoder_weights is not None:
        from plas.store.outputs import file_sha256

        path = Path(config.encoder_weights)
        return {"file": str(path), "sha256": file_sha256(path)}
    if config.pretrained == "imagenet":
        from plas.segment.pretrained import source

        return source()
    return None


def normalisation(config: TrainConfig) -> Normalisation:
    """The input normalisation of ``config``'s encoder (what its ImageNet weights expect)."""
    return encoder_spec(config.encoder).normalisation


def load_encoder_weights(model: torch.nn.Module, path: str | Path) -> None:
    """Load a torchvision-layout ResNet state dict into the encoder (its ``fc.*`` is dropped).

    An ``encoder.``-prefixed dict (taken from a full smp model) is accepted too.
    """
    state = torch.load(path, map_location="cpu", weights_only=True)
    if "encoder.conv1.weight" in state:
        state = {
            k.removeprefix("encoder."): v for k, v in state.items() if k.startswith("encoder.")
        }
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    _load_strict(model.encoder, state, path)


def model_state_from_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Model weights from a plain state dict or from a training checkpoint (its ``model``)."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    return state["model"] if "model" in state and isinstance(state["model"], dict) else state


def _load_strict(module: torch.nn.Module, state: dict[str, Any], path: str | Path) -> None:
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise ValueError(f"{path}: weights do not fit this model: {error}") from None


def atomic_save(payload: Any, path: Path) -> None:
    """Write to a temporary file in the same folder, then rename: a kill mid-write never leaves
    a truncated file under ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as file:
            torch.save(payload, file)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, 0o666 & ~_umask())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A training checkpoint written by :func:`plas.segment.train.train_segmenter`; ``path``
    may be a URL (read through the local cache of remote outputs)."""
    checkpoint = torch.load(local_file(path), map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, dict) or "model" not in checkpoint or "config" not in checkpoint:
        raise ValueError(f"{path}: not a plas segmenter checkpoint (no 'model' and 'config')")
    if checkpoint.get("format", 1) == 1:
        # Format 1 predates pretrained: its models saw ImageNet statistics and started from
        # encoder_weights when given, else from random weights.
        config = checkpoint["config"]
        pretrained = "none" if config.get("encoder_weights") is None else "imagenet"
        checkpoint["config"] = {"pretrained": pretrained, **config}
        checkpoint["normalisation"] = IMAGENET.as_dict()
    return checkpoint


def load_segmenter(
    path: str | Path, device: str | torch.device = "cpu"
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The trained model in eval mode on ``device``, and its checkpoint metadata."""
    checkpoint = read_checkpoint(path)
    config = TrainConfig.model_validate(checkpoint["config"])
    model = build_model(config, int(checkpoint["num_classes"]), load_weights=False)
    _load_strict(model, checkpoint["model"], path)
    model.to(device).eval()
    meta = {key: value for key, value in checkpoint.items() if key not in ("model", "optimizer")}
    return model, meta


def resolve_device(name: str) -> torch.device:
    """'auto' picks CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def autocast(device: torch.device, precision: str) -> torch.autocast:
    """The mixed-precision context for ``precision`` ('auto' = fp16 AMP on CUDA only)."""
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    if precision == "auto" and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.float16)
    return torch.autocast(device.type, enabled=False)


def uses_grad_scaler(device: torch.device, precision: str) -> bool:
    """fp16 gradients need loss scaling; bf16 and fp32 do not."""
    return precision == "auto" and device.type == "cuda"
