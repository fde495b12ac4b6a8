"""Pixel features: per-channel standardisation, CIELAB, XYLab and the SSN encoder.

Every function takes a batch of equal-size images so that the encoder runs once per batch, and the
result is shared by all ensemble members. Features come back pixel-major (``[B, H * W, C]``, the
encoder's channels_last layout), which is what the losses and the assignment index into.
"""

from __future__ import annotations

import copy
import itertools
import weakref
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from plas.config import EngineConfig
from plas.engine.grid import Grid, grid_for
from plas.labels.points import Points
from plas.store.outputs import local_file

XYLAB_CHANNELS = 5
HIDDEN_CHANNELS = 64
CPU_BAND_ROWS = 32  # rows of the encoder's last stage per band on a CPU (a GPU runs it whole)

# sRGB (D65) -> XYZ, and the D65 2-degree white point: the constants skimage.color.rgb2lab uses.
_XYZ_FROM_RGB = (
    (0.412453, 0.357580, 0.180423),
    (0.212671, 0.715160, 0.072169),
    (0.019334, 0.119193, 0.950227),
)
_D65_WHITE = (0.95047, 1.0, 1.08883)


def standardise(images: torch.Tensor) -> torch.Tensor:
    """Each RGB channel of each image minus its mean, over its own std: float [B, 3, H, W].

    The authors divide all three channels by the red channel's std; here every channel uses its
    own. A constant channel (std 0) is only centred.
    """
    values = images.float()  # [B, 3, H, W], 0..255
    mean = values.mean(dim=(2, 3), keepdim=True)
    std = values.std(dim=(2, 3), keepdim=True, correction=0)
    return (values - mean) / torch.where(std > 0, std, torch.ones_like(std))


def rgb_to_lab(rgb: torch.Tensor) -> torch.Tensor:
    """CIELAB of float RGB [B, 3, H, W], matching ``skimage.color.rgb2lab`` (also outside [0, 1],
    which the faithful mode feeds it: the standardised image)."""
    linear = torch.where(rgb > 0.04045, ((rgb + 0.055) / 1.055).clamp_min(0) ** 2.4, rgb / 12.92)
    matrix = torch.tensor(_XYZ_FROM_RGB, dtype=rgb.dtype, device=rgb.device)
    white = torch.tensor(_D65_WHITE, dtype=rgb.dtype, device=rgb.device)
    xyz = torch.einsum("ij,bjhw->bihw", matrix, linear) / white[None, :, None, None]
    f = torch.where(xyz > 0.008856, xyz.clamp_min(0.008856) ** (1 / 3), 7.787 * xyz + 16 / 116)
    fx, fy, fz = f.unbind(dim=1)
    return torch.stack((116 * fy - 16, 500 * (fx - fy), 200 * (fy - fz)), dim=1)


def pixel_xy(grid: Grid, device: torch.device | str) -> torch.Tensor:
    """X, Y of every pixel in superpixel-cell units, float [H * W, 2] (row-major pixels)."""
    ys = torch.arange(grid.height, device=device, dtype=torch.float32) * grid.y_scale
    xs = torch.arange(grid.width, device=device, dtype=torch.float32) * grid.x_scale
    return torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(-1, 2)


def image_lab(images: torch.Tensor, lab_input: str) -> torch.Tensor:
    """Lab of uint8 [B, H, W, 3] images: of the standardised image (the authors' code) or of the
    plain [0, 1] image. Float [B, 3, H, W]."""
    rgb = images.permute(0, 3, 1, 2)
    rgb = standardise(rgb) if lab_input == "standardised" else rgb.float() / 255.0
    return rgb_to_lab(rgb)


