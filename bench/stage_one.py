"""Stage One benchmark: PLAS variants on the EilatMixx tiles, printed as one table.

Each tile is downscaled (half resolution, 690x460, by default; masks with NEAREST), 300 points are
sampled from its mask exactly as ``plas sample-points --seed 0`` would, each method propagates
them, and PA / mPA / mIoU come from one confusion matrix pooled over all tiles. s/image is the
wall time of the engine calls divided by the number of images (cpu s/image: the process's CPU
time, all threads, which stays readable when other jobs share the machine); the encoder is built
once per method and one warm-up image runs first, neither timed (as a long-running worker would).

    python bench/stage_one.py                   # all methods, 47 tiles, 690x460
    python bench/stage_one.py --limit 2         # smoke test
    python bench/stage_one.py --full-res --methods single,ensemble
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from plas import propagate
from plas.config import EngineConfig, PropagationConfig
from plas.engine.features import build_encoder
from plas.images import list_images, read_image
from plas.labels.labelset import read_labelset
from plas.labels.masks import read_index_mask, sample_points
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores

REPO_ROOT = Path(__file__).resolve().parents[1]
HALF_RES = (690, 460)
FULL_RES = (1380, 920)


@dataclass(frozen=True)
class Tile:
    name: str
    image: np.ndarray  # uint8 [H, W, 3]
    mask: np.ndarray  # uint8 [H, W], 255 = ignore
    points: Points


@dataclass(frozen=True)
class Method:
    label: str
    config: Callable[[argparse.Namespace], PropagationConfig]


METHODS: dict[str, Method] = {
    "single": Method("PLAS single", lambda _: PropagationConfig(ensemble=False)),
    "ensemble": Method("PLAS ensemble", lambda _: PropagationConfig()),
    "fp32": Method(
        "ensemble, faithful fp32",
        lambda _: PropagationConfig(engine=EngineConfig(precision="fp32")),
    ),
    "plain-lab": Method(
        "ensemble, lab_input=plain",
        lambda _: PropagationConfig(engine=EngineConfig(lab_input="plain")),
    ),
    "max-side": Method(
        "ensemble, max-side {max_side}",
        lambda args: PropagationConfig(engine=EngineConfig(max_side=args.max_side)),
    ),
}


def shared_data_dir() -> Path:
    """``../shared/data`` beside the checkout, or $PLAS_SHARED_DATA (as the tests resolve it)."""
    return Path(os.environ.get("PLAS_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def load_tiles(eilat: Path, size: tuple[int, int], limit: int | None, n_points: int, seed: int):
    """The tiles at ``size`` (width, height) with their points, in file-name order."""
    names = list(list_images(eilat / "images"))[:limit]
    tiles = []
    for name in names:
        image = Image.fromarray(read_image(eilat / "images" / name))
        mask = Image.fromarray(read_index_mask(eilat / "labels" / name))
        if image.size != size:
            image = image.resize(size, Image.Resampling.BOX)
            mask = mask.resize(size, Image.Resampling.NEAREST)
        mask_array = np.asarray(mask)
        points = sample_points(mask_array, n_points, seed)
        tiles.append(Tile(name, np.asarray(image), mask_array, points))
    return tiles


def run_method(
    config: PropagationConfig, tiles: list[Tile], num_classes: int, device: str, batch: int
) -> tuple[float, float, np.ndarray]:
    """Wall and CPU seconds per image and the pooled confusion matrix of one method."""
    encoder = build_encoder(config.engine, device)
    propagate(tiles[0].image, tiles[0].points, config, device=device, encoder=encoder)
    pooled = np.zeros((num_classes, num_classes + 1), np.int64)
    elapsed = cpu = 0.0
    for start in range(0, len(tiles), batch):
        chunk = tiles[start : start + batch]
        _synchronise(device)
        began, began_cpu = time.perf_counter(), time.process_time()
        results = propagate(
            [tile.image for tile in chunk],
            [tile.points for tile in chunk],
            config,
            device=device,
            encoder=encoder,
            batch_size=batch,
        )
        _synchronise(device)
        elapsed += time.perf_counter() - began
        cpu += time.process_time() - began_cpu
        for tile, result in zip(chunk, results, strict=True):
            pooled += confusion_matrix(result.mask, tile.mask, num_classes)
    return elapsed / len(tiles), cpu / len(tiles), pooled


def _synchronise(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--full-res", action="store_true", help="1380x920 instead of 690x460")
    parser.add_argument("--limit", type=int, help="use only the first N tiles")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"comma-separated, from: {', '.join(METHODS)}",
    )
    parser.add_argument(
        "--max-side", type=int, help="processing side of the max-side method (default: 2/3 of "
        "the image's longest side: 460 at half resolution, 920 at full)"
    )  # fmt: skip
    parser.add_argument("--points", type=int, default=300, help="points sampled per image")
    parser.add_argument("--seed", type=int, default=0, help="point-sampling seed")
    parser.add_argument("--batch", type=int, default=4, help="images per engine call")
    parser.add_argument("--data", type=Path, help="EilatMixx folder (default: shared data)")
    parser.add_argument(
        "--threads", type=int, help="torch CPU threads (default: torch's choice, one per core)"
    )
    args = parser.parse_args(argv)
    args.size = FULL_RES if args.full_res else HALF_RES
    if args.max_side is None:
        args.max_side = max(args.size) * 2 // 3
    unknown = [m for m in args.methods.split(",") if m not in METHODS]
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    eilat = args.data or shared_data_dir() / "eilatmixx"
    if not (eilat / "images").is_dir():
        print(f"EilatMixx not found at {eilat} (set PLAS_SHARED_DATA or --data)", file=sys.stderr)
        return 2
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    labelset = read_labelset(eilat / "legend.txt", "index_names")
    tiles = load_tiles(eilat, args.size, args.limit, args.points, args.seed)
    width, height = args.size
    print(
        f"EilatMixx {width}x{height}, {args.points} points/image (seed {args.seed}), "
        f"device {args.device}, torch threads {torch.get_num_threads()}, batch {args.batch}"
    )
    print(
        f"{'method':<30} {'images':>6} {'s/image':>8} {'cpu s/image':>11} "
        f"{'PA':>6} {'mPA':>6} {'mIoU':>6}"
    )
    for key in args.methods.split(","):
        method = METHODS[key]
        seconds, cpu_seconds, pooled = run_method(
            method.config(args), tiles, len(labelset), args.device, args.batch
        )
        result = scores(pooled)
        label = method.label.format(max_side=args.max_side)
        print(
            f"{label:<30} {len(tiles):>6} {seconds:>8.3f} {cpu_seconds:>11.3f} "
            f"{100 * result.pa:>6.1f} {100 * result.mpa:>6.1f} {100 * result.miou:>6.1f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
