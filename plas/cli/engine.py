"""Stage One sub-commands: ``propagate``, ``sample-points``, ``evaluate`` and ``colorize``.

Each works on plain folders of images and masks, so a person can run Stage One on one survey
without a catalogue. Bad inputs are reported (file, row, reason) and the rest carries on; the exit
code is non-zero at the end when anything was refused.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from plas.images import list_images, match_images
from plas.labels import IGNORE
from plas.quarantine import Rejection
from plas.report.overlay import COLOUR_SUFFIX, OVERLAY_SUFFIX, write_colour_outputs

if TYPE_CHECKING:
    import torch

    from plas.config import PropagationConfig
    from plas.labels.labelset import LabelSet
    from plas.labels.points import Points
    from plas.metrics import Scores


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this area's sub-commands; each sets `handler` to a function of the parsed args."""
    _register_propagate(subparsers)
    _register_sample_points(subparsers)
    _register_evaluate(subparsers)
    _register_colorize(subparsers)


def _add_labelset_arguments(parser: argparse.ArgumentParser, required: bool = True) -> None:
    parser.add_argument(
        "--labelset",
        type=Path,
        required=required,
        help="label set: CoralNet labelset CSV or an 'index: name' text file",
    )
    parser.add_argument(
        "--labelset-format",
        choices=("coralnet", "index_names"),
        help="label set format (default: from the suffix, .csv = coralnet, .txt = index_names)",
    )


def _register_propagate(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "propagate",
        help="sparse point labels -> dense index masks (PLAS)",
        description="Write OUT/<image stem>.png (uint8 class index, 255 = unlabelled) for every "
        "image in --images that has points in --points.",
    )
    parser.add_argument("--images", type=Path, required=True, help="folder of survey images")
    parser.add_argument("--points", type=Path, required=True, help="CoralNet point CSV")
    _add_labelset_arguments(parser)
    parser.add_argument("--out", type=Path, required=True, help="folder for the index masks")
    parser.add_argument("--single", action="store_true", help="one classifier, not the ensemble")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument(
        "--max-side", type=int, help="optimise superpixels on an image downscaled to this side"
    )
    parser.add_argument(
        "--batch", type=int, help="images per engine pass (default: 1 on a CPU, 8 on a GPU)"
    )
    parser.add_argument(
        "--weights", help="encoder state dict, a path or a URL (default: seeded random)"
    )
    parser.add_argument("--seed", type=int, default=0, help="engine seed")
    parser.add_argument(
        "--density", choices=("auto", "fixed"), default="auto",
        help="auto: the conflict weight follows the points per image (default); fixed: never",
    )  # fmt: skip
    parser.add_argument(
        "--unlabelled-rule", choices=("similarity", "features", "graph", "survey", "auto"),
        default="similarity",
        help="how superpixels without points pick a class; 'graph' walks over touching, similar "
        "superpixels; 'survey' first fits a classifier on every point of every image given; "
        "'auto' picks a rule and conflict factor on held-out points of the images given",
    )  # fmt: skip
    parser.add_argument("--overwrite", action="store_true", help="replace existing masks")
    parser.add_argument(
        "--color-out", type=Path, help="also write colour masks and overlays to this folder"
    )
    parser.set_defaults(handler=run_propagate)


def _register_sample_points(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sample-points",
        help="sample sparse points from dense masks (CoralNet CSV)",
        description="Draw --n points per mask, uniformly over labelled pixels (not 255), with a "
        "per-mask seed derived from --seed and the mask's pixels (ingest draws the same points).",
    )
    parser.add_argument("--masks", type=Path, required=True, help="folder of index masks")
    _add_labelset_arguments(parser)
    parser.add_argument("--n", type=int, default=300, help="points per image")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="CoralNet point CSV to write")
    parser.set_defaults(handler=run_sample_points)


def _register_evaluate(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="score predicted masks against ground truth (PA, mPA, mIoU)",
        description="Pooled confusion matrix over all ground-truth masks; scores over the "
        "classes present in the ground truth, a class never predicted scores IoU 0.",
    )
    parser.add_argument("--pred", type=Path, required=True, help="folder of predicted masks")
    parser.add_argument("--gt", type=Path, required=True, help="folder of ground-truth masks")
    parser.add_argument("--ignore", type=int, default=IGNORE, help="ground-truth value to skip")
    _add_labelset_arguments(parser, required=False)
    parser.set_defaults(handler=run_evaluate)


