"""Stage Two benchmark: DeepLabv3+ trained on dense, PLAS and nearest-point masks (EilatMixx).

Rows, each trained under the same budget (epochs, crops, resolution) and scored on the dense
masks of the validation photos (split by source photo: the first 10 characters of a tile name):

    a   dense masks                       ImageNet-pretrained encoder
    b   PLAS masks from 300 points        ImageNet-pretrained encoder
    c   PLAS masks from 100 points        ImageNet-pretrained encoder
    d   PLAS masks from 25 points         ImageNet-pretrained encoder
    e   nearest-point masks, 300 points   ImageNet-pretrained encoder
    a0  dense masks                       random init
    b0  PLAS masks from 300 points        random init

Points are sampled from each training tile's dense mask (seed ``--points-seed``) and propagated
by ``plas.propagate`` with the paper's ensemble, optimised at 345 pixels wide: the resolution
Stage Two trains at (``--scale 0.25``), about 9 s a tile on 2 shared cores (690: 16 s). The
masks are cached under ``--out`` keyed by the Stage One code and settings only, so a rerun after
a Stage Two change trains only. Every row
is trained with each of ``--seeds`` (a training seed: init of the decoder, crops, order) in a
child process of its own, which reports its peak resident memory and its CPU seconds per epoch
(on a shared or paused machine the wall seconds per epoch say little); the table gives the mean
over seeds and, in brackets, the lowest and highest. The last epoch's model is scored, so nothing is
selected on the reported photos. It is also scored on the dense masks of the photos it trained
on: whether it fits them tells under-fitting from a gap between photos.

With ``--folds K`` every row is cross-validated by source photo instead: the photos are dealt
into K groups, each validated once by a model trained on the others (with 4 folds and the
default split seed, fold 0 is the split above), and one table per row gives each fold's scores
and their mean and spread; ``--fold`` runs some of the folds only (a later call with every fold
and ``--resume`` only scores the finished runs again, keeping the CPU cost and peak memory
measured when each trained, and prints the whole table).

The paper's ratio (UCSD Mosaics): 58.81 / 62.86 mIoU = 94 %; its Eilat result for PLAS masks
(23 training photos, 500 epochs, a GPU): mIoU 58.33.

    .venv/bin/python bench/stage_two.py [--epochs N] [--rows a,b,a0] [--seeds 0,1] ...
    .venv/bin/python bench/stage_two.py --rows a --seeds 0 --folds 4 [--fold 0,1] ...
"""

from __future__ import annotations

import os

# On a shared machine, OpenMP threads that spin while waiting make torch many times slower
# (20x measured here with 2 threads and other jobs running); sleeping waits cost little.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from plas.cache_keys import stable_hash  # noqa: E402
from plas.config import EngineConfig, PropagationConfig, TrainConfig  # noqa: E402
from plas.labels.labelset import read_labelset  # noqa: E402
from plas.labels.masks import read_index_mask, sample_points  # noqa: E402
from plas.metrics import confusion_matrix, scores  # noqa: E402
from plas.segment.data import (  # noqa: E402
    Sample,
    folder_samples,
    group_folds,
    load_image,
    split_by_group,
)
from plas.segment.evaluate import evaluate_segmenter  # noqa: E402
from plas.segment.train import SegmentationData, train_segmenter  # noqa: E402
from plas.version import source_digest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# Stage One's result depends on these packages (and on the settings in the key), not on
# Stage Two's code: a Stage Two edit must not recompute the masks.
STAGE_ONE_SOURCES = ("engine", "labels", "baselines")


@dataclass(frozen=True)
class Row:
    labels: str  # "dense", "plas-<points>" or "nearest-<points>"
    pretrained: str  # TrainConfig.pretrained

    def describe(self) -> str:
        if self.labels == "dense":
            what = "dense masks"
        else:
            method, points = self.labels.split("-")
            what = f"{'PLAS' if method == 'plas' else 'nearest-point'} masks, {points} points"
        return f"{what}, {'ImageNet' if self.pretrained == 'imagenet' else 'random init'}"


