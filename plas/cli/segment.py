"""Stage Two sub-commands: ``train``, ``predict`` and ``evaluate-model`` over a catalogue.

They read what ``plas ingest`` and propagation wrote (Parquet catalogues, the Zarr mask store);
models go to ``<storage root>/models/<labels>-<dataset hash>`` unless ``--out`` says otherwise,
so running ``plas train`` again after an interruption resumes the same run.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this area's sub-commands; each sets `handler` to a function of the parsed args."""
    train = subparsers.add_parser(
        "train",
        help="train DeepLabv3+ on the propagated masks (resumes an interrupted run)",
        description="Train on the catalogue's train split, validate on its validation split "
        "(dense masks, or held-out points), write last.pt / best.pt and their model cards.",
    )
    train.add_argument("catalog", type=Path, help="catalog.yaml")
    train.add_argument("--out", type=Path, help="model folder (default: under the storage root)")
    train.add_argument(
        "--labels",
        choices=("propagated", "ground_truth"),
        default="propagated",
        help="masks to learn from: propagated (Stage One) or imported dense ground truth",
    )
    train.add_argument("--epochs", type=int, help="override training.epochs")
    train.add_argument("--device", help="override training.device (cpu, cuda, auto)")
    train.add_argument("--restart", action="store_true", help="ignore an existing last.pt")
    train.set_defaults(handler=run_train)

    predict = subparsers.add_parser(
        "predict",
        help="predict masks for whole surveys into the mask store (kind 'predicted')",
    )
    predict.add_argument("catalog", type=Path, help="catalog.yaml")
    predict.add_argument("--model", type=Path, required=True, help="a checkpoint (best.pt)")
    predict.add_argument("--survey", action="append", help="survey id (repeatable; default all)")
    predict.add_argument("--device", default="auto")
    predict.add_argument("--overwrite", action="store_true", help="replace existing predictions")
    predict.set_defaults(handler=run_predict)

    evaluate = subparsers.add_parser(
        "evaluate-model",
        help="score a checkpoint: PA, mPA, mIoU, per-class IoU, confusion-matrix figure",
    )
    evaluate.add_argument("catalog", type=Path, help="catalog.yaml")
    evaluate.add_argument("--model", type=Path, required=True, help="a checkpoint (best.pt)")
    evaluate.add_argument(
        "--split",
        choices=("test", "validation", "train", "all"),
        help="images to score, by the catalogue's split rule (default: test, or validation "
        "when the rule holds no test images)",
    )
    evaluate.add_argument(
        "--out",
        type=Path,
        help="folder for figures and tables (default: <model folder>/evaluation-<split>)",
    )
    evaluate.add_argument("--device", default="auto")
    evaluate.set_defaults(handler=run_evaluate)


def _logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)


def run_train(args: argparse.Namespace) -> int:
    from plas.catalog import load_catalog
    from plas.segment.card import model_dir
    from plas.segment.catalog_data import training_data
    from plas.segment.train import train_segmenter

    _logging()
    catalog = load_catalog(args.catalog)
    overrides = {k: v for k, v in (("epochs", args.epochs), ("device", args.device)) if v}
    config = catalog.training.model_copy(update=overrides)
    config = type(config).model_validate(config.model_dump())
    data = training_data(catalog, labels=args.labels)
    out = args.out or model_dir(catalog.storage.root, args.labels, data.description["dataset_hash"])
    print(f"training on {len(data.train)} images, validating on {len(data.validation)} -> {out}")
    result = train_segmenter(data, config, out, resume=not args.restart)
    if result.resumed_from_epoch:
        print(f"resumed after epoch {result.resumed_from_epoch}")
    best = "n/a" if result.best_miou is None else f"{100 * result.best_miou:.2f}"
    print(
        f"{result.epochs_completed} epochs; best validation mIoU {best} at epoch "
        f"{result.best_epoch}; model {result.best_uri}"
    )
    return 0


def run_predict(args: argparse.Namespace) -> int:
    from plas.catalog import load_catalog
    from plas.segment.predict import predict_survey
    from plas.store.masks import MaskStore

    catalog = load_catalog(args.catalog)
    surveys = args.survey or [s.id for s in catalog.surveys]
    failed = 0
    for survey in surveys:
        catalog.survey(survey)
        report = predict_survey(
            catalog.storage.root,
            survey,
            str(args.model),
            device=args.device,
            overwrite=args.overwrite,
        )
        print(
            f"{survey}: {report.written} predicted, {report.skipped} already there, "
            f"{len(report.rejections)} refused, {report.seconds:.1f} s"
        )
        for rejection in report.rejections:
            print(f"  refused {rejection}")
        failed += len(report.rejections)
    MaskStore(catalog.storage.root).compact_index()
    return 1 if failed else 0


def run_evaluate(args: argparse.Namespace) -> int:
    from plas.catalog import load_catalog
    from plas.segment.catalog_data import evaluation_sets
    from plas.segment.evaluate import evaluate_segmenter

    catalog = load_catalog(args.catalog)
    sets = evaluation_sets(catalog, split=args.split)
    if not sets:
        print(
            f"no {args.split or 'test/validation'} images with ground truth to evaluate",
            file=sys.stderr,
        )
        return 1
    out = args.out or args.model.parent / f"evaluation-{sets[0].split}"
    print(f"scoring the {sets[0].split} split")
    print("| survey | ground truth | images | PA | mPA | mIoU |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for entry in sets:
        result = evaluate_segmenter(
            args.model,
            entry.samples,
            ground_truth=entry.ground_truth,
            out_dir=out / entry.survey,
            device=args.device,
        )
        pct = result.scores.as_percent()
        print(
            f"| {entry.survey} | {entry.ground_truth} | {result.images} | {pct['PA']:.2f} | "
            f"{pct['mPA']:.2f} | {pct['mIoU']:.2f} |"
        )
    print(f"figures and per-class tables under {out}")
    return 0
