"""Pooled confusion matrix and the paper's scores: PA, mPA and mIoU.

Scores are computed over the classes present in the ground truth. A class that is present but
never predicted correctly scores IoU 0 and stays in the mean: the authors' code dropped such
classes, which inflates mIoU.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from plas.labels import IGNORE


def confusion_matrix(
    pred: np.ndarray, gt: np.ndarray, num_classes: int, ignore: int = IGNORE
) -> np.ndarray:
    """Counts [C, C + 1]: rows = ground truth, columns = prediction, last column = no class.

    Pixels whose ground truth is ``ignore`` are skipped. A prediction outside ``0..C-1`` (255,
    "unlabelled") on a labelled pixel lands in the last column, so it counts as wrong instead of
    vanishing from the scores. Sum matrices over images to pool them.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"prediction shape {pred.shape} differs from ground truth {gt.shape}")
    gt_flat = gt.reshape(-1).astype(np.int64)
    pred_flat = pred.reshape(-1).astype(np.int64)
    labelled = gt_flat != ignore
    gt_flat, pred_flat = gt_flat[labelled], pred_flat[labelled]
    if gt_flat.size and gt_flat.max() >= num_classes:
        raise ValueError(
            f"ground truth holds class {int(gt_flat.max())}, but only {num_classes} classes exist"
        )
    pred_flat = np.where((pred_flat >= 0) & (pred_flat < num_classes), pred_flat, num_classes)
    width = num_classes + 1
    return np.bincount(gt_flat * width + pred_flat, minlength=num_classes * width).reshape(
        num_classes, width
    )


def pooled_confusion(
    pairs: Iterable[tuple[np.ndarray, np.ndarray]], num_classes: int
) -> tuple[np.ndarray, int]:
    """Sum of :func:`confusion_matrix` over (prediction, truth) pairs, and how many pairs there
    were (a zero matrix for none)."""
    total = np.zeros((num_classes, num_classes + 1), np.int64)
    count = 0
    for prediction, truth in pairs:
        total += confusion_matrix(prediction, truth, num_classes)
        count += 1
    return total, count


@dataclass(frozen=True)
class Scores:
    """PA, mPA and mIoU as fractions in [0, 1], over the ``classes`` present in the ground truth."""

    pa: float
    mpa: float
    miou: float
    per_class_iou: dict[int, float]
    classes: tuple[int, ...]

    def as_percent(self) -> dict[str, float]:
        return {"PA": 100 * self.pa, "mPA": 100 * self.mpa, "mIoU": 100 * self.miou}


def scores(cm: np.ndarray) -> Scores:
    """Scores from a (pooled) confusion matrix returned by :func:`confusion_matrix`."""
    num_classes = cm.shape[0]
    predicted = cm[:, :num_classes].astype(np.float64)  # [C, C], the "no class" column dropped
    gt_total = cm.sum(axis=1).astype(np.float64)  # includes pixels predicted as no class
    pred_total = predicted.sum(axis=0)
    correct = np.diag(predicted)
    present = np.flatnonzero(gt_total > 0)
    if present.size == 0:
        raise ValueError("the ground truth holds no labelled pixel: nothing to score")
    union = gt_total + pred_total - correct
    iou = correct[present] / union[present]
    recall = correct[present] / gt_total[present]
    return Scores(
        pa=float(correct.sum() / gt_total.sum()),
        mpa=float(recall.mean()),
        miou=float(iou.mean()),
        per_class_iou={int(c): float(v) for c, v in zip(present, iou, strict=True)},
        classes=tuple(int(c) for c in present),
    )


GroundTruth = Literal["dense masks", "held-out points"]


@dataclass(frozen=True)
class EvaluationResult:
    """Pooled scores over ``images`` images and ``labelled_pixels`` ground-truth pixels/points."""

    ground_truth: GroundTruth
    images: int
    labelled_pixels: int
    scores: Scores
    confusion: np.ndarray = field(repr=False)  # int64 [C, C], rows = truth, cols = prediction
    class_names: tuple[str, ...]
    files: dict[str, str] = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-ready scores (fractions), keyed by class name for the per-class IoU."""
        return {
            "ground_truth": self.ground_truth,
            "images": self.images,
            "labelled_pixels": self.labelled_pixels,
            "pa": self.scores.pa,
            "mpa": self.scores.mpa,
            "miou": self.scores.miou,
            "per_class_iou": {
                self.class_names[c]: iou for c, iou in self.scores.per_class_iou.items()
            },
        }


def evaluation_from_confusion(
    matrix: np.ndarray, images: int, class_names: Sequence[str], ground_truth: GroundTruth
) -> EvaluationResult:
    """The typed result of a pooled confusion matrix (with its last, no-class column)."""
    num_classes = len(class_names)
    return EvaluationResult(
        ground_truth=ground_truth,
        images=images,
        labelled_pixels=int(matrix.sum()),
        scores=scores(matrix),
        confusion=np.asarray(matrix[:, :num_classes], dtype=np.int64),
        class_names=tuple(class_names),
    )