class SSNEncoder(nn.Module):
    """The SSN feature extractor used by PLAS: six conv+BN+ReLU layers (two after max-pools), a
    skip concatenation at full resolution and a final conv+ReLU to ``out_channels``.

    Sub-module names follow the authors' checkpoint, so their weights load unchanged.
    """

    def __init__(self, out_channels: int) -> None:
        super().__init__()
        self.conv1_bn_relu_layer = _conv_bn_relu(XYLAB_CHANNELS)
        self.conv2_bn_relu_layer = _conv_bn_relu(HIDDEN_CHANNELS)
        self.pool_conv3_bn_relu_layer = _conv_bn_relu(HIDDEN_CHANNELS, pool=True)
        self.conv4_bn_relu_layer = _conv_bn_relu(HIDDEN_CHANNELS)
        self.pool_conv5_bn_relu_layer = _conv_bn_relu(HIDDEN_CHANNELS, pool=True)
        self.conv6_bn_relu_layer = _conv_bn_relu(HIDDEN_CHANNELS)
        self.conv7_relu_layer = nn.Sequential()
        self.conv7_relu_layer.add_module(
            "conv",
            nn.Conv2d(3 * HIDDEN_CHANNELS + XYLAB_CHANNELS, out_channels, 3, padding=1),
        )
        self.conv7_relu_layer.add_module("relu", nn.ReLU(inplace=True))

    def forward(self, xylab: torch.Tensor) -> torch.Tensor:
        height, width = xylab.shape[-2:]
        conv2 = self.conv2_bn_relu_layer(self.conv1_bn_relu_layer(xylab))
        conv4 = self.conv4_bn_relu_layer(self.pool_conv3_bn_relu_layer(conv2))
        conv6 = self.conv6_bn_relu_layer(self.pool_conv5_bn_relu_layer(conv4))
        # Upsample by the pooling factor and crop by slicing (odd sizes pool to ceil(H / 2)).
        up4 = F.interpolate(conv4, scale_factor=2, mode="bilinear")[..., :height, :width]
        up6 = F.interpolate(conv6, scale_factor=4, mode="bilinear")[..., :height, :width]
        return self.conv7_relu_layer(torch.cat((xylab, conv2, up4, up6), dim=1))


def _conv_bn_relu(in_channels: int, pool: bool = False) -> nn.Sequential:
    layer = nn.Sequential()
    if pool:
        layer.add_module("maxpool", nn.MaxPool2d(kernel_size=3, stride=2, padding=1))
    layer.add_module("conv", nn.Conv2d(in_channels, HIDDEN_CHANNELS, 3, padding=1))
    layer.add_module("batchnorm", nn.BatchNorm2d(HIDDEN_CHANNELS))
    layer.add_module("relu", nn.ReLU(inplace=True))
    return layer


