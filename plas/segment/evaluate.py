"""Score a trained segmenter: PA, mPA, mIoU and per-class IoU, with a figure and tables.

Ground truth is either dense masks or held-out point labels (a mask that is ignore except at
the points); the result names which, because the two are not comparable numbers.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from plas.metrics import (
    EvaluationResult,
    GroundTruth,
    evaluation_from_confusion,
    pooled_confusion,
)
from plas.segment.data import Sample, load_pair
from plas.segment.model import load_segmenter, resolve_device
from plas.segment.predict import InferenceSettings, predict_image
from plas.store.outputs import OutputFolder


def predicted_pairs(
    model: torch.nn.Module, samples: Iterable[Sample], settings: InferenceSettings
) -> Iterable[tuple[np.ndarray, np.ndarray]]:
    """(predicted mask, ground-truth mask) per sample, one image in memory at a time."""
    for sample in samples:
        image, truth = load_pair(sample)
        yield predict_image(model, image, settings).mask, truth


def evaluate_model(
    model: torch.nn.Module,
    samples: Sequence[Sample],
    class_names: Sequence[str],
    settings: InferenceSettings,
    *,
    ground_truth: GroundTruth = "dense masks",
) -> EvaluationResult:
    """Scores of an in-memory model over ``samples`` (used for validation while training)."""
    matrix, images = pooled_confusion(predicted_pairs(model, samples, settings), len(class_names))
    if images == 0:
        raise ValueError("no images to evaluate")
    return evaluation_from_confusion(matrix, images, class_names, ground_truth)


def evaluate_segmenter(
    model_path: str | Path,
    samples: Sequence[Sample],
    *,
    ground_truth: GroundTruth = "dense masks",
    out_dir: str | Path | None = None,
    device: str = "auto",
    batch_size: int = 4,
) -> EvaluationResult:
    """Load a checkpoint, score it on ``samples``; with ``out_dir``, write the figure and tables.

    Class names come from the checkpoint, so the table always matches what the model predicts.
    """
    resolved = str(resolve_device(device))
    model, meta = load_segmenter(model_path, resolved)
    settings = InferenceSettings.from_checkpoint(meta, resolved, batch_size)
    result = evaluate_model(
        model, samples, meta["class_names"], settings, ground_truth=ground_truth
    )
    if out_dir is None:
        return result
    folder = OutputFolder(out_dir)
    written = write_evaluation(result, folder.local)
    uris = folder.publish(Path(path).name for path in written.files.values())
    return replace(written, files=dict(zip(written.files, uris, strict=True)))


def write_evaluation(result: EvaluationResult, out_dir: Path) -> EvaluationResult:
    """confusion.png, per_class.csv, per_class.md and scores.json under ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {
        "figure": str(out_dir / "confusion.png"),
        "csv": str(out_dir / "per_class.csv"),
        "markdown": str(out_dir / "per_class.md"),
        "json": str(out_dir / "scores.json"),
    }
    confusion_figure(result, Path(files["figure"]))
    rows = per_class_rows(result)
    with open(files["csv"], "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    Path(files["markdown"]).write_text(per_class_markdown(result, rows))
    Path(files["json"]).write_text(json.dumps(result.summary(), indent=2) + "\n")
    return EvaluationResult(**{**result.__dict__, "files": files})


def per_class_rows(result: EvaluationResult) -> list[dict]:
    """One row per class: truth pixels, predicted pixels, accuracy (recall) and IoU in percent.

    A class absent from the ground truth has no accuracy or IoU (empty), and is not averaged.
    """
    matrix = result.confusion
    truth_total = matrix.sum(axis=1)
    rows = []
    for index, name in enumerate(result.class_names):
        present = index in result.scores.per_class_iou
        rows.append(
            {
                "class": index,
                "name": name,
                "truth_pixels": int(truth_total[index]),
                "predicted_pixels": int(matrix[:, index].sum()),
                "accuracy_percent": round(100 * matrix[index, index] / truth_total[index], 2)
                if present
                else "",
                "iou_percent": round(100 * result.scores.per_class_iou[index], 2)
                if present
                else "",
            }
        )
    return rows


def per_class_markdown(result: EvaluationResult, rows: list[dict]) -> str:
    pct = result.scores.as_percent()
    lines = [
        f"Ground truth: {result.ground_truth}, {result.images} images, "
        f"{result.labelled_pixels:,} labelled pixels.",
        "",
        f"PA {pct['PA']:.2f} %, mPA {pct['mPA']:.2f} %, mIoU {pct['mIoU']:.2f} % "
        f"(over the {len(result.scores.classes)} classes present in the ground truth).",
        "",
        "| class | name | truth pixels | predicted pixels | accuracy % | IoU % |",
        "| ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for row in rows:
        accuracy = row["accuracy_percent"] if row["accuracy_percent"] != "" else "-"
        iou = row["iou_percent"] if row["iou_percent"] != "" else "-"
        lines.append(
            f"| {row['class']} | {row['name']} | {row['truth_pixels']:,} | "
            f"{row['predicted_pixels']:,} | {accuracy} | {iou} |"
        )
    return "\n".join(lines) + "\n"


def confusion_figure(result: EvaluationResult, path: Path) -> None:
    """Row-normalised confusion matrix (each truth row sums to 100 %), annotated in percent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    matrix = result.confusion.astype(np.float64)
    totals = matrix.sum(axis=1, keepdims=True)
    percent = np.divide(100 * matrix, totals, out=np.zeros_like(matrix), where=totals > 0)
    count = len(result.class_names)
    side = max(4.0, 0.6 * count + 2)
    figure, axes = plt.subplots(figsize=(side + 1, side))
    shown = axes.imshow(percent, cmap="Blues", vmin=0, vmax=100)
    figure.colorbar(shown, ax=axes, label="% of the true class")
    axes.set_xticks(range(count), result.class_names, rotation=45, ha="right")
    axes.set_yticks(range(count), result.class_names)
    axes.set_xlabel("predicted class")
    axes.set_ylabel("true class")
    pct = result.scores.as_percent()
    axes.set_title(
        f"{result.ground_truth}: PA {pct['PA']:.1f}  mPA {pct['mPA']:.1f}  mIoU {pct['mIoU']:.1f}"
    )
    for row in range(count):
        for col in range(count):
            if totals[row, 0] > 0 and percent[row, col] >= 0.5:
                colour = "white" if percent[row, col] > 50 else "black"
                axes.text(
                    col,
                    row,
                    f"{percent[row, col]:.0f}",
                    ha="center",
                    va="center",
                    fontsize=8,
                    color=colour,
                )
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
