"""A small real survey of SUIM scenes for flow tests: catalogue, ingest and what is stored."""

from __future__ import annotations

import shutil
import textwrap
from pathlib import Path

from plas.catalog import load_catalog
from plas.store import parquet
from plas.store.masks import MaskStore

SURVEY = "suim-mini"

# SUIM colour codes (R, G, B) in class order; edges are anti-aliased, ingest thresholds at 128.
SUIM_CODES = ("BW", "HD", "PF", "WR", "RO", "RI", "FV", "SR")
SUIM_PALETTE = (
    (0, 0, 0),
    (0, 0, 255),
    (0, 255, 0),
    (0, 255, 255),
    (255, 0, 0),
    (255, 0, 255),
    (255, 255, 0),
    (255, 255, 255),
)


def suim_names(suim_dir: Path) -> list[str]:
    return sorted(p.stem for p in (suim_dir / "images").glob("*.jpg"))


def add_images(folder: Path, suim_dir: Path, stems: list[str]) -> None:
    """Copy SUIM images and masks into the survey folder (so a test can grow its archive)."""
    for sub, suffix in (("images", ".jpg"), ("masks", ".bmp")):
        (folder / sub).mkdir(parents=True, exist_ok=True)
        for stem in stems:
            shutil.copy(suim_dir / sub / f"{stem}{suffix}", folder / sub / f"{stem}{suffix}")


def write_catalog(
    folder: Path, suim_dir: Path, n_images: int, *, points: int = 60, n_workers: int = 2
) -> Path:
    """A catalog over the first ``n_images`` SUIM scenes with a cheap propagation config."""
    add_images(folder, suim_dir, suim_names(suim_dir)[:n_images])
    path = folder / "catalog.yaml"
    path.write_text(
        textwrap.dedent(
            f"""\
            storage: {{root: ./var}}
            surveys:
              - id: {SURVEY}
                images: images
                masks: {{format: colour, path: masks, palette: {[list(c) for c in SUIM_PALETTE]}}}
                sample_points: {{n: {points}, seed: 0}}
                labelset: {{format: list, labels: {list(SUIM_CODES)}}}
            propagation:
              ensemble: false
              engine: {{max_side: 160, max_steps: 10}}
            compute: {{n_workers: {n_workers}, batch_size: 2}}
            """
        )
    )
    return path


def ingest(catalog_path: Path) -> None:
    from plas.ingest import ingest_survey

    ingest_survey(load_catalog(catalog_path), SURVEY)


def stored(catalog_path: Path) -> dict[str, str]:
    """image id -> written_at of every complete mask of the survey."""
    store = MaskStore(load_catalog(catalog_path).storage.root)
    ids = parquet.read_images(load_catalog(catalog_path).storage.root, SURVEY)["image_id"]
    return {i: store.attrs(SURVEY, i)["written_at"] for i in ids if store.has(SURVEY, i)}
