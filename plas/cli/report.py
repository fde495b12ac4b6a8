"""Evaluation and reporting sub-commands: ``benchmark``, ``cover`` and ``suggest-points``.

``benchmark`` compares propagation methods on images with dense masks (a catalog's surveys, or
plain --images/--masks folders); ``cover`` turns masks and points into percent-cover tables;
``suggest-points`` proposes where to label next.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from plas.baselines import METHOD_NAMES
from plas.images import IMAGE_SUFFIXES
from plas.report import DEFAULT_METHODS, DEFAULT_POINTS


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this area's sub-commands; each sets `handler` to a function of the parsed args."""
    _register_benchmark(subparsers)
    _register_cover(subparsers)
    _register_suggest(subparsers)


def _int_list(text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated whole numbers, got {text!r}"
        ) from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive counts, got {text!r}")
    return values


def _method_list(text: str) -> list[str]:
    names = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [name for name in names if name not in METHOD_NAMES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown methods {unknown}; choose from {', '.join(METHOD_NAMES)}"
        )
    return names


def _add_labelset(parser: argparse.ArgumentParser, required: bool) -> None:
    parser.add_argument(
        "--labelset",
        type=Path,
        required=required,
        help="CoralNet labelset CSV or an 'index: name' text file",
    )
    parser.add_argument(
        "--labelset-format",
        choices=("coralnet", "index_names"),
        help="default: from the suffix (.csv = coralnet, .txt = index_names)",
    )


def _labelset_format(args: argparse.Namespace) -> str:
    from plas.labels.labelset import labelset_format

    return args.labelset_format or labelset_format(args.labelset)


def _register_benchmark(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "benchmark",
        help="compare propagation methods against dense masks",
        description="Sample points from dense masks (fixed seeds, the same points for every "
        "method), run every method, and write OUT/benchmark.parquet, benchmark.md, "
        "miou_vs_points.png and grid.png (per survey in OUT/<survey>/ for a catalog).",
    )
    parser.add_argument(
        "catalog", nargs="?", type=Path, help="catalog.yaml (its surveys with masks)"
    )
    parser.add_argument(
        "--survey",
        action="append",
        help="survey id (repeatable; default: the catalog's evaluation surveys)",
    )
    parser.add_argument("--images", type=Path, help="without a catalog: folder of images")
    parser.add_argument("--masks", type=Path, help="without a catalog: folder of index PNG masks")
    _add_labelset(parser, required=False)
    parser.add_argument(
        "--methods",
        type=_method_list,
        default=list(DEFAULT_METHODS),
        help=f"comma-separated, from {', '.join(METHOD_NAMES)}",
    )
    parser.add_argument(
        "--points",
        type=_int_list,
        default=list(DEFAULT_POINTS),
        help="points per image, comma-separated (default 10,25,50,100,300)",
    )
    parser.add_argument("--limit", type=int, help="use only the first N images of each survey")
    parser.add_argument(
        "--max-side",
        type=int,
        help="downscale images and masks to this longest "
        "side first (690 = EilatMixx at half resolution)",
    )
    parser.add_argument("--seed", type=int, default=0, help="point sampling seed")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument(
        "--weights",
        help="encoder state dict (a path or a URL) for the PLAS, SSN and "
        "feature rows (e.g. from plas train-encoder; default: the catalog's)",
    )
    parser.add_argument("--grid-images", type=int, default=3, help="images in the qualitative grid")
    parser.add_argument(
        "--grid-points", type=int, help="points count shown in the grid (default: the largest)"
    )
    parser.add_argument(
        "--out", required=True, help="output folder: a path or a URL (s3://bucket/...)"
    )
    parser.set_defaults(handler=_benchmark)