def build_encoder(config: EngineConfig, device: torch.device | str = "cpu") -> nn.Module:
    """The SSN encoder in eval mode: seeded random initialisation (``config.seed``; the global
    RNG is left untouched) or the state dict ``config.weights`` (a local path or a URL)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        encoder = SSNEncoder(config.feature_channels - XYLAB_CHANNELS)
    if config.weights is not None:
        encoder.load_state_dict(load_encoder_state(config.weights, encoder))
    return encoder.to(device).eval()


def load_encoder_state(path: str | Path, encoder: nn.Module) -> dict[str, torch.Tensor]:
    """Read a state dict saved plainly, with ``CNN.``-prefixed keys, or inside the authors'
    ``{'net': {...}}`` wrapper, from a local path or a URL (cached locally by
    :func:`plas.store.outputs.local_file`); keys that do not match the encoder raise a
    ValueError."""
    state = torch.load(local_file(path), map_location="cpu", weights_only=True)
    if isinstance(state, dict) and isinstance(state.get("net"), dict):
        state = state["net"]
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(state).__name__}")
    expected = set(encoder.state_dict())
    if any(key.startswith("CNN.") for key in state):
        # A whole SSN checkpoint: the encoder is its ``CNN.`` part, the rest is not ours.
        state = {k.removeprefix("CNN."): v for k, v in state.items() if k.startswith("CNN.")}
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise ValueError(
            f"{path}: encoder weights do not match the SSN encoder; "
            f"missing keys {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected keys {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}"
        )
    for key, value in encoder.state_dict().items():
        if state[key].shape != value.shape:
            raise ValueError(
                f"{path}: weight {key} has shape {tuple(state[key].shape)}, the encoder "
                f"expects {tuple(value.shape)} (feature_channels?)"
            )
    return state


class InferenceEncoder:
    """An encoder ready to run: ``module`` takes ``dtype`` input; ``autocast`` says whether to
    wrap it in bf16 autocast (only for modules we cannot cast ourselves). An SSN encoder runs
    its full-resolution last stage in bands of ``band_rows`` rows (:func:`banded_ssn_forward`);
    None runs it whole."""

    def __init__(
        self, module: nn.Module, dtype: torch.dtype, autocast: bool, band_rows: int | None = None
    ) -> None:
        self.module, self.dtype, self.autocast = module, dtype, autocast
        self.band_rows = band_rows

    def __call__(self, xylab: torch.Tensor) -> torch.Tensor:
        with (
            torch.inference_mode(),
            torch.autocast(xylab.device.type, dtype=torch.bfloat16, enabled=self.autocast),
        ):
            if self.band_rows is None:
                return self.module(xylab.to(self.dtype))
            return banded_ssn_forward(self.module, xylab.to(self.dtype), self.band_rows)


def banded_ssn_forward(encoder: SSNEncoder, xylab: torch.Tensor, band_rows: int) -> torch.Tensor:
    """``encoder(xylab)`` as float32, with the last stage (both upsamplings, the 197-channel
    concatenation and conv7) computed ``band_rows`` rows at a time into one float32
    channels_last output: a bf16 band is converted as it is copied in, where converting the
    whole output afterwards cost another full-size copy (about 50 ms per 690x460 image).

    That stage allocated about 530 MB per 690x460 image, which the allocator maps fresh and the
    kernel faults in page by page (about 130,000 faults and a fifth of the engine's time in
    system calls on 2 cores); bands of a few MB are reused from the heap and stay in cache.
    Each band reads its inputs with a one-row halo; an upsampled band comes from a slice of the
    low-resolution map with ``F.interpolate``'s own scale factor, so every value it keeps is the
    whole image's (the slice's clamped edge rows fall in the halo and are dropped).
    """
    batch, _, height, width = xylab.shape
    conv2 = encoder.conv2_bn_relu_layer(encoder.conv1_bn_relu_layer(xylab))
    conv4 = encoder.conv4_bn_relu_layer(encoder.pool_conv3_bn_relu_layer(conv2))
    conv6 = encoder.conv6_bn_relu_layer(encoder.pool_conv5_bn_relu_layer(conv4))
    last = encoder.conv7_relu_layer
    out = torch.empty(
        batch, last.conv.out_channels, height, width, device=xylab.device,
        memory_format=torch.channels_last,
    )  # fmt: skip
    for top in range(0, height, band_rows):
        bottom = min(top + band_rows, height)
        low, high = max(top - 1, 0), min(bottom + 1, height)  # the conv's one-row halo
        stacked = torch.cat(
            (
                xylab[:, :, low:high],
                conv2[:, :, low:high],
                _upsampled_rows(conv4, 2, low, high, width),
                _upsampled_rows(conv6, 4, low, high, width),
            ),
            dim=1,
        )
        band = last(stacked)  # rows low..high-1; those outside top..bottom-1 saw false edges
        out[:, :, top:bottom] = band[:, :, top - low : bottom - low]
    return out


def _upsampled_rows(
    low_res: torch.Tensor, factor: int, top: int, bottom: int, width: int
) -> torch.Tensor:
    """Rows ``top..bottom-1`` (and the first ``width`` columns) of ``F.interpolate(low_res,
    scale_factor=factor, mode="bilinear")``, from the source rows they need plus one each side."""
    first = max(top // factor - 1, 0)
    last = min((bottom - 1) // factor + 2, low_res.shape[2])
    up = F.interpolate(low_res[:, :, first:last], scale_factor=factor, mode="bilinear")
    offset = first * factor
    return up[:, :, top - offset : bottom - offset, :width]


# encoder -> (what its fast copy was made from, the copy); see inference_encoder.
_FAST_COPIES: weakref.WeakKeyDictionary[nn.Module, tuple[tuple, InferenceEncoder]] = (
    weakref.WeakKeyDictionary()
)


def inference_encoder(encoder: nn.Module, precision: str, device: torch.device) -> InferenceEncoder:
    """A fast copy for inference: batch norm folded into the convs, channels_last, and bf16
    weights when asked for and supported (under autocast the CPU spends most of its time
    converting between dtypes). Any other module runs as given, under autocast for bf16.

    The copy is kept while the encoder's weights stay the same tensors, unmodified: making it
    took about 45 ms, which a worker paid for every image and ``auto`` for every propagation."""
    made_from = (
        precision,
        str(device),
        tuple(
            (id(t), t.data_ptr(), t._version)
            for t in itertools.chain(encoder.parameters(), encoder.buffers())
        ),
    )
    cached = _FAST_COPIES.get(encoder)
    if cached is not None and cached[0] == made_from:
        return cached[1]
    fast = _fast_copy(encoder, precision, device)
    _FAST_COPIES[encoder] = (made_from, fast)
    return fast


def _fast_copy(encoder: nn.Module, precision: str, device: torch.device) -> InferenceEncoder:
    bf16 = precision == "bf16" and _bf16_supported(device)
    if not isinstance(encoder, SSNEncoder):
        return InferenceEncoder(encoder, torch.float32, autocast=bf16)
    dtype = torch.bfloat16 if bf16 else torch.float32
    fast = copy.deepcopy(encoder).eval()
    for layer in fast.children():
        if hasattr(layer, "batchnorm"):
            layer.conv = fuse_conv_bn_eval(layer.conv, layer.batchnorm)
            layer.batchnorm = nn.Identity()
    fast = fast.to(device=device, dtype=dtype, memory_format=torch.channels_last)
    band_rows = None if device.type == "cuda" else CPU_BAND_ROWS
    return InferenceEncoder(fast, dtype, autocast=False, band_rows=band_rows)


def _bf16_supported(device: torch.device) -> bool:
    """bf16 only where the hardware computes in it: CUDA, or a CPU with AVX512-BF16 or AMX.
    oneDNN also accepts bf16 on plain AVX-512 by emulation, which made the encoder 2x slower
    than fp32 on a Skylake Xeon (measured), so there fp32 is the fast path."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return (
        device.type == "cpu"
        and torch.backends.mkldnn.is_available()
        and (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    )


