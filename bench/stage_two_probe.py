"""How much photo-to-photo signal Stage Two's frozen ImageNet encoder holds (EilatMixx).

A per-pixel linear classifier (softmax regression) on the encoder's features at strides 4, 8
and 16 (bilinearly upsampled to stride 4 and concatenated), fitted on the training photos and
scored on the held-out ones, fold by fold (``plas.segment.data.group_folds``). It needs no
decoder and no back-propagation through the encoder, so it converges in about two minutes on
one core where DeepLabv3+ gets 136 steps in five: what it scores on the validation photos is
what these features tell about unseen photos, and what it scores on the training photos is how
far they separate the classes at all. Scores are taken on the stride-4 grid (the mask resized
there by nearest neighbour), so they approximate full-resolution ones.

``--by tile`` deals tiles instead of photos into the folds, so most validation tiles have
sibling tiles of the same photo in training: if that does not score higher either, the gap is
not one between photos.

    .venv/bin/python bench/stage_two_probe.py [--scale 0.25] [--by photo|tile] [--folds 4]
"""

from __future__ import annotations

import os

# Sleeping OpenMP waits on a shared machine (see bench/stage_two.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from PIL import Image  # noqa: E402

from plas.config import TrainConfig  # noqa: E402
from plas.labels import IGNORE  # noqa: E402
from plas.labels.labelset import read_labelset  # noqa: E402
from plas.metrics import confusion_matrix, scores  # noqa: E402
from plas.segment.data import folder_samples, group_folds, load_pair, rescale_image  # noqa: E402
from plas.segment.model import INPUT_MULTIPLE, build_model, normalisation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FEATURE_STRIDE = 4


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "eilatmixx")
    parser.add_argument("--scale", type=float, default=0.25, help="image resize, as Stage Two's")
    parser.add_argument("--by", choices=("photo", "tile"), default="photo")
    parser.add_argument("--folds", type=int, default=4)
    parser.add_argument("--split-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=300, help="Adam steps of the classifier")
    parser.add_argument("--batch", type=int, default=16384, help="pixels per step")
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args()


@torch.no_grad()
def pixel_features(
    encoder: torch.nn.Module, image: np.ndarray, mask: np.ndarray, config: TrainConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(features float32 [P, F], classes int64 [P]) on the stride-4 grid of the rescaled image."""
    small = rescale_image(image, config.scale)
    height, width = small.shape[:2]
    pad_h, pad_w = -height % INPUT_MULTIPLE, -width % INPUT_MULTIPLE
    inputs = F.pad(normalisation(config)(small)[None], (0, pad_w, 0, pad_h), mode="replicate")
    maps = encoder(inputs)[2:]  # strides 4, 8, 16 and the dilated last stage at 16
    grid = maps[0].shape[2:]
    stacked = torch.cat(
        [F.interpolate(m, size=grid, mode="bilinear", align_corners=False) for m in maps], 1
    )[0]
    rows, cols = height // FEATURE_STRIDE, width // FEATURE_STRIDE
    features = stacked[:, :rows, :cols].reshape(stacked.shape[0], -1).T.contiguous()
    resized = Image.fromarray(mask).resize((cols, rows), Image.Resampling.NEAREST)
    return features, torch.from_numpy(np.asarray(resized, dtype=np.int64).reshape(-1))


def fit(
    features: torch.Tensor, classes: torch.Tensor, num_classes: int, args: argparse.Namespace
) -> torch.nn.Module:
    """Softmax regression on standardised features, by minibatch Adam (seeded)."""
    mean, std = features.mean(0), features.std(0) + 1e-5
    torch.manual_seed(0)
    linear = torch.nn.Linear(features.shape[1], num_classes)
    model = torch.nn.Sequential(Standardise(mean, std), linear)
    optimiser = torch.optim.Adam(linear.parameters(), 1e-2, weight_decay=args.weight_decay)
    for _ in range(args.steps):
        picked = torch.randint(0, len(features), (args.batch,))
        loss = F.cross_entropy(model(features[picked]), classes[picked])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return model


class Standardise(torch.nn.Module):
    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.mean, self.std = mean, std

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    samples, _ = folder_samples(
        args.data / "images", args.data / "labels", group_chars=10 if args.by == "photo" else None
    )
    names = read_labelset(args.data / "legend.txt", "index_names").names
    config = TrainConfig(scale=args.scale, device="cpu")
    encoder = build_model(config, len(names)).encoder.eval()
    started = time.perf_counter()
    pixels = {s.name: pixel_features(encoder, *load_pair(s), config) for s in samples}
    print(f"features of {len(samples)} tiles in {time.perf_counter() - started:.0f} s")
    validation_mious = []
    for fold, (train, validation) in enumerate(
        group_folds(samples, args.folds, seed=args.split_seed)
    ):
        features = torch.cat([pixels[s.name][0] for s in train])
        classes = torch.cat([pixels[s.name][1] for s in train])
        labelled = classes != IGNORE
        model = fit(features[labelled], classes[labelled], len(names), args)
        result = {}
        for side, chosen in (("training", train), ("validation", validation)):
            with torch.no_grad():
                matrix = sum(
                    confusion_matrix(
                        model(pixels[s.name][0]).argmax(1).numpy(),
                        pixels[s.name][1].numpy(),
                        len(names),
                    )
                    for s in chosen
                )
            result[side] = scores(matrix)
        validation_mious.append(100 * result["validation"].miou)
        per_class = {c: round(100 * v) for c, v in result["validation"].per_class_iou.items()}
        print(
            f"fold {fold}: training mIoU {100 * result['training'].miou:.1f}, validation "
            f"PA {100 * result['validation'].pa:.1f} mIoU {validation_mious[-1]:.1f}; "
            f"validation IoU by class {per_class}",
            flush=True,
        )
    spread = float(np.std(validation_mious, ddof=1))
    print(
        f"linear probe, scale {args.scale}, {args.folds} folds by {args.by}: validation mIoU "
        f"{np.mean(validation_mious):.2f} ± {spread:.2f}"
    )


if __name__ == "__main__":
    main()