def _benchmark(args: argparse.Namespace) -> int:
    from plas.baselines.registry import MethodRegistry
    from plas.catalog import load_catalog, parse_catalog
    from plas.report.benchmark import (
        load_benchmark_data,
        run_benchmark,
        table_markdown,
        write_benchmark,
    )
    from plas.store.outputs import join

    if args.catalog is not None:
        catalog = load_catalog(args.catalog)
    elif args.images and args.masks and args.labelset:
        survey = {
            "id": "images",
            "images": str(args.images),
            "labelset": {"format": _labelset_format(args), "path": str(args.labelset)},
            "masks": {"format": "index_png", "path": str(args.masks)},
        }
        catalog = parse_catalog({"surveys": [survey]}, base=Path.cwd(), file="(command line)")
    else:
        print(
            "plas benchmark: give a CATALOG, or --images, --masks and --labelset", file=sys.stderr
        )
        return 2
    survey_ids = args.survey or [s.id for s in catalog.evaluate_surveys]
    if not survey_ids:
        print("plas benchmark: the catalog has no survey with dense masks", file=sys.stderr)
        return 2
    rejections: list = []
    skipped = 0
    for survey_id in survey_ids:
        data = load_benchmark_data(
            catalog, survey_id, limit=args.limit, max_side=args.max_side, rejections=rejections
        )
        for rejection in rejections:
            print(f"plas benchmark: skipped {rejection}", file=sys.stderr)
        skipped += len(rejections)
        rejections.clear()
        propagation = catalog.propagation_for(survey_id, data.labelset)
        if args.weights is not None:
            engine = propagation.engine.model_copy(update={"weights": args.weights})
            propagation = propagation.model_copy(update={"engine": engine})
        registry = MethodRegistry(
            propagation=propagation,
            device=args.device,
            batch_size=catalog.compute.batch_size,
        )
        print(
            f"{survey_id}: {len(data.images)} images, methods {', '.join(args.methods)}",
            file=sys.stderr,
        )
        result = run_benchmark(
            data,
            methods=args.methods,
            points_per_image=args.points,
            seed=args.seed,
            registry=registry,
            grid_images=args.grid_images,
            grid_points=args.grid_points,
            progress=lambda line: print(f"  {line}", file=sys.stderr),
        )
        out = args.out if len(survey_ids) == 1 else join(args.out, survey_id)
        paths = write_benchmark(result, out)
        print(table_markdown(result.table, result.labelset))
        print("wrote " + ", ".join(paths.values()), file=sys.stderr)
    return 1 if skipped else 0


def _register_cover(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "cover",
        help="percent cover per image and per survey from masks and points",
        description="Percent cover per image and class from dense index masks (--masks) and/or "
        "from point labels (--points, with a Wilson binomial interval), pooled per survey; "
        "writes Parquet, CSV and cover_by_survey.png to --out.",
    )
    parser.add_argument(
        "catalog",
        nargs="?",
        type=Path,
        help="catalog.yaml: read ingested surveys "
        "(masks from the mask store, points from the catalogue) instead of files",
    )
    parser.add_argument(
        "--kind",
        choices=("propagated", "predicted", "ground_truth"),
        default="propagated",
        help="with a catalog: which masks (Stage One, Stage Two, or the ingested ground truth)",
    )
    parser.add_argument(
        "--masks", type=Path, help="folder of index PNG masks (e.g. plas propagate's output)"
    )
    parser.add_argument("--points", type=Path, help="CoralNet point CSV")
    _add_labelset(parser, required=False)
    parser.add_argument(
        "--survey",
        action="append",
        help="survey id/name (with a catalog: repeatable, default every survey)",
    )
    parser.add_argument("--confidence", type=float, default=0.95, help="interval level")
    parser.add_argument("--out", type=Path, required=True)
    parser.set_defaults(handler=_cover)


def _cover(args: argparse.Namespace) -> int:
    from plas.labels.coralnet import points_by_image, read_point_csv
    from plas.labels.labelset import read_labelset
    from plas.labels.masks import read_index_mask
    from plas.report.cover import image_cover, survey_cover, write_cover

    if args.catalog is not None:
        return _cover_catalog(args)
    if (args.masks is None and args.points is None) or args.labelset is None:
        print(
            "plas cover: give a CATALOG, or --labelset with --masks, --points or both",
            file=sys.stderr,
        )
        return 2
    labelset = read_labelset(args.labelset, _labelset_format(args))
    failed = 0
    masks = {}
    for path in sorted(args.masks.iterdir()) if args.masks else []:
        if path.suffix.lower() != ".png":
            continue
        try:
            masks[path.stem] = read_index_mask(path)
        except ValueError as error:
            print(f"plas cover: {error}", file=sys.stderr)
            failed += 1
    points = {}
    if args.points:
        frame, rejections = read_point_csv(args.points, labelset)
        for rejection in rejections:
            print(f"plas cover: {rejection}", file=sys.stderr)
        failed += len(rejections)
        points = {Path(name).stem: p for name, p in points_by_image(frame).items()}
    survey = args.survey[0] if args.survey else "survey"
    per_image = image_cover(masks, points, labelset, survey, args.confidence)
    per_survey = survey_cover(per_image, args.confidence)
    paths = write_cover(per_image, per_survey, args.out)
    print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 1 if failed else 0


