"""Point suggestions vs random points on the EilatMixx tiles, printed as one table.

From ``--points`` random points per tile (plas.labels.masks.sample_points, seeded by the draw
and the mask, ``--draws`` draws), ``--added`` more points are placed either at
random (``--extra-draws`` draws per initial draw) or by plas.report.suggest.suggest_points; a
suggested point takes its class from the dense mask, as an annotator would, and one on an ignore
pixel is dropped. Every point set is propagated by the PLAS ensemble and scored by one confusion
matrix pooled over the tiles (plas.metrics); mIoU is given as the mean over draws with its std
and min-max.

The suggestion's ``feature_weight`` is chosen by photo-level cross-validation: the source photos
(first 10 characters of a tile's name) go round-robin into ``--folds`` folds; for each fold the
weight with the best mean mIoU on the other folds' tiles is used on its tiles, and the row
"suggested, cross-validated" pools those held-out tiles. Rows per weight show every candidate on
all tiles (in-sample, for reading only). s/image is the wall time to choose the added points
(encoder features and clustering for suggestions, sampling for random points), cpu s/image the
process time of the same, which stays readable when other jobs share the machine.

Each tile is encoded once: the encoder remembers its output for the last input, so the draws and
methods of one tile share it (the masks are identical to encoding every time).

Measured on the shared machine (2 cores, heavily shared, so the wall times are several times the
CPU time; features 2.5 and clustering 0.2 CPU s/image), ``python bench/suggest_points.py``:

    | method | images | draws | s/image | mIoU | spread: std (min-max) |
    |---|---|---|---|---|---|
    | 25 random | 47 | 5 | 0.001 | 43.5 | 1.0 (42.0-45.0) |
    | 25 random + 25 random | 47 | 10 | 0.001 | 53.4 | 1.4 (50.5-55.7) |
    | 25 random + 25 suggested, w=1.5 (in-sample) | 47 | 5 | 5.755 | 57.0 | 0.8 (55.5-58.1) |
    | 25 random + 25 suggested, w=3.0 (in-sample) | 47 | 5 | 5.760 | 56.8 | 0.8 (55.3-57.2) |
    | 25 random + 25 suggested, w=6.0 (in-sample) | 47 | 5 | 5.763 | 56.6 | 0.6 (55.7-57.4) |
    | 25 random + 25 suggested, cross-validated | 47 | 5 | 5.759 | 55.8 | 0.9 (54.5-57.0) |

    cross-validated suggested - random, paired by initial draw: +2.5 (min +0.6, max +3.7);
    chosen: fold 0: w=6.0, fold 1: w=3.0, fold 2: w=1.5, fold 3: w=1.5
    suggestions dropped (ignore pixel or no room), per tile and draw: about 2.5 of 25

    python bench/suggest_points.py                         # 47 tiles, 690x460, 5 draws
    python bench/suggest_points.py --max-side 345 --limit 8 --draws 2 --folds 2  # quick look
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from plas import propagate
from plas.catalog import SourcePhotoRule
from plas.config import PropagationConfig
from plas.engine.features import build_encoder, inference_encoder, pixel_features
from plas.images import list_images, read_image
from plas.labels import IGNORE
from plas.labels.labelset import read_labelset
from plas.labels.masks import points_at, read_index_mask, sample_points
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores
from plas.report.benchmark import downscale_pair
from plas.report.suggest import suggest_points

REPO_ROOT = Path(__file__).resolve().parents[1]
PHOTO = SourcePhotoRule(prefix=10)


class LastInputEncoder(nn.Module):
    """The engine's fast encoder, returning its last output again when given the same input."""

    def __init__(self, encoder: nn.Module, precision: str, device: torch.device) -> None:
        super().__init__()
        self.fast = inference_encoder(encoder, precision, device)
        self.last_input: torch.Tensor | None = None
        self.last_output: torch.Tensor | None = None

    def forward(self, xylab: torch.Tensor) -> torch.Tensor:
        same = self.last_input is not None and self.last_input.shape == xylab.shape
        if not (same and torch.equal(self.last_input, xylab)):
            self.last_input, self.last_output = xylab.clone(), self.fast(xylab)
        return self.last_output


