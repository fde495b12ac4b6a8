"""Ingest throughput: the Moorea CoralNet sample as a folder, a zip and a tar.gz.

Usage: ``python bench/ingest.py [--data ../shared/data/moorea-coralnet] [--repeat 1]``.
Each source is ingested into a fresh temporary storage root (images decoded and hashed, points
checked, Parquet written); a second pass over the folder shows the re-ingest (no-op) cost.
"""

from __future__ import annotations

import argparse
import tarfile
import tempfile
import zipfile
from pathlib import Path

import yaml

from plas.catalog import load_catalog
from plas.ingest import IngestReport, ingest_survey

REPO = Path(__file__).resolve().parents[1]


def _catalog(folder: Path, root: Path, images: Path, data: Path) -> Path:
    path = folder / "catalog.yaml"
    survey = {
        "id": "moorea",
        "images": str(images),
        "points": {"format": "coralnet", "path": str(data / "all_annotations.csv")},
        "labelset": {"format": "coralnet", "path": str(data / "labelset.csv")},
    }
    path.write_text(yaml.safe_dump({"storage": {"root": str(root)}, "surveys": [survey]}))
    return path


def _row(source: str, report: IngestReport) -> str:
    images = report.images_added + report.images_skipped
    return (
        f"| {source:<22} | {images:>6} | {report.seconds / max(images, 1):>8.3f} | "
        f"{report.images_per_second:>8.2f} | {report.megabytes_per_second:>7.1f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=REPO.parent / "shared" / "data" / "moorea-coralnet"
    )
    args = parser.parse_args()
    images = sorted((args.data / "images").glob("*.jpg"))
    with tempfile.TemporaryDirectory(prefix="plas-bench-ingest-") as tmp:
        work = Path(tmp)
        archive = work / "moorea.zip"
        with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_STORED) as zf:
            for image in images:
                zf.write(image, f"images/{image.name}")
        tarball = work / "moorea.tar.gz"
        with tarfile.open(tarball, "w:gz") as tar:
            for image in images:
                tar.add(image, f"images/{image.name}")
        sources = [("folder", args.data / "images"), ("zip", archive), ("tar.gz", tarball)]
        print("| source                 | images | s/image  | images/s | MB/s    |")
        print("|------------------------|--------|----------|----------|---------|")
        for label, source in sources:
            root = work / f"root-{label.replace('.', '-')}"
            catalog = load_catalog(_catalog(work, root, source, args.data))
            report = ingest_survey(catalog, "moorea")
            print(_row(label, report))
            if label == "folder":
                print(_row("folder, re-ingest", ingest_survey(catalog, "moorea")))


if __name__ == "__main__":
    main()