def _cover_catalog(args: argparse.Namespace) -> int:
    import pandas as pd

    from plas.catalog import load_catalog
    from plas.report.cover import stored_cover, survey_cover, write_cover

    catalog = load_catalog(args.catalog)
    survey_ids = args.survey or [survey.id for survey in catalog.surveys]
    per_image = pd.concat(
        [
            stored_cover(
                catalog.storage.root, survey_id, kind=args.kind, confidence=args.confidence
            )
            for survey_id in survey_ids
        ],
        ignore_index=True,
    )
    paths = write_cover(per_image, survey_cover(per_image, args.confidence), args.out)
    print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def _register_suggest(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "suggest-points",
        help="propose the next pixels to label, where no labelled point is alike",
        description="Propose --n pixels per image that has points: the medoids of the regions "
        "(k-means in the engine's position + feature space, existing points as fixed centres) "
        "that no labelled point represents, away from existing points. Writes a CoralNet CSV "
        "(Name, Row, Column, empty Label), the PLAS ensemble's per-image agreement table and, "
        "with --figures, disagreement maps.",
    )
    parser.add_argument(
        "--images", type=Path, required=True, help="an image file or a folder of images"
    )
    parser.add_argument(
        "--points", type=Path, required=True, help="CoralNet point CSV of current labels"
    )
    _add_labelset(parser, required=True)
    parser.add_argument("--n", type=int, default=10, help="points to propose per image")
    parser.add_argument(
        "--min-distance",
        type=float,
        help="pixels from any point (default: half the grid spacing of existing + new points)",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--max-side", type=int, help="engine processing resolution")
    parser.add_argument("--out", type=Path, required=True, help="CSV of suggested points")
    parser.add_argument("--figures", type=Path, help="folder for disagreement figures")
    parser.set_defaults(handler=_suggest)


def _suggest(args: argparse.Namespace) -> int:
    import pandas as pd

    import plas
    from plas.config import EngineConfig, PropagationConfig
    from plas.engine.features import build_encoder, pixel_features
    from plas.images import ImageError, read_image
    from plas.labels.coralnet import points_by_image, read_point_csv, write_coralnet_points
    from plas.labels.labelset import read_labelset
    from plas.report.figures import plot_disagreement
    from plas.report.suggest import suggest_points, suggestions_frame
    from plas.report.uncertainty import agreement_table

    labelset = read_labelset(args.labelset, _labelset_format(args))
    frame, rejections = read_point_csv(args.points, labelset)
    failed = len(rejections)
    for rejection in rejections:
        print(f"plas suggest-points: {rejection}", file=sys.stderr)
    points = points_by_image(frame)
    paths = (
        [args.images]
        if args.images.is_file()
        else [
            p
            for p in sorted(args.images.iterdir())
            if p.suffix.lower() in IMAGE_SUFFIXES and p.name in points
        ]
    )
    config = PropagationConfig(engine=EngineConfig(max_side=args.max_side))
    encoder = build_encoder(config.engine, args.device)
    members = len(config.active_members)
    suggestions, agreements = [], {}
    for path in paths:
        if path.name not in points:
            print(
                f"plas suggest-points: {path}: no points for this image in {args.points}",
                file=sys.stderr,
            )
            failed += 1
            continue
        try:
            image = read_image(path)
        except ImageError as error:
            print(f"plas suggest-points: {error}", file=sys.stderr)
            failed += 1
            continue
        result = plas.propagate(
            image, points[path.name], config, device=args.device, encoder=encoder
        )
        features = pixel_features(image, encoder, config.engine, args.device).cpu()
        rows, cols = suggest_points(
            features,
            points[path.name],
            args.n,
            num_superpixels=config.engine.num_superpixels,
            sigma_xy=config.single.sigma_xy,
            sigma_feature=config.single.sigma_feature,
            min_distance=args.min_distance,
        )
        suggestions.append(suggestions_frame(path.name, rows, cols))
        agreements[path.name] = result.agreement
        if args.figures:
            plot_disagreement(
                image,
                result.agreement,
                members,
                args.figures / f"{path.stem}_disagreement.png",
                path.name,
            )
    if suggestions:
        write_coralnet_points(pd.concat(suggestions, ignore_index=True), args.out)
        table = agreement_table(agreements, members)
        table.to_csv(
            args.out.with_name(args.out.stem + "_agreement.csv"), index=False, float_format="%.4f"
        )
        print(
            f"wrote {args.out} ({sum(len(s) for s in suggestions)} points for {len(suggestions)} images)",
            file=sys.stderr,
        )
    return 1 if failed else 0