def _register_colorize(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "colorize",
        help="colour masks and image overlays a person can look at",
        description=f"Write OUT/<stem>{COLOUR_SUFFIX} for every mask and, with --images, "
        f"OUT/<stem>{OVERLAY_SUFFIX} (image | points | mask blended over the image).",
    )
    parser.add_argument("--masks", type=Path, required=True, help="folder of index masks")
    _add_labelset_arguments(parser)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--images", type=Path, help="folder of the images, for overlays")
    parser.add_argument("--points", type=Path, help="CoralNet point CSV, drawn on the overlays")
    parser.set_defaults(handler=run_colorize)


# --- shared helpers ------------------------------------------------------------------------


def load_labelset(path: Path, format: str | None = None) -> LabelSet:
    """Read a label set, inferring the format from the suffix unless one is given."""
    from plas.labels.labelset import labelset_format, read_labelset

    try:
        format = format or labelset_format(path)
    except ValueError as error:
        raise ValueError(f"{error}: use --labelset-format coralnet|index_names") from None
    return read_labelset(path, format)  # type: ignore[arg-type]


def report(problem: Rejection | str) -> None:
    """One problem line on stderr (through tqdm so an active progress bar stays intact)."""
    from tqdm import tqdm

    tqdm.write(f"error: {problem}", file=sys.stderr)


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


# --- propagate -----------------------------------------------------------------------------


def propagation_config(args: argparse.Namespace) -> PropagationConfig:
    """The engine settings the flags ask for, on top of the paper's defaults."""
    from plas.config import EngineConfig, PropagationConfig

    engine = EngineConfig(
        max_side=args.max_side, weights=args.weights, seed=args.seed, density=args.density,
        unlabelled_rule=args.unlabelled_rule,
    )  # fmt: skip
    return PropagationConfig(engine=engine, ensemble=not args.single)


def run_propagate(args: argparse.Namespace) -> int:
    if args.batch is not None and args.batch < 1:
        return _fail("--batch must be at least 1")
    try:
        labelset = load_labelset(args.labelset, args.labelset_format)
        images = list_images(args.images)
        by_image, todo, matched, problems, skipped = _plan_propagation(args, labelset, images)
    except (OSError, ValueError, KeyError) as error:
        return _fail(str(error))
    written = 0
    if todo:
        try:
            config = propagation_config(args)
            device = _resolve_device(args.device)
        except ValueError as error:
            return _fail(str(error))
        from plas.engine.features import build_encoder

        try:
            encoder = build_encoder(config.engine, device)
        except Exception as error:  # noqa: BLE001 - torch.load raises many kinds of error
            return _fail(f"cannot build the encoder from {args.weights or 'random init'}: {error}")
        written = _propagate_in_batches(
            args, todo, matched, by_image, config, device, encoder, labelset, problems
        )
    print(
        f"{written} masks written to {args.out}, {skipped} existing skipped, "
        f"{len(problems)} problems",
        file=sys.stderr,
    )
    return 1 if problems else 0


def _plan_propagation(
    args: argparse.Namespace, labelset: LabelSet, images: dict[str, Path]
) -> tuple[dict[str, Points], list[str], dict[str, Path], list[Rejection], int]:
    """Which images to propagate with which points, and every problem found on the way.

    The point file is read twice: once for its rows, then with the sizes of the images to do,
    which refuses points that fall outside their image (each reported with its line)."""
    from plas.images import ImageError, image_size
    from plas.labels.coralnet import points_by_image, read_point_csv

    table, problems = read_point_csv(args.points, labelset)
    for rejection in problems:
        report(rejection)
    matched, missing = match_images(dict.fromkeys(table["image"]), images)
    for name in missing:
        problems.append(
            Rejection(str(args.points), name, None, f"no image of this name in {args.images}")
        )
        report(problems[-1])
    owner_of_stem: dict[str, str] = {}
    for name in list(matched):
        owner = owner_of_stem.setdefault(matched[name].stem, name)
        if owner != name:
            problems.append(
                Rejection(str(matched.pop(name)), name, None, f"same output name as {owner}")
            )
            report(problems[-1])
    args.out.mkdir(parents=True, exist_ok=True)
    pending = [
        name
        for name in matched
        if args.overwrite or not (args.out / f"{matched[name].stem}.png").exists()
    ]
    sizes: dict[str, tuple[int, int]] = {}
    for name in pending:
        try:
            sizes[name] = image_size(matched[name])
        except ImageError as error:
            problems.append(Rejection(str(matched[name]), name, None, error.reason))
            report(problems[-1])
    sized, size_rejections = read_point_csv(args.points, labelset, image_sizes=sizes)
    known = set(problems)
    for rejection in size_rejections:
        if rejection.item in sizes and rejection not in known:
            problems.append(rejection)
            report(rejection)
    by_image = points_by_image(sized)
    todo = [name for name in pending if name in by_image]
    return by_image, todo, matched, problems, len(matched) - len(pending)


