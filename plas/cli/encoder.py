"""``plas train-encoder``: train Stage One's SSN encoder on a catalogue's dense masks or points.

The weights file it writes is what ``plas propagate --weights`` and the catalogue's
``propagation.engine.weights`` load; its model card sits beside it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

# Flags that override EncoderTrainConfig fields of the same name.
_OVERRIDES = ("iterations", "crop_size", "batch_size", "learning_rate", "scale", "seed", "device")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train-encoder``; it sets `handler` to a function of the parsed args."""
    parser = subparsers.add_parser(
        "train-encoder",
        help="train the Stage One encoder on dense masks or on points alone",
        description="Train the SSN encoder with the Superpixel Sampling Network objective on the "
        "train split of the chosen surveys and write its weights (load them with "
        "`plas propagate --weights` or propagation.engine.weights). Resumes an interrupted run; "
        "a rerun with the same data and settings does nothing.",
    )
    parser.add_argument("catalog", type=Path, help="catalog.yaml")
    parser.add_argument(
        "--survey",
        action="append",
        help="survey id (repeatable; default: the catalog's training surveys)",
    )
    parser.add_argument(
        "--labels",
        choices=("dense", "points"),
        required=True,
        help="dense: the surveys' dense masks; points: their point labels only",
    )
    parser.add_argument(
        "--out", required=True, help="weights file to write (.pt): a path or a URL (s3://...)"
    )
    parser.add_argument(
        "--iterations",
        type=int,
        help="optimiser steps (default 150: about 5 minutes on one CPU core)",
    )
    parser.add_argument("--crop-size", type=int, help="square crop side in scaled pixels")
    parser.add_argument("--batch-size", type=int, help="crops per step")
    parser.add_argument("--learning-rate", type=float)
    parser.add_argument("--scale", type=float, help="resize images by this first (default 0.5)")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--device", help="cpu, cuda or auto")
    parser.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    parser.set_defaults(handler=run_train_encoder)


def run_train_encoder(args: argparse.Namespace) -> int:
    from plas.catalog import load_catalog
    from plas.config import EncoderTrainConfig
    from plas.encoder.catalog import train_encoder

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    overrides = {
        name: getattr(args, name) for name in _OVERRIDES if getattr(args, name) is not None
    }
    try:
        config = EncoderTrainConfig(labels=args.labels, **overrides)
        catalog = load_catalog(args.catalog)
        result = train_encoder(
            catalog, args.survey, args.out, config, resume=not args.restart, progress=print
        )
    except (OSError, ValueError, KeyError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if result.resumed_from_iteration and not result.cache_hit:
        print(f"resumed after iteration {result.resumed_from_iteration}")
    print(
        f"{result.iterations_completed} iterations; loss on fixed crops "
        f"{result.monitor_loss_before:.4f} -> {result.monitor_loss_after:.4f}; "
        f"weights {result.weights}"
    )
    return 0
