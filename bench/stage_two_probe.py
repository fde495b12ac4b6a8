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
sibling tiles of the same photo in training; ``--by half`` fits on the left half of every tile
and scores the right halves (2 cells of the grid left out on each side of the cut): if neither
scores higher, the gap is not one between photos, and a bug that paired a tile with another's
mask, or shifted it, would not show up as such a gap either.

``--baselines`` scores, beside the probe and on the same cells: the training masks' largest
class everywhere, the same linear classifier on each cell's mean RGB alone, a k-nearest-neighbour
vote on the features, and the probe on its own training tiles mirrored left to right (the same
content: what it scores there, against the unmirrored tiles, is how much of its fit is
memorised layout). ``--photos N,M`` fits on the first N, M, ... of each fold's training photos
(in a seeded order) and scores the same held-out photos: the learning curve in photos.

    .venv/bin/python bench/stage_two_probe.py [--scale 0.25] [--by photo|tile|half] [--folds 4]
        [--baselines] [--photos 3,6,9]
"""

from __future__ import annotations

import os

# Sleeping OpenMP waits on a shared machine (see bench/stage_two.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from PIL import Image  # noqa: E402

from plas.config import TrainConfig  # noqa: E402
from plas.labels import IGNORE  # noqa: E402
from plas.labels.labelset import read_labelset  # noqa: E402
from plas.metrics import Scores, confusion_matrix, scores  # noqa: E402
from plas.segment.data import (  # noqa: E402
    Sample,
    folder_samples,
    group_folds,
    load_pair,
    rescale_image,
)
from plas.segment.model import INPUT_MULTIPLE, build_model, normalisation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FEATURE_STRIDE = 4
# Cells of the grid left out on each side of the cut of --by half: the stride-16 features see
# across it.
HALF_MARGIN = 2
Predictor = Callable[[torch.Tensor], np.ndarray]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "eilatmixx")
    parser.add_argument("--scale", type=float, default=0.25, help="image resize, as Stage Two's")
    parser.add_argument("--by", choices=("photo", "tile", "half"), default="photo")
    parser.add_argument("--folds", type=int, default=4)
    parser.add_argument("--fold", help="run only these folds, comma-separated (default: all)")
    parser.add_argument("--split-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=300, help="Adam steps of the classifier")
    parser.add_argument("--batch", type=int, default=16384, help="pixels per step")
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--baselines", action="store_true", help="score the baselines too")
    parser.add_argument("--neighbours", type=int, default=15, help="k of the k-NN baseline")
    parser.add_argument("--photos", help="learning curve: training photos per fit, e.g. 3,6,9")
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args()


@dataclass(frozen=True)
class Cells:
    """One tile on the stride-4 grid: features float32 [P, F], mean RGB float32 [P, 3] in
    [0, 1], classes int64 [P] (255 = ignore), and the grid's width (P = rows x cols)."""

    features: torch.Tensor
    rgb: torch.Tensor
    classes: torch.Tensor
    cols: int

    def subset(self, keep: torch.Tensor) -> Cells:
        return Cells(self.features[keep], self.rgb[keep], self.classes[keep], self.cols)


@torch.no_grad()
def tile_cells(
    encoder: torch.nn.Module, image: np.ndarray, mask: np.ndarray, config: TrainConfig
) -> Cells:
    """The encoder's features, the mean colour and the class of every stride-4 cell of the
    rescaled image (the mask resized to the grid by nearest neighbour)."""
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
    cropped = small[: rows * FEATURE_STRIDE, : cols * FEATURE_STRIDE].astype(np.float32) / 255
    rgb = cropped.reshape(rows, FEATURE_STRIDE, cols, FEATURE_STRIDE, 3).mean((1, 3))
    resized = Image.fromarray(mask).resize((cols, rows), Image.Resampling.NEAREST)
    classes = torch.from_numpy(np.asarray(resized, dtype=np.int64).reshape(-1))
    return Cells(features, torch.from_numpy(rgb.reshape(-1, 3)), classes, cols)


def half(cells: Cells, side: str) -> Cells:
    """The left or right half of a tile's grid, without the ``HALF_MARGIN`` cells at the cut."""
    column = torch.arange(len(cells.classes)) % cells.cols
    middle = cells.cols // 2
    keep = column < middle - HALF_MARGIN if side == "left" else column >= middle + HALF_MARGIN
    return cells.subset(keep)


