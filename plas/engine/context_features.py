"""ImageNet EfficientNet-Lite0 features of an image, for the ``survey`` rule's classifier.

The engine's own feature T comes from a randomly initialised CNN over XYLab: it separates
colours and edges within an image well enough for superpixels, but a survey-level classifier on
it names a class that an image's points missed poorly. CoralNet classifies points from
ImageNet-pretrained EfficientNet features; these are the same kind of features, from the weights
Stage Two already ships (:mod:`plas.segment.pretrained`, an installed package, no network).

The image is resized to the engine's processing size rounded to a multiple of 32 (the network's
deepest stride, so its maps cover the image exactly), scaled to [-1, 1] as the weights expect
(:data:`plas.segment.encoders.MINUS_ONE_TO_ONE`), and the stride-8, 16 and 32 stages
(40 + 112 + 320 channels) are upsampled to the stride-8 map and stacked. The result is wrapped
as :class:`plas.engine.features.FullResolutionFeatures`, so the engine's own code reads it at
points (:func:`plas.engine.survey.features_at_points`) and pools it per segment
(:func:`plas.engine.propagate.segment_means`).
"""

from __future__ import annotations

import threading
from functools import cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from plas.engine.features import FullResolutionFeatures, processing_size, resize_to_processing
from plas.engine.grid import Grid
from plas.segment.encoders import encoder_spec

ENCODER = "efficientnet-lite0"
STAGES = (3, 4, 5)  # smp's outputs at strides 8, 16 and 32 (0 is the input itself)
CHANNELS = 40 + 112 + 320  # the stages' channels, stacked
MULTIPLE = 32  # the deepest stride
STRIDE = 8  # the stride of the map the stages are stacked at
_lock = threading.Lock()


@cache
def imagenet_encoder() -> nn.Module:
    """EfficientNet-Lite0's feature extractor with the installed ImageNet weights, in eval mode
    (built once per process; raises FileNotFoundError when the weights package is absent)."""
    import segmentation_models_pytorch as smp

    from plas.segment.pretrained import load_imagenet

    encoder = smp.encoders.get_encoder(
        encoder_spec(ENCODER).smp_name, in_channels=3, depth=5, weights=None
    )
    load_imagenet(encoder)
    return encoder.eval().requires_grad_(False)


def context_features(
    image: np.ndarray, max_side: int | None, device: str | torch.device = "cpu"
) -> FullResolutionFeatures:
    """ImageNet features of one uint8 [H, W, 3] image at stride 8 of its processing size
    (``max_side`` as the engine's): [h * w, CHANNELS] behind a grid of the map's size, read at the
    image's own H x W."""
    device = torch.device(device)
    height, width = image.shape[:2]
    proc_height, proc_width = processing_size(height, width, max_side)
    size = (_multiple(proc_height), _multiple(proc_width))
    pixels = resize_to_processing(torch.from_numpy(np.stack([image])).to(device), size)
    normalisation = encoder_spec(ENCODER).normalisation
    mean = torch.tensor(normalisation.mean, device=device)[:, None, None]
    std = torch.tensor(normalisation.std, device=device)[:, None, None]
    tensor = (pixels[0].permute(2, 0, 1).float() / 255.0 - mean) / std
    with _lock:  # one module, shared by every thread: moving it is not thread-safe
        encoder = imagenet_encoder().to(device)
    with torch.inference_mode():
        outputs = encoder(tensor[None])
        map_size = (size[0] // STRIDE, size[1] // STRIDE)
        stacked = torch.cat(
            [
                F.interpolate(outputs[s], size=map_size, mode="bilinear", align_corners=False)
                for s in STAGES
            ],
            dim=1,
        )[0]  # [C, h, w]
    features = stacked.permute(1, 2, 0).reshape(map_size[0] * map_size[1], -1).contiguous()
    grid = Grid(map_size[0], map_size[1], rows=1, cols=1)  # only its size is read
    return FullResolutionFeatures(features, grid, height, width)


def _multiple(side: int) -> int:
    return max(MULTIPLE, MULTIPLE * round(side / MULTIPLE))