def encode(
    images: torch.Tensor, grid: Grid, encoder: InferenceEncoder, config: EngineConfig
) -> torch.Tensor:
    """Feature vectors T of uint8 [B, H, W, 3] images, float32 [B, H * W, C_T], each image
    divided by its own mean per-pixel L2 norm (so the sigmas keep their meaning per image)."""
    batch = images.shape[0]
    lab = image_lab(images, config.lab_input)  # [B, 3, H, W]
    if config.feature_mode == "lab":
        features = lab.permute(0, 2, 3, 1)  # [B, H, W, 3]
    else:
        xy = pixel_xy(grid, images.device).T.reshape(1, 2, grid.height, grid.width)
        xylab = torch.cat((xy.expand(batch, -1, -1, -1), lab), dim=1)  # [B, 5, H, W]
        xylab = xylab.contiguous(memory_format=torch.channels_last)
        features = encoder(xylab).permute(0, 2, 3, 1).float()  # [B, H, W, C_T]
    features = features.reshape(batch, grid.height * grid.width, -1)
    norm = torch.linalg.vector_norm(features, dim=-1).mean(dim=1)  # [B]
    divisor = torch.where(norm > 0, norm, torch.ones_like(norm))[:, None, None]
    if features.requires_grad:  # encoder training: autograd needs the ReLU output as it was
        return features / divisor
    with torch.inference_mode():  # the engine's encoder output is an inference tensor
        return features.div_(divisor)  # in place: only this function's intermediates change


def processing_size(height: int, width: int, max_side: int | None) -> tuple[int, int]:
    """The size the engine optimises at: the image's own, or downscaled to ``max_side``."""
    if max_side is None or max(height, width) <= max_side:
        return height, width
    scale = max_side / max(height, width)
    return max(1, round(height * scale)), max(1, round(width * scale))