class Clocks:
    """Wall and CPU seconds by name; CPU (process time) stays readable on a shared machine."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)

    @contextmanager
    def timing(self, name: str):
        wall, cpu = time.perf_counter(), time.process_time()
        yield
        self.wall[name] += time.perf_counter() - wall
        self.cpu[name] += time.process_time() - cpu


@dataclass(frozen=True)
class Tile:
    name: str
    image: np.ndarray  # uint8 [H, W, 3]
    mask: np.ndarray  # uint8 [H, W], 255 = ignore


def load_tiles(eilat: Path, max_side: int, limit: int | None) -> list[Tile]:
    names = list(list_images(eilat / "images"))[:limit]
    tiles = []
    for name in names:
        image, mask = downscale_pair(
            read_image(eilat / "images" / name), read_index_mask(eilat / "labels" / name), max_side
        )
        tiles.append(Tile(name, image, mask))
    return tiles


def evaluate(tiles: list[Tile], args: argparse.Namespace, num_classes: int):
    """Per-tile confusion matrices by (method, draw key), the time spent choosing points, and the
    suggestions lost per feature weight (on an ignore pixel, or fewer than asked for)."""
    config = PropagationConfig()
    device = torch.device(args.device)
    encoder = LastInputEncoder(
        build_encoder(config.engine, device), config.engine.precision, device
    )
    member = config.single
    shape = (len(tiles), num_classes, num_classes + 1)
    matrices: dict[tuple, np.ndarray] = defaultdict(
        lambda: np.zeros(shape, np.int64)
    )  # [tiles, C, C + 1]
    clocks = Clocks()
    dropped: dict[float, int] = defaultdict(int)

    def score(
        key: tuple, position: int, tile: Tile, initial: Points, rows: np.ndarray, cols: np.ndarray
    ):
        """Propagate the initial points plus the added pixels (labelled from the mask) and score."""
        rows, cols = np.concatenate((initial.rows, rows)), np.concatenate((initial.cols, cols))
        points = points_at(tile.mask, rows, cols)
        result = propagate(tile.image, points, config, device=device, encoder=encoder)
        matrices[key][position] += confusion_matrix(result.mask, tile.mask, num_classes)

    for position, tile in enumerate(tiles):
        with clocks.timing("features"):
            features = pixel_features(tile.image, encoder, config.engine, device).cpu()
        for draw in range(args.draws):
            with clocks.timing("random"):
                initial = sample_points(tile.mask, args.points, seed=draw)
            score(("random", draw), position, tile, initial, initial.rows[:0], initial.cols[:0])
            for extra in range(args.extra_draws):
                with clocks.timing("random+random"):
                    more = sample_points(tile.mask, args.added, seed=1000 * (extra + 1) + draw)
                score(("random+random", draw, extra), position, tile, initial, more.rows, more.cols)
            for weight in args.feature_weights:
                with clocks.timing(f"suggested w={weight}"):
                    rows, cols = suggest_points(
                        features, initial, args.added, num_superpixels=config.engine.num_superpixels,
                        sigma_xy=member.sigma_xy, sigma_feature=member.sigma_feature, feature_weight=weight,
                    )  # fmt: skip
                dropped[weight] += (
                    int((tile.mask[rows, cols] == IGNORE).sum()) + args.added - len(rows)
                )
                score(("suggested", weight, draw), position, tile, initial, rows, cols)
        print(f"  {tile.name}: done ({position + 1}/{len(tiles)})", file=sys.stderr, flush=True)
    return matrices, clocks, dropped


def miou(matrix: np.ndarray) -> float:
    return 100 * scores(matrix).miou


def mious(matrices: dict[tuple, np.ndarray], keys: list[tuple], tiles=slice(None)) -> list[float]:
    """mIoU of each key's confusion matrices, pooled over the chosen tiles."""
    return [miou(matrices[key][tiles].sum(0)) for key in keys]


def cross_validated(
    matrices, tiles: list[Tile], args: argparse.Namespace
) -> tuple[list[float], list[str]]:
    """Held-out mIoU per draw, each fold's tiles suggested with the weight its other folds chose."""
    photos = sorted({PHOTO.key(tile.name) for tile in tiles})
    fold_of_photo = {photo: i % args.folds for i, photo in enumerate(photos)}
    fold = np.array([fold_of_photo[PHOTO.key(tile.name)] for tile in tiles])
    held_out = [np.zeros_like(matrices[("random", draw)][0]) for draw in range(args.draws)]
    chosen = []
    for k in range(args.folds):
        train = fold != k
        weight = max(
            args.feature_weights,
            key=lambda w: np.mean(
                mious(matrices, [("suggested", w, d) for d in range(args.draws)], train)
            ),
        )
        chosen.append(f"fold {k}: w={weight}")
        for draw in range(args.draws):
            held_out[draw] += matrices[("suggested", weight, draw)][~train].sum(0)
    return [miou(m) for m in held_out], chosen