def _resolve_device(name: str) -> str:
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for, but torch sees no CUDA device")
    return name


def _propagate_in_batches(
    args: argparse.Namespace,
    todo: Sequence[str],
    matched: dict[str, Path],
    by_image: dict[str, Points],
    config: PropagationConfig,
    device: str,
    encoder: torch.nn.Module,
    labelset: LabelSet,
    problems: list[Rejection],
) -> int:
    """Propagate ``todo`` in batches of ``--batch`` with a progress bar; returns masks written."""
    from tqdm import tqdm

    from plas.report.overlay import palette_for
    from plas.stage_one import ImageJob, PngFolder, fit_jobs_classifier, propagate_jobs

    jobs = [ImageJob(name, name, str(matched[name]), by_image[name]) for name in todo]
    palette = palette_for(labelset)
    sink = PngFolder(args.out, args.overwrite, colour_out=args.color_out, palette=palette)
    if config.engine.unlabelled_rule == "auto":
        from plas.engine.auto.record import describe
        from plas.stage_one import choose_jobs_settings

        choice = choose_jobs_settings(jobs, config, len(labelset), encoder=encoder, device=device)
        config = choice.chosen.apply(config)
        print(describe(choice.to_json()), file=sys.stderr)
    classifier = None
    if config.engine.unlabelled_rule == "survey":
        print(f"fitting the survey classifier on the points of {len(jobs)} images", file=sys.stderr)
        classifier = fit_jobs_classifier(
            jobs, config, len(labelset), encoder=encoder, device=device
        )
    with tqdm(total=len(jobs), unit="image", desc="propagate") as progress:

        def on_outcome(outcome) -> None:
            if outcome.status == "quarantined":
                problems.append(outcome.rejection())
                report(problems[-1])
            progress.update(1)

        outcomes = propagate_jobs(
            jobs, config, sink, encoder=encoder, device=device, batch_size=args.batch,
            on_outcome=on_outcome, survey_classifier=classifier,
        )  # fmt: skip
    return sum(o.status == "computed" for o in outcomes)


# --- sample-points -------------------------------------------------------------------------