ROWS = {
    "a": Row("dense", "imagenet"),
    "b": Row("plas-300", "imagenet"),
    "c": Row("plas-100", "imagenet"),
    "d": Row("plas-25", "imagenet"),
    "e": Row("nearest-300", "imagenet"),
    "a0": Row("dense", "none"),
    "b0": Row("plas-300", "none"),
}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "eilatmixx")
    parser.add_argument("--out", type=Path, default=REPO / "var" / "bench" / "stage_two")
    parser.add_argument("--rows", default=",".join(ROWS), help="comma-separated rows (see above)")
    parser.add_argument("--seeds", default="0,1", help="training seeds, comma-separated")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--scale", type=float, default=0.25, help="image resize before cropping")
    parser.add_argument("--crop", type=int, default=192, help="training crop side (x32)")
    parser.add_argument("--crops-per-image", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--encoder", default="efficientnet-lite0")
    parser.add_argument("--points-seed", type=int, default=0, help="seed of the sampled points")
    parser.add_argument(
        "--propagation-max-side",
        type=int,
        default=345,
        help="the engine optimises on images downscaled to this (default: the training scale "
        "of the 1380-pixel tiles); 0 = full size",
    )
    parser.add_argument(
        "--validation-fraction",
        type=float,
        default=0.25,
        help="share of source photos held out (0.25 = 3 of 12)",
    )
    parser.add_argument("--split-seed", type=int, default=0)
    parser.add_argument(
        "--folds",
        type=int,
        help="cross-validate by source photo over this many folds (4 = 3 photos each) instead "
        "of the one split by --validation-fraction",
    )
    parser.add_argument(
        "--fold",
        help="with --folds: run only these folds, 0-based and comma-separated (default: all)",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument(
        "--encoder-frozen-epochs",
        type=int,
        default=0,
        help="pretrained rows: epochs at the start in which only the decoder and head learn",
    )
    parser.add_argument(
        "--train-settings",
        type=json.loads,
        default={},
        help='other TrainConfig fields for every row, as JSON (e.g. \'{"schedule": "constant"}\')',
    )
    parser.add_argument("--resume", action="store_true", help="continue runs left unfinished")
    parser.add_argument("--child", nargs=3, metavar=("ROW", "SEED", "FOLD"), help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def splits(args: argparse.Namespace) -> tuple[list[tuple[list[Sample], list[Sample]]], tuple]:
    """The (train, validation) pairs to run (one without --folds) and the class names."""
    samples, rejections = folder_samples(args.data / "images", args.data / "labels")
    for rejection in rejections:
        print(f"skipped: {rejection}")
    names = read_labelset(args.data / "legend.txt", "index_names").names
    if args.folds is None:
        pairs = [
            split_by_group(
                samples, validation_fraction=args.validation_fraction, seed=args.split_seed
            )
        ]
    else:
        pairs = group_folds(samples, args.folds, seed=args.split_seed)
    return pairs, tuple(names)


def fold_numbers(args: argparse.Namespace) -> list[int]:
    """The folds this invocation runs; [0] stands for the one split without --folds."""
    if args.folds is None:
        if args.fold is not None:
            raise SystemExit("--fold needs --folds")
        return [0]
    chosen = (
        list(range(args.folds)) if args.fold is None else [int(f) for f in args.fold.split(",")]
    )
    if not set(chosen) <= set(range(args.folds)):
        raise SystemExit(f"--fold {args.fold}: folds are 0 to {args.folds - 1}")
    return chosen


def run_name(args: argparse.Namespace, name: str, seed: int, fold: int) -> str:
    return f"{name}-seed{seed}" + ("" if args.folds is None else f"-fold{fold}of{args.folds}")


def mask_dir(args: argparse.Namespace, labels: str) -> Path:
    method, points = labels.split("-")
    engine = EngineConfig(max_side=args.propagation_max_side or None, seed=args.points_seed)
    plas_dir = Path(__import__("plas").__file__).parent
    key = stable_hash(
        source_digest({name: plas_dir / name for name in STAGE_ONE_SOURCES}),
        PropagationConfig(engine=engine) if method == "plas" else method,
        int(points),
        args.points_seed,
    )
    return args.out / "masks" / f"{labels}-{key[:16]}"


def make_masks(train: list[Sample], args: argparse.Namespace, labels: str) -> Path:
    """Propagate (or draw the Voronoi cells of) each training tile's sampled points, once."""
    import plas
    from plas.baselines.nearest import nearest_point
    from plas.engine.features import build_encoder
    from plas.images import write_png

    method, points = labels.split("-")
    folder = mask_dir(args, labels)
    missing = [s for s in train if not (folder / s.name).is_file()]
    engine = EngineConfig(max_side=args.propagation_max_side or None, seed=args.points_seed)
    config = PropagationConfig(engine=engine)
    encoder = build_encoder(engine, args.device) if missing and method == "plas" else None
    started = time.perf_counter()
    for start in range(0, len(missing), 4):
        batch = missing[start : start + 4]
        images = [load_image(s.image) for s in batch]
        sampled = [
            sample_points(read_index_mask(s.mask), int(points), args.points_seed) for s in batch
        ]
        if method == "plas":
            results = plas.propagate(images, sampled, config, device=args.device, encoder=encoder)
        else:
            results = [nearest_point(i, p) for i, p in zip(images, sampled)]
        for sample, result in zip(batch, results):
            write_png(folder / sample.name, result.mask)
        done = start + len(batch)
        seconds = (time.perf_counter() - started) / done
        print(f"  {labels}: {done}/{len(missing)} tiles ({seconds:.1f} s/tile)", flush=True)
    return folder


def label_quality(train: list[Sample], folder: Path, num_classes: int) -> dict[str, float]:
    """PA / mPA / mIoU of the training masks against the dense ground truth."""
    matrix = sum(
        confusion_matrix(read_index_mask(folder / s.name), read_index_mask(s.mask), num_classes)
        for s in train
    )
    return scores(matrix).as_percent()


def train_config(args: argparse.Namespace, row: Row, seed: int) -> TrainConfig:
    return TrainConfig(
        encoder=args.encoder,
        pretrained=row.pretrained,
        epochs=args.epochs,
        batch_size=args.batch_size,
        crop_size=args.crop,
        crops_per_image=args.crops_per_image,
        scale=args.scale,
        num_workers=args.workers,
        device=args.device,
        seed=seed,
        tile_size=512,
        tile_overlap=64,
        encoder_frozen_epochs=args.encoder_frozen_epochs if row.pretrained == "imagenet" else 0,
        **args.train_settings,
    )


def run_child(args: argparse.Namespace, name: str, seed: int, fold: int) -> dict:
    """One training and its score, in this (child) process; writes and returns result.json."""
    row = ROWS[name]
    pairs, class_names = splits(args)
    dense_train, validation = pairs[fold]
    train = dense_train
    if row.labels != "dense":
        folder = mask_dir(args, row.labels)
        train = [Sample(s.name, s.image, str(folder / s.name), s.group) for s in train]
    run_dir = args.out / "runs" / run_name(args, name, seed, fold)
    data = SegmentationData(
        train, validation, class_names, {"dataset": "EilatMixx", "labels": row.labels}
    )
    # CPU seconds as well as wall seconds: on a shared (or paused) machine only the first says
    # what an epoch costs.
    cpu_started = time.process_time()
    result = train_segmenter(data, train_config(args, row, seed), run_dir, resume=args.resume)
    cpu_seconds = time.process_time() - cpu_started
    trained = len(result.history) - result.resumed_from_epoch
    evaluation = evaluate_segmenter(
        result.last_checkpoint, validation, out_dir=run_dir / "evaluation", device=args.device
    )
    # The same model on the dense masks of the photos it trained on: both scores low is
    # under-fitting (or a bug), training high and validation low is the photo-to-photo gap.
    fit = evaluate_segmenter(result.last_checkpoint, dense_train, device=args.device)
    # Cost of the training: a resumed run counts the epochs this call trained; a run finished
    # before is only scored again and keeps the cost measured when it trained.
    cost = {
        "cpu_seconds_per_epoch": cpu_seconds / trained if trained else None,
        "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    earlier = run_dir / "result.json"
    if not trained and earlier.exists():
        measured = json.loads(earlier.read_text())
        cost = {key: measured.get(key) for key in cost}
    summary = {
        "row": name,
        "seed": seed,
        "fold": fold,
        "validation_photos": sorted({s.group for s in validation}),
        "validation_tiles": len(validation),
        **evaluation.scores.as_percent(),
        "per_class_iou": evaluation.summary()["per_class_iou"],
        "train": fit.scores.as_percent(),
        "seconds_per_epoch": float(np.mean([r.seconds for r in result.history])),
        "curve": [100 * r.miou for r in result.history],
        **cost,
    }
    if args.device.startswith("cuda"):
        import torch

        summary["peak_gpu_mib"] = torch.cuda.max_memory_allocated() / 2**20
    (run_dir / "result.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def spread(values: list[float], digits: int = 2) -> str:
    mean = f"{np.mean(values):.{digits}f}"
    if len(values) < 2:
        return mean
    return f"{mean} ({min(values):.{digits}f}-{max(values):.{digits}f})"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.child:
        run_child(args, args.child[0], int(args.child[1]), int(args.child[2]))
        return 0
    names = args.rows.split(",")
    unknown = sorted(set(names) - set(ROWS))
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {list(ROWS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    folds = fold_numbers(args)
    pairs, class_names = splits(args)
    for fold in folds:
        train, validation = pairs[fold]
        print(
            ("" if args.folds is None else f"fold {fold}: ")
            + f"{len(train)} training tiles, {len(validation)} validation tiles; validation "
            f"photos: {sorted({s.group for s in validation})}"
        )
    # Every fold's training tiles, each once: masks are cached per tile.
    train = list({s.name: s for fold in folds for s in pairs[fold][0]}.values())
    for labels in sorted({ROWS[n].labels for n in names} - {"dense"}):
        quality = label_quality(train, make_masks(train, args, labels), len(class_names))
        print(
            f"{labels} masks vs dense on the training tiles: PA {quality['PA']:.2f} "
            f"mPA {quality['mPA']:.2f} mIoU {quality['mIoU']:.2f}",
            flush=True,
        )

    results: dict[str, list[dict]] = {}
    for name in names:
        for fold in folds:
            for seed in seeds:
                print(
                    f"row {name} ({ROWS[name].describe()}), seed {seed}"
                    + ("" if args.folds is None else f", fold {fold} of {args.folds}"),
                    flush=True,
                )
                child = [*(argv if argv is not None else sys.argv[1:])]
                child += ["--child", name, str(seed), str(fold)]
                subprocess.run([sys.executable, __file__, *child], check=True)
                result_path = args.out / "runs" / run_name(args, name, seed, fold) / "result.json"
                results.setdefault(name, []).append(json.loads(result_path.read_text()))
    print_table(args, results, sorted({len(pairs[f][1]) for f in folds}))
    if args.folds is not None:
        for name, runs in results.items():
            print_folds(args, name, runs)
    return 0


def print_table(args: argparse.Namespace, results: dict[str, list[dict]], tiles: list[int]) -> None:
    print()
    print(
        f"Stage Two on EilatMixx: {args.encoder}, {args.epochs} epochs, scale {args.scale}, "
        f"crop {args.crop}, {args.crops_per_image} crops/image, batch {args.batch_size}, "
        f"pretrained encoders frozen for {args.encoder_frozen_epochs} epochs, "
        f"device {args.device}, seeds {args.seeds}; scored on the dense masks of "
        f"{' or '.join(map(str, tiles))} validation tiles; "
        + (
            "mean over seeds (lowest-highest)"
            if args.folds is None
            else f"{args.folds}-fold cross-validation by photo, folds "
            f"{','.join(map(str, fold_numbers(args)))}: mean over folds and seeds "
            "(lowest-highest)"
        )
        + (f"; settings {json.dumps(args.train_settings)}" if args.train_settings else "")
    )
    print(
        "| row | labels, encoder init | PA | mPA | mIoU | mIoU / (a) | training photos' mIoU "
        "| s/epoch | CPU s/epoch | peak MiB |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    dense = np.mean([r["mIoU"] for r in results["a"]]) if "a" in results else None
    for name, runs in results.items():
        miou = [r["mIoU"] for r in runs]
        ratio = f"{100 * np.mean(miou) / dense:.1f} %" if dense else "-"
        print(
            f"| {name} | {ROWS[name].describe()} | {spread([r['PA'] for r in runs])} "
            f"| {spread([r['mPA'] for r in runs])} | {spread(miou)} | {ratio} "
            f"| {spread([r['train']['mIoU'] for r in runs])} "
            f"| {np.mean([r['seconds_per_epoch'] for r in runs]):.1f} "
            f"| {cpu_per_epoch(runs)} "
            f"| {max(r['peak_mib'] for r in runs):.0f} |"
        )
    print("\nvalidation mIoU by epoch, mean over seeds (the learning curve):")
    for name, runs in results.items():
        curve = np.mean([r["curve"] for r in runs], axis=0)
        print(f"  {name}: " + " ".join(f"{v:.1f}" for v in curve))
    print("paper: mIoU ratio PLAS / dense 94 % (UCSD Mosaics); Eilat PLAS masks mIoU 58.33")


def cpu_per_epoch(runs: list[dict]) -> str:
    """Mean CPU seconds per epoch over the runs that measured it (older results did not)."""
    measured = [r["cpu_seconds_per_epoch"] for r in runs if r.get("cpu_seconds_per_epoch")]
    return f"{np.mean(measured):.1f}" if measured else "-"


def print_folds(args: argparse.Namespace, name: str, runs: list[dict]) -> None:
    """One row's cross-validation: each fold's scores (mean over seeds), then the mean over
    folds with its standard deviation and range."""
    print(f"\nrow {name} ({ROWS[name].describe()}), {args.folds}-fold cross-validation by photo")
    print(
        "| fold | validation photos | tiles | PA | mPA | mIoU | training photos' mIoU | s/epoch |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    by_fold: dict[int, list[dict]] = {}
    for run in runs:
        by_fold.setdefault(run["fold"], []).append(run)
    means = {
        key: [np.mean([r[key] for r in fold_runs]) for fold_runs in by_fold.values()]
        for key in ("PA", "mPA", "mIoU", "seconds_per_epoch")
    }
    means["train"] = [
        np.mean([r["train"]["mIoU"] for r in fold_runs]) for fold_runs in by_fold.values()
    ]
    for index, (fold, fold_runs) in enumerate(by_fold.items()):
        print(
            f"| {fold} | {', '.join(fold_runs[0]['validation_photos'])} "
            f"| {fold_runs[0]['validation_tiles']} "
            + " ".join(f"| {means[key][index]:.2f}" for key in ("PA", "mPA", "mIoU", "train"))
            + f" | {means['seconds_per_epoch'][index]:.1f} |"
        )
    print(
        "| mean ± sd (range) | | "
        + " ".join(f"| {mean_sd(means[key])}" for key in ("PA", "mPA", "mIoU", "train"))
        + f" | {np.mean(means['seconds_per_epoch']):.1f} |"
    )


def mean_sd(values: list[float]) -> str:
    """Mean ± sample standard deviation (lowest-highest) over folds."""
    sd = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    return f"{np.mean(values):.2f} ± {sd:.2f} ({min(values):.2f}-{max(values):.2f})"


if __name__ == "__main__":
    sys.exit(main())
