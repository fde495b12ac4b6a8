"""Stage Two benchmark: DeepLabv3+ trained from propagated masks vs from dense masks (EilatMixx).

Both runs get the same budget (epochs, crops, resolution, seed) and are scored on the dense masks
of the validation photos (split by source photo: the first 10 characters of a tile's name). The
propagated labels come from 300 points per training image, sampled from its dense mask and
propagated by ``plas.propagate`` with the paper's ensemble; they are cached, so a second run
trains only. The paper's ratio (UCSD Mosaics): 58.81 / 62.86 mIoU = 94 %.

Default budget, the same for both runs: resnet18 from a seeded random init, images at 1/4
scale (345x230), 2 random 192-pixel crops per tile per epoch (17 steps of batch 4), 25 epochs.
On 2 idle cores an epoch takes about 12 s (about 10 minutes for both runs); propagating the 35
training tiles (longest side 690 for the engine) is done once and cached under ``--out``
(16 s/tile measured on the shared 2-core machine). The last epoch's model is scored, so
nothing is selected on the reported photos. For more: ``--epochs 200 --scale 0.5 --crop 320``,
or ``--device cuda`` (fp16 AMP; the paper's 500 epochs at full resolution become practical).

    .venv/bin/python bench/stage_two.py [--epochs N] [--scale S] [--device cuda] ...
"""

from __future__ import annotations

import os

