"""Model cards: a JSON file beside every checkpoint saying what it was trained on and how well
it did, so a model found on a disk a year later can still be trusted (or not)."""

from __future__ import annotations

import json
import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from plas.store.outputs import file_sha256, join, local_file, split_file_uri
from plas.version import code_version

SEGMENTER = "DeepLabV3Plus (segmentation-models-pytorch)"


def model_dir(root: str, labels: str, dataset_hash: str) -> str:
    """Where a model trained on ``labels`` masks of a dataset goes under the storage root (a
    local folder or a URL, see :mod:`plas.store.outputs`)."""
    return join(root, "models", f"{labels}-{dataset_hash[:12]}")


def card_path(checkpoint: Path) -> Path:
    """``best.pt`` -> ``best.card.json``."""
    return checkpoint.with_suffix(".card.json")


def build_card(
    checkpoint: Path,
    *,
    data: dict[str, Any],
    parameters: dict[str, Any],
    metrics: dict[str, Any],
    class_names: list[str],
    model: str = SEGMENTER,
) -> dict[str, Any]:
    return {
        "model": model,
        "checkpoint": checkpoint.name,
        "checkpoint_sha256": file_sha256(checkpoint),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "code_version": code_version(),
        "classes": class_names,
        "data": data,
        "parameters": parameters,
        "metrics": metrics,
    }


def write_card(checkpoint: Path, card: dict[str, Any]) -> Path:
    """Write the card atomically (temporary file, then rename) beside ``checkpoint``."""
    path = card_path(checkpoint)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(card, indent=2, sort_keys=False) + "\n")
    os.replace(temporary, path)
    return path


def read_card(checkpoint: str | Path) -> dict[str, Any]:
    """The card beside ``checkpoint`` (a local path or a URL)."""
    folder, name = split_file_uri(checkpoint)
    return json.loads(local_file(join(folder, card_path(Path(name)).name)).read_text())
