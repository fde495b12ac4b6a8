"""Data sub-commands: ``ingest`` surveys, ``export-masks`` to PNG folders, ``import-masks``."""

from __future__ import annotations

import argparse
import sys

from plas.catalog import CatalogError, MasksSource, load_catalog


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this area's sub-commands; each sets `handler` to a function of the parsed args."""
    ingest = subparsers.add_parser(
        "ingest",
        help="load the catalogue's surveys into the Parquet catalogues (idempotent)",
        description="Stream each survey's images and labels into the catalogue tables; bad "
        "items go to quarantine and are summarised, the rest carries on.",
    )
    ingest.add_argument("catalog", help="catalog.yaml")
    ingest.add_argument("--survey", action="append", help="only this survey id (repeatable)")
    ingest.add_argument(
        "--strict", action="store_true", help="exit with status 1 when anything was rejected"
    )
    ingest.set_defaults(handler=run_ingest)

    export = subparsers.add_parser(
        "export-masks", help="write stored masks as index PNGs and colour PNGs"
    )
    export.add_argument("catalog")
    export.add_argument("--survey", required=True)
    export.add_argument("--out", required=True, help="folder for index/, colour/, agreement/")
    export.add_argument(
        "--kind", default="propagated", choices=("propagated", "predicted", "ground_truth")
    )
    export.set_defaults(handler=run_export)

    imported = subparsers.add_parser(
        "import-masks", help="store existing dense masks (matched to ingested images by name)"
    )
    imported.add_argument("catalog")
    imported.add_argument("--survey", required=True)
    imported.add_argument("--masks", required=True, help="folder, archive or URL of mask files")
    imported.add_argument(
        "--format",
        default="index_png",
        choices=("index_png", "colour"),
        help="colour masks use the survey's masks.palette (or its label set colours)",
    )
    imported.add_argument("--ignore", type=int, default=255, help="index value meaning unlabelled")
    imported.add_argument(
        "--kind", default="ground_truth", choices=("ground_truth", "propagated", "predicted")
    )
    imported.set_defaults(handler=run_import)


def run_ingest(args: argparse.Namespace) -> int:
    from plas.ingest import ingest_survey

    try:
        catalog = load_catalog(args.catalog)
        ids = args.survey or [s.id for s in catalog.surveys]
        for survey_id in ids:
            catalog.survey(survey_id)
    except (CatalogError, KeyError) as error:
        print(f"plas ingest: {error}", file=sys.stderr)
        return 2
    rejected = 0
    for survey_id in ids:
        try:
            report = ingest_survey(catalog, survey_id)
        except (CatalogError, OSError, ValueError) as error:
            print(f"plas ingest: survey {survey_id}: {error}", file=sys.stderr)
            rejected += 1
            continue
        print(report.summary())
        rejected += report.rejected
    print(f"storage root: {catalog.storage.root}")
    return 1 if args.strict and rejected else 0


def run_export(args: argparse.Namespace) -> int:
    from plas.report.export import export_masks

    try:
        catalog = load_catalog(args.catalog)
        catalog.survey(args.survey)
        count = export_masks(catalog.storage.root, args.survey, args.out, kind=args.kind)
    except (CatalogError, KeyError, ValueError) as error:
        print(f"plas export-masks: {error}", file=sys.stderr)
        return 2
    print(f"wrote {count} {args.kind} masks of {args.survey} to {args.out} (index/, colour/)")
    return 0


def run_import(args: argparse.Namespace) -> int:
    from plas.ingest import import_masks

    try:
        catalog = load_catalog(args.catalog)
        survey = catalog.survey(args.survey)
        palette = survey.masks.palette if survey.masks else None
        masks = MasksSource(
            format=args.format, path=args.masks, ignore=args.ignore, palette=palette
        )
        stored, rejections = import_masks(catalog, args.survey, masks, kind=args.kind)
    except (CatalogError, KeyError, ValueError) as error:
        print(f"plas import-masks: {error}", file=sys.stderr)
        return 2
    print(f"stored {stored} {args.kind} masks for {args.survey}; {len(rejections)} rejected")
    for rejection in rejections[:10]:
        print(f"  {rejection}")
    return 1 if rejections and not stored else 0