def run_sample_points(args: argparse.Namespace) -> int:
    import pandas as pd

    from plas.labels.coralnet import write_coralnet_points
    from plas.labels.masks import read_index_mask, sample_points

    if args.n < 1:
        return _fail("--n must be at least 1")
    try:
        labelset = load_labelset(args.labelset, args.labelset_format)
        masks = list_images(args.masks)
    except (OSError, ValueError) as error:
        return _fail(str(error))
    codes = np.array(labelset.codes, dtype=object)
    problems: list[Rejection] = []
    frames: list[pd.DataFrame] = []
    for name, path in masks.items():
        try:
            mask = read_index_mask(path)
            unknown = sorted(set(np.unique(mask).tolist()) - set(range(len(labelset))) - {IGNORE})
            if unknown:
                raise ValueError(
                    f"mask values {unknown} are not classes of the {len(labelset)}-class label set"
                )
            points = sample_points(mask, args.n, args.seed)
        except (OSError, ValueError) as error:
            problems.append(Rejection(str(path), name, None, str(error)))
            report(problems[-1])
            continue
        frames.append(
            pd.DataFrame(
                {
                    "image": name,
                    "row": points.rows,
                    "column": points.cols,
                    "label_code": codes[points.classes],
                }
            )
        )
    table = (
        pd.concat(frames, ignore_index=True)
        if frames
        else pd.DataFrame(columns=["image", "row", "column", "label_code"])
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_coralnet_points(table, args.out)
    print(
        f"{len(table)} points from {len(frames)} masks written to {args.out}, "
        f"{len(problems)} problems",
        file=sys.stderr,
    )
    return 1 if problems else 0


# --- evaluate ------------------------------------------------------------------------------


def run_evaluate(args: argparse.Namespace) -> int:
    from plas.labels.masks import read_index_mask
    from plas.metrics import confusion_matrix, scores

    try:
        labelset = load_labelset(args.labelset, args.labelset_format) if args.labelset else None
        truths = list_images(args.gt)
        predictions = list_images(args.pred)
    except (OSError, ValueError) as error:
        return _fail(str(error))
    if not truths:
        return _fail(f"{args.gt}: no ground-truth masks")
    pairs, missing = match_images(truths, predictions)
    if missing:
        return _fail(
            f"{len(missing)} ground-truth masks have no prediction in {args.pred}: "
            + ", ".join(sorted(missing))
        )
    # Without a label set every value but the ignore one may be a class.
    num_classes = len(labelset) if labelset is not None else IGNORE
    pooled = np.zeros((num_classes, num_classes + 1), np.int64)
    problems: list[str] = []
    for name, gt_path in truths.items():
        try:
            gt = read_index_mask(gt_path)
            pred = read_index_mask(pairs[name])
            pooled += confusion_matrix(pred, gt, num_classes, ignore=args.ignore)
        except (OSError, ValueError) as error:
            problems.append(f"{name}: {error}")
    if problems:
        for problem in problems:
            report(problem)
        return _fail(f"{len(problems)} mask pairs could not be scored; no scores printed")
    try:
        result = scores(pooled)
    except ValueError as error:
        return _fail(str(error))
    print(format_scores(result, len(truths), labelset))
    return 0


def format_scores(result: Scores, images: int, labelset: LabelSet | None = None) -> str:
    """PA, mPA, mIoU and per-class IoU as a small plain-text table (percent)."""
    lines = [
        f"images  {images}",
        f"PA      {100 * result.pa:6.2f}",
        f"mPA     {100 * result.mpa:6.2f}",
        f"mIoU    {100 * result.miou:6.2f}",
        "",
        "class  IoU     name",
    ]
    for index in result.classes:
        name = labelset.names[index] if labelset is not None else ""
        lines.append(f"{index:5d}  {100 * result.per_class_iou[index]:6.2f}  {name}".rstrip())
    return "\n".join(lines)


# --- colorize ------------------------------------------------------------------------------


def run_colorize(args: argparse.Namespace) -> int:
    from plas.images import ImageError, read_image
    from plas.labels.masks import read_index_mask
    from plas.report.overlay import palette_for

    try:
        labelset = load_labelset(args.labelset, args.labelset_format)
        masks = list_images(args.masks)
        images = list_images(args.images) if args.images else {}
        by_image = _read_points_by_stem(args.points, labelset) if args.points else {}
    except (OSError, ValueError, KeyError) as error:
        return _fail(str(error))
    palette = palette_for(labelset)
    image_paths, _ = match_images(masks, images) if images else ({}, [])
    problems: list[Rejection] = []
    for name, path in masks.items():
        stem = path.stem
        try:
            mask = read_index_mask(path)
            image = read_image(image_paths[name]) if name in image_paths else None
            if args.images and image is None:
                raise ValueError(f"no image of this name in {args.images}")
            if image is not None and image.shape[:2] != mask.shape:
                raise ValueError(
                    f"mask is {mask.shape[1]}x{mask.shape[0]} but its image is "
                    f"{image.shape[1]}x{image.shape[0]}"
                )
            points = by_image.get(stem) if image is not None else None
            write_colour_outputs(args.out, stem, mask, palette, image, points)
        except (OSError, ValueError, ImageError) as error:
            problems.append(Rejection(str(path), name, None, str(error)))
            report(problems[-1])
    print(
        f"{len(masks) - len(problems)} masks coloured into {args.out}, {len(problems)} problems",
        file=sys.stderr,
    )
    return 1 if problems else 0


def _read_points_by_stem(path: Path, labelset: LabelSet) -> dict[str, Points]:
    from plas.labels.coralnet import points_by_image, read_point_csv

    table, rejections = read_point_csv(path, labelset)
    for rejection in rejections:
        report(rejection)
    return {Path(name).stem: points for name, points in points_by_image(table).items()}