def row(method: str, images: int, values: list[float], seconds: tuple[float, float]) -> str:
    spread = f"{np.std(values):.1f} ({min(values):.1f}-{max(values):.1f})"
    return (
        f"| {method} | {images} | {len(values)} | {seconds[0]:.3f} | {seconds[1]:.3f} "
        f"| {np.mean(values):.1f} | {spread} |"
    )


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--max-side", type=int, default=690, help="longest side (690: 690x460, half res.)"
    )
    parser.add_argument("--limit", type=int, help="use only the first N tiles")
    parser.add_argument("--draws", type=int, default=5, help="draws of the initial random points")
    parser.add_argument(
        "--extra-draws", type=int, default=2, help="added random draws per initial draw"
    )
    parser.add_argument("--points", type=int, default=25, help="initial random points per tile")
    parser.add_argument("--added", type=int, default=25, help="points added per tile")
    parser.add_argument(
        "--feature-weights",
        type=lambda s: [float(v) for v in s.split(",")],
        default=[1.5, 3.0, 6.0],
        help="candidate feature weights, comma-separated",
    )
    parser.add_argument("--folds", type=int, default=4, help="photo-level cross-validation folds")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--data", type=Path, help="EilatMixx folder (default: ../shared/data/eilatmixx)"
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    shared = Path(os.environ.get("PLAS_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
    eilat = args.data or shared / "eilatmixx"
    if not (eilat / "images").is_dir():
        print(f"EilatMixx not found at {eilat} (set PLAS_SHARED_DATA or --data)", file=sys.stderr)
        return 2
    labelset = read_labelset(eilat / "legend.txt", "index_names")
    tiles = load_tiles(eilat, args.max_side, args.limit)
    photos = len({PHOTO.key(tile.name) for tile in tiles})
    if photos < args.folds:
        print(f"{photos} source photos cannot fill {args.folds} folds: raise --limit, lower --folds",
              file=sys.stderr)  # fmt: skip
        return 2
    matrices, clocks, dropped = evaluate(tiles, args, len(labelset))
    draws, calls = range(args.draws), len(tiles) * args.draws

    def per_image(name: str, calls: int) -> tuple[float, float]:
        return clocks.wall[name] / calls, clocks.cpu[name] / calls

    def suggesting(weight: float) -> tuple[float, float]:
        """Features of the tile plus the selection, per image."""
        return tuple(
            np.add(per_image("features", len(tiles)), per_image(f"suggested w={weight}", calls))
        )

    random_only = mious(matrices, [("random", d) for d in draws])
    random_more = mious(
        matrices, [("random+random", d, e) for d in draws for e in range(args.extra_draws)]
    )
    held_out, chosen = cross_validated(matrices, tiles, args)
    height, width = tiles[0].mask.shape
    print(
        f"EilatMixx {width}x{height}, {len(tiles)} tiles, {args.points} random points + {args.added} "
        f"added, {args.draws} draws ({args.extra_draws} of the added random points each), PLAS ensemble"
    )
    print("| method | images | draws | s/image | cpu s/image | mIoU | spread: std (min-max) |")
    print("|---|---|---|---|---|---|---|")
    print(row(f"{args.points} random", len(tiles), random_only, per_image("random", calls)))
    print(row(f"{args.points} random + {args.added} random", len(tiles), random_more,
              per_image("random+random", calls * args.extra_draws)))  # fmt: skip
    for weight in args.feature_weights:
        values = mious(matrices, [("suggested", weight, d) for d in draws])
        label = f"{args.points} random + {args.added} suggested, w={weight} (in-sample)"
        print(row(label, len(tiles), values, suggesting(weight)))
    label = f"{args.points} random + {args.added} suggested, cross-validated"
    seconds = tuple(np.mean([suggesting(w) for w in args.feature_weights], axis=0))
    print(row(label, len(tiles), held_out, seconds))
    per_draw = np.reshape(random_more, (args.draws, args.extra_draws)).mean(axis=1)
    gains = np.subtract(held_out, per_draw)
    print(f"\ncross-validated suggested - random, paired by initial draw: {np.mean(gains):+.1f} "
          f"(min {min(gains):+.1f}, max {max(gains):+.1f}); chosen: {', '.join(chosen)}")  # fmt: skip
    print(
        "suggestions dropped (ignore pixel or no room), per tile and draw: "
        + ", ".join(f"w={w}: {dropped[w] / calls:.2f}" for w in args.feature_weights)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