def resize_to_processing(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 [B, H, W, 3] images at the processing ``size``: unchanged when it is theirs, else
    antialiased bilinear (float 0..255, which the features take like uint8)."""
    if tuple(pixels.shape[1:3]) == tuple(size):
        return pixels
    return F.interpolate(
        pixels.permute(0, 3, 1, 2).float(), size=size, mode="bilinear", antialias=True
    ).permute(0, 2, 3, 1)


def scaled_point_index(
    points: Points, size: tuple[int, int], processing: tuple[int, int]
) -> np.ndarray:
    """Flat pixel index of every point at the processing size, int64 [P]."""
    scaled = points.resized(size, processing)
    return scaled.rows.astype(np.int64) * processing[1] + scaled.cols


def pixel_features(
    image: np.ndarray, encoder: nn.Module, config: EngineConfig, device: torch.device | str
) -> torch.Tensor:
    """Normalised feature vectors T of one uint8 [H, W, 3] image, float32 [C_T, H, W] (the XY
    channels are not included: this is what feature similarity is measured on)."""
    device = torch.device(device)
    height, width = image.shape[:2]
    grid = grid_for(height, width, config.num_superpixels)
    fast = inference_encoder(encoder, config.precision, device)
    tensor = torch.from_numpy(np.stack([image])).to(device)  # a copy: images may be read-only
    features = encode(tensor, grid, fast, config)[0]  # [H * W, C_T]
    return features.T.reshape(-1, height, width)


class FullResolutionFeatures:
    """X, Y and T of every full-resolution pixel, a band of rows at a time.

    When the engine ran at full resolution this slices; after ``max_side`` it bilinearly
    upsamples T from the processing resolution (the arithmetic of ``F.interpolate`` with
    ``align_corners=False``) and places X, Y in the processing grid's units. Bands keep a
    large image from holding [N, C_T] more than once.
    """

    def __init__(self, features: torch.Tensor, grid: Grid, height: int, width: int) -> None:
        self.features = features  # [h * w, C_T] at the processing resolution
        self.grid, self.height, self.width = grid, height, width
        device = features.device
        self.y0, self.y1, self.wy = _source_coords(height, grid.height, device)
        self.x0, self.x1, self.wx = _source_coords(width, grid.width, device)
        rows, cols = torch.arange(height, device=device), torch.arange(width, device=device)
        self.nearest_rows = ((rows + 0.5) * grid.height / height).long().clamp_max(grid.height - 1)
        self.nearest_cols = ((cols + 0.5) * grid.width / width).long().clamp_max(grid.width - 1)
        # Unclamped source coordinates give every pixel its exact position in the grid units.
        self.y = (((rows + 0.5) * grid.height / height - 0.5) * grid.y_scale).float()
        self.x = (((cols + 0.5) * grid.width / width - 0.5) * grid.x_scale).float()

    @property
    def same_size(self) -> bool:
        return (self.grid.height, self.grid.width) == (self.height, self.width)

    def bands(self, rows: int):
        """Yield ``(first_pixel, xy [n, 2], features [n, C_T])`` over bands of ``rows`` rows."""
        for top in range(0, self.height, rows):
            bottom = min(top + rows, self.height)
            y = self.y[top:bottom, None].expand(-1, self.width)
            x = self.x[None, :].expand(bottom - top, -1)
            xy = torch.stack((x, y), dim=-1).reshape(-1, 2)
            yield top * self.width, xy, self._band_features(top, bottom)

    def _band_features(self, top: int, bottom: int) -> torch.Tensor:
        if self.same_size:
            return self.features[top * self.width : bottom * self.width]
        low = self.features.view(self.grid.height, self.grid.width, -1)  # [h, w, C_T]
        wy = self.wy[top:bottom, None, None]
        rows = low[self.y0[top:bottom]] * (1 - wy) + low[self.y1[top:bottom]] * wy  # [r, w, C]
        wx = self.wx[None, :, None]
        band = rows[:, self.x0] * (1 - wx) + rows[:, self.x1] * wx  # [r, W, C_T]
        return band.reshape(-1, band.shape[-1])


def _source_coords(size: int, source_size: int, device: torch.device):
    """Bilinear source index pair and weight per output index (align_corners=False)."""
    src = ((torch.arange(size, device=device) + 0.5) * source_size / size - 0.5).clamp_min(0)
    first = src.floor().long().clamp_max(source_size - 1)
    second = (first + 1).clamp_max(source_size - 1)
    return first, second, (src - first).float()