def labelled(cells: Sequence[Cells], field: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(inputs [N, F], classes [N]) of every labelled cell; ``field``: features or rgb."""
    inputs = torch.cat([getattr(c, field) for c in cells])
    classes = torch.cat([c.classes for c in cells])
    keep = classes != IGNORE
    return inputs[keep], classes[keep]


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


def linear_predictor(model: torch.nn.Module) -> Predictor:
    @torch.no_grad()
    def predict(inputs: torch.Tensor) -> np.ndarray:
        return model(inputs).argmax(1).numpy()

    return predict


def nearest_neighbours(
    features: torch.Tensor, classes: torch.Tensor, num_classes: int, k: int, bank: int = 25000
) -> Predictor:
    """Majority vote of the ``k`` most cosine-similar standardised training cells, out of a
    seeded sample of ``bank`` of them (all would not fit the time of a probe)."""
    mean, std = features.mean(0), features.std(0) + 1e-5
    picked = torch.randperm(len(features), generator=torch.Generator().manual_seed(0))[:bank]
    keys = F.normalize((features[picked] - mean) / std, dim=1)
    key_classes = classes[picked]

    @torch.no_grad()
    def predict(inputs: torch.Tensor) -> np.ndarray:
        queries = F.normalize((inputs - mean) / std, dim=1)
        votes = [
            F.one_hot(key_classes[(chunk @ keys.T).topk(k, dim=1).indices], num_classes).sum(1)
            for chunk in queries.split(4096)
        ]
        return torch.cat(votes).argmax(1).numpy()

    return predict


def score(predict: Predictor, cells: Sequence[Cells], field: str, num_classes: int) -> Scores:
    matrix = sum(
        confusion_matrix(predict(getattr(c, field)), c.classes.numpy(), num_classes) for c in cells
    )
    return scores(matrix)


def describe(name: str, result: Scores) -> str:
    per_class = " ".join(f"{c}:{100 * v:.0f}" for c, v in result.per_class_iou.items())
    return (
        f"  {name}: PA {100 * result.pa:.1f} mPA {100 * result.mpa:.1f} "
        f"mIoU {100 * result.miou:.1f}; IoU by class {per_class}"
    )


def splits(
    samples: list[Sample], cells: dict[str, Cells], args: argparse.Namespace
) -> list[tuple[list[Cells], list[Cells]]]:
    """(training cells, held-out cells) per fold to run."""
    if args.by == "half":
        every = [cells[s.name] for s in samples]
        return [([half(c, "left") for c in every], [half(c, "right") for c in every])]
    folds = group_folds(samples, args.folds, seed=args.split_seed)
    chosen = range(len(folds)) if args.fold is None else [int(f) for f in args.fold.split(",")]
    return [
        ([cells[s.name] for s in folds[f][0]], [cells[s.name] for s in folds[f][1]]) for f in chosen
    ]


def baselines(
    train: list[Cells],
    validation: list[Cells],
    mirrored: list[Cells] | None,
    num_classes: int,
    args: argparse.Namespace,
) -> list[str]:
    """One line per baseline, scored on the held-out cells (and the mirrored training tiles)."""
    features, classes = labelled(train, "features")
    largest = int(torch.bincount(classes, minlength=num_classes).argmax())
    lines = [
        describe(
            f"largest class ({largest}) everywhere",
            score(lambda x: np.full(len(x), largest), validation, "rgb", num_classes),
        )
    ]
    colour = linear_predictor(fit(*labelled(train, "rgb"), num_classes, args))
    lines.append(describe("linear on mean RGB", score(colour, validation, "rgb", num_classes)))
    knn = nearest_neighbours(features, classes, num_classes, args.neighbours)
    lines.append(
        describe(
            f"{args.neighbours}-NN on features", score(knn, validation, "features", num_classes)
        )
    )
    if mirrored is not None:
        probe = linear_predictor(fit(features, classes, num_classes, args))
        lines.append(
            describe(
                "probe on its training tiles mirrored",
                score(probe, mirrored, "features", num_classes),
            )
        )
    return lines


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
    pairs = {s.name: load_pair(s) for s in samples}
    cells = {name: tile_cells(encoder, *pair, config) for name, pair in pairs.items()}
    print(f"features of {len(samples)} tiles in {time.perf_counter() - started:.0f} s")
    validation_mious = []
    for fold, (train, validation) in enumerate(splits(samples, cells, args)):
        features, classes = labelled(train, "features")
        probe = linear_predictor(fit(features, classes, len(names), args))
        fitted = score(probe, train, "features", len(names))
        held_out = score(probe, validation, "features", len(names))
        validation_mious.append(100 * held_out.miou)
        print(
            f"fold {fold}: training PA {100 * fitted.pa:.1f} mIoU {100 * fitted.miou:.1f}\n"
            + describe("probe, held out", held_out),
            flush=True,
        )
        if args.baselines:
            mirrored = None
            if args.by != "half":
                trained = {id(c) for c in train}
                mirrored = [
                    tile_cells(encoder, image[:, ::-1].copy(), mask[:, ::-1].copy(), config)
                    for name, (image, mask) in pairs.items()
                    if id(cells[name]) in trained
                ]
            for line in baselines(train, validation, mirrored, len(names), args):
                print(line, flush=True)
        if args.photos:
            print("  " + learning_curve(samples, cells, fold, validation, names, args), flush=True)
    spread = float(np.std(validation_mious, ddof=1)) if len(validation_mious) > 1 else 0.0
    print(
        f"linear probe, scale {args.scale}, by {args.by}: held-out mIoU "
        f"{np.mean(validation_mious):.2f} ± {spread:.2f} over {len(validation_mious)} fold(s)"
    )


def learning_curve(
    samples: list[Sample],
    cells: dict[str, Cells],
    fold: int,
    validation: list[Cells],
    names: Sequence[str],
    args: argparse.Namespace,
) -> str:
    """Held-out mIoU of the probe fitted on the first N training photos of ``fold``."""
    if args.by != "photo":
        raise SystemExit("--photos needs --by photo")
    train, _ = group_folds(samples, args.folds, seed=args.split_seed)[fold]
    photos = sorted({s.group for s in train})
    order = [photos[i] for i in np.random.default_rng(args.split_seed).permutation(len(photos))]
    results = []
    for count in (int(n) for n in args.photos.split(",")):
        chosen = set(order[:count])
        subset = [cells[s.name] for s in train if s.group in chosen]
        probe = linear_predictor(fit(*labelled(subset, "features"), len(names), args))
        held_out = score(probe, validation, "features", len(names))
        results.append(f"{count} photos: PA {100 * held_out.pa:.1f} mIoU {100 * held_out.miou:.1f}")
    return "learning curve, held out: " + "; ".join(results)


if __name__ == "__main__":
    main()