# On a shared machine, OpenMP threads that spin while waiting make torch many times slower
# (20x measured here with 2 threads and other jobs running); sleeping waits cost little.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from plas.cache_keys import cache_key  # noqa: E402
from plas.config import EngineConfig, PropagationConfig, TrainConfig  # noqa: E402
from plas.labels.labelset import read_labelset  # noqa: E402
from plas.labels.masks import read_index_mask, sample_points  # noqa: E402
from plas.metrics import confusion_matrix, scores  # noqa: E402
from plas.segment.data import InMemory, Sample, folder_samples, load_image, split_by_group  # noqa: E402
from plas.segment.evaluate import evaluate_segmenter  # noqa: E402
from plas.segment.train import SegmentationData, train_segmenter  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "eilatmixx")
    parser.add_argument("--out", type=Path, default=REPO / "var" / "bench" / "stage_two")
    parser.add_argument("--epochs", type=int, default=25)
    parser.add_argument("--scale", type=float, default=0.25, help="image resize before cropping")
    parser.add_argument("--crop", type=int, default=192, help="training crop side (x32)")
    parser.add_argument("--crops-per-image", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--encoder", default="resnet18")
    parser.add_argument("--points", type=int, default=300, help="points per training image")
    parser.add_argument(
        "--propagation-max-side",
        type=int,
        default=690,
        help="the engine optimises on images downscaled to this; 0 = full size",
    )
    parser.add_argument(
        "--validation-fraction",
        type=float,
        default=0.25,
        help="share of source photos held out (0.25 = 3 of 12)",
    )
    parser.add_argument("--labels", choices=("both", "propagated", "dense"), default="both")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    return parser.parse_args(argv)


def propagated_samples(
    train: list[Sample], args: argparse.Namespace
) -> tuple[list[Sample], float, dict[str, float]]:
    """Training samples whose masks are propagated from sampled points (cached as PNGs), the
    seconds per image it took (0 when all were cached), and the labels' own accuracy."""
    import plas
    from plas.engine.features import build_encoder
    from plas.images import write_png

    engine = EngineConfig(max_side=args.propagation_max_side or None, seed=args.seed)
    config = PropagationConfig(engine=engine)
    cache = args.out / cache_key("propagated", config, args.points)[:30]
    missing = [s for s in train if not (cache / s.name).is_file()]
    encoder = build_encoder(engine, args.device) if missing else None
    seconds = 0.0
    for start in range(0, len(missing), 4):
        batch = missing[start : start + 4]
        images = [load_image(s.image) for s in batch]
        points = [sample_points(read_index_mask(s.mask), args.points, args.seed) for s in batch]
        started = time.perf_counter()
        results = plas.propagate(images, points, config, device=args.device, encoder=encoder)
        seconds += time.perf_counter() - started
        for sample, result in zip(batch, results, strict=True):
            write_png(cache / sample.name, result.mask)
        print(
            f"  propagated {start + len(batch)}/{len(missing)} tiles "
            f"({seconds / (start + len(batch)):.1f} s/tile)",
            flush=True,
        )
    matrix = None
    samples = []
    for sample in train:
        mask = read_index_mask(cache / sample.name)
        part = confusion_matrix(mask, read_index_mask(sample.mask), 10)
        matrix = part if matrix is None else matrix + part
        samples.append(Sample(sample.name, sample.image, InMemory(mask), sample.group))
    quality = scores(matrix).as_percent()
    return samples, seconds / max(len(missing), 1), quality


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    samples, rejections = folder_samples(args.data / "images", args.data / "labels")
    for rejection in rejections:
        print(f"skipped: {rejection}")
    class_names = read_labelset(args.data / "legend.txt", "index_names").names
    train, validation = split_by_group(
        samples, validation_fraction=args.validation_fraction, seed=args.seed
    )
    print(
        f"{len(train)} training tiles, {len(validation)} validation tiles; validation photos: "
        f"{sorted({s.group for s in validation})}"
    )
    config = TrainConfig(
        encoder=args.encoder,
        epochs=args.epochs,
        batch_size=args.batch_size,
        crop_size=args.crop,
        crops_per_image=args.crops_per_image,
        scale=args.scale,
        num_workers=args.workers,
        device=args.device,
        seed=args.seed,
        tile_size=512,
        tile_overlap=64,
    )
    label_sources: dict[str, list[Sample]] = {}
    if args.labels in ("both", "propagated"):
        propagated, per_image, quality = propagated_samples(train, args)
        print(
            f"propagated labels vs dense on the training tiles: PA {quality['PA']:.2f} "
            f"mPA {quality['mPA']:.2f} mIoU {quality['mIoU']:.2f}"
            + (f" ({per_image:.1f} s/image to propagate)" if per_image else " (cached)")
        )
        label_sources[f"propagated ({args.points} points)"] = propagated
    if args.labels in ("both", "dense"):
        label_sources["dense"] = train

    rows = []
    for labels, train_samples in label_sources.items():
        run_dir = args.out / ("dense" if labels == "dense" else "propagated")
        print(f"training from {labels} masks -> {run_dir}", flush=True)
        data = SegmentationData(
            train_samples, validation, class_names, {"dataset": "EilatMixx", "labels": labels}
        )
        result = train_segmenter(data, config, run_dir, resume=False)
        evaluation = evaluate_segmenter(
            result.last_checkpoint, validation, out_dir=run_dir / "evaluation", device=args.device
        )
        per_epoch = float(np.mean([r.seconds for r in result.history]))
        # Validation mIoU swings by points between epochs at this budget: also show the mean of
        # the last 5 epochs (the same photos, scored every epoch during training).
        recent = float(np.mean([100 * r.miou for r in result.history[-5:]]))
        rows.append((labels, len(train_samples), per_epoch, evaluation.scores.as_percent(), recent))

    print()
    print(
        f"Stage Two on EilatMixx: {args.encoder}, {args.epochs} epochs, scale {args.scale}, "
        f"crop {args.crop}, {args.crops_per_image} crops/image, device {args.device}; "
        f"scored on the dense masks of {len(validation)} validation tiles"
    )
    print("| labels | images | s/epoch | PA | mPA | mIoU | mIoU, mean of last 5 epochs |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for labels, images, per_epoch, pct, recent in rows:
        print(
            f"| {labels} | {images} | {per_epoch:.1f} | {pct['PA']:.2f} | {pct['mPA']:.2f} "
            f"| {pct['mIoU']:.2f} | {recent:.2f} |"
        )
    if len(rows) == 2 and rows[1][3]["mIoU"] > 0 and rows[1][4] > 0:
        ratio = rows[0][3]["mIoU"] / rows[1][3]["mIoU"]
        smoothed = rows[0][4] / rows[1][4]
        print(
            f"\nmIoU ratio propagated / dense: {100 * ratio:.1f} % (last epoch), "
            f"{100 * smoothed:.1f} % (last 5 epochs); paper, UCSD Mosaics: 94 %"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
