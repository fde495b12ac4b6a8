"""`plas run CATALOG`: the whole pipeline (reprocess_archive) from the command line.

Without a Prefect server configured (PREFECT_API_URL unset) the flow runs embedded, and Dask
starts a local cluster; with one, the run shows up in its UI. Loaded through the
``plas.commands`` entry point so that the plas library itself never imports Prefect.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the plas CLI loads this module for every command: no Prefect import here
    from plas_flows.evaluate import ScoreSummary
    from plas_flows.reprocess import ReprocessSummary


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run the whole pipeline (ingest, propagate, train, evaluate) for a catalog",
        description="Ingest, propagate, store, train and evaluate the surveys of CATALOG.",
    )
    parser.add_argument("catalog", type=Path, help="catalog.yaml")
    parser.add_argument(
        "--survey",
        action="append",
        dest="surveys",
        metavar="ID",
        help="only this survey (repeatable); default every survey",
    )
    parser.add_argument("--no-train", action="store_true", help="stop after propagation")
    parser.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="images per Dask task (default: the catalog's compute.batch_size)",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from plas_flows.params import ReprocessParams
    from plas_flows.reprocess import reprocess_archive

    params = ReprocessParams(
        catalog=str(args.catalog.resolve()),
        surveys=args.surveys,
        train=not args.no_train,
        batch_size=args.batch_size,
    )
    result = reprocess_archive(params)
    print("\n".join(summary_lines(result)))
    return 0


def _scores(result: ScoreSummary) -> str:
    return (
        f"PA {100 * result.pa:.1f}  mPA {100 * result.mpa:.1f}  "
        f"mIoU {100 * result.miou:.1f}  ({result.ground_truth}, {result.images} images)"
    )


def summary_lines(result: ReprocessSummary) -> list[str]:
    """The numbers a person wants at the end of a run: masks, cache hits, auto's choice and the
    accuracy it expects, and metrics."""
    from plas.engine.auto.record import describe

    lines = ["", "PLAS run finished", f"  outputs under {result.storage_root}"]
    for survey, s in result.propagation.items():
        lines.append(
            f"  {survey}: {s.images} images, {s.computed} masks written, "
            f"{s.already_stored} unchanged (cache), {s.quarantined} quarantined"
        )
        if s.auto:
            lines.append(f"    {describe(s.auto)}")
        score = result.propagation_scores.get(survey)
        if score:
            lines.append(f"    propagated masks vs dense ground truth: {_scores(score)}")
    evaluation = result.evaluation
    if evaluation is not None:
        lines.append(f"  segmenter {evaluation.checkpoint} ({evaluation.epochs_completed} epochs):")
        for survey, score in evaluation.evaluations.items():
            lines.append(f"    {survey} {score.split} split: {_scores(score)}")
    return lines
