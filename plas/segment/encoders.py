"""The encoders Stage Two offers, and the one definition of each one's input normalisation.

Pretrained weights only help when the network sees inputs scaled the way it was trained on:
EfficientNet-Lite0's TensorFlow weights expect [-1, 1] (x / 127.5 - 1), torchvision's ResNets
ImageNet's channel mean and std. Training, validation, ``plas predict`` and evaluation all take
the normalisation from here (through the checkpoint, which records it), never from a literal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Normalisation:
    """Per-channel ``(x - mean) / std`` of an RGB image in [0, 1]."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        """float [H, W, 3] in [0, 1] (or uint8) -> float32 [3, H, W] normalised."""
        if image.dtype == np.uint8:
            image = image.astype(np.float32) / 255.0
        mean = np.asarray(self.mean, dtype=np.float32)
        std = np.asarray(self.std, dtype=np.float32)
        tensor = (image - mean) / std
        return torch.from_numpy(np.ascontiguousarray(tensor.transpose(2, 0, 1), dtype=np.float32))

    def as_dict(self) -> dict[str, list[float]]:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, values: dict[str, list[float]]) -> Normalisation:
        return cls(mean=tuple(values["mean"]), std=tuple(values["std"]))


# mean = std = 0.5 on [0, 1] is exactly x / 127.5 - 1 on [0, 255].
MINUS_ONE_TO_ONE = Normalisation(mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5))
IMAGENET = Normalisation(mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225))


@dataclass(frozen=True)
class EncoderSpec:
    """``smp_name``: segmentation-models-pytorch's encoder; ``normalisation``: the inputs its
    ImageNet weights expect."""

    smp_name: str
    normalisation: Normalisation


ENCODERS: dict[str, EncoderSpec] = {
    # smp's "tu-" wrapper is timm's own tf_efficientnet_lite0 (TensorFlow "same" padding, as the
    # weights were trained); smp's older "timm-tf_efficientnet_lite0" pads symmetrically, which
    # shifts every stride-2 layer by half a pixel (scikit-image's cat: 0.62 instead of 0.79).
    "efficientnet-lite0": EncoderSpec("tu-tf_efficientnet_lite0", MINUS_ONE_TO_ONE),
    "resnet18": EncoderSpec("resnet18", IMAGENET),
    "resnet34": EncoderSpec("resnet34", IMAGENET),
    "resnet50": EncoderSpec("resnet50", IMAGENET),
    "resnet101": EncoderSpec("resnet101", IMAGENET),
}


def encoder_spec(name: str) -> EncoderSpec:
    try:
        return ENCODERS[name]
    except KeyError:
        raise ValueError(f"unknown encoder {name!r}; choose one of {sorted(ENCODERS)}") from None
