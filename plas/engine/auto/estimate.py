"""The accuracy a survey's masks can expect, from the held-out points the choice read, and the
standard errors of held-out scores with images as clusters.

The same held-out points give the accuracy the survey's masks can expect (:class:`Estimate`),
but not as the winner's own score, which keeps the luck that made it win. The fair score is
nested: each sampled image is scored with the setting the same rule chooses on the other
sampled images (leave one image out), so no point both chooses and scores; it measures the
choosing procedure, which is what the survey's masks get. It is measured at a lower density than
the run's (a fold is held out), so each sampled image is also scored, under the same setting and
on the same points, from half of its points (each half held out in turn), and the fair score is
carried to the full density by its own gain per step of log(points per image) between the two:
accuracy grows about linearly in log density over 10-300 points (issue 16's table: 33, 42, 64,
75 mIoU at 10, 25, 100, 300). The slope is the fair score's, not the winner's: the winner's own
held-out score is a maximum over the candidates on those very points, and its gain over its
thinned score carried that luck into the estimate (the earlier estimate, +6.8 points over the
measured accuracy at 10 points per image, owed +4.4 of it to that step). The gain is taken as no
less than 0 (more points do not make masks worse on average) and the result is capped at 1. The
estimate carries its standard error (fair score and slope together), with images as clusters.

Measured (``bench/stage_one_cv.py --auto --points 10 --draws 3 --max-side 345``, the run
:mod:`plas.engine.auto.choice` quotes): the estimate came out +6.8 +- 7.0 points over the pixel
accuracy measured on the dense masks (mean absolute error 7.2; before, +9.2 and 12.3), with a
standard error of 7.2 on 80 held-out points in 8 images: the fair score at the given density
alone is +2.4 off (mean absolute error 4.4), and the density step, measured between 5 and 7.5
points per image on those 80 points, adds the rest. Per survey the estimate cannot be closer
than its standard error; more sampled images would narrow it. Those figures are the earlier
estimate's (the winner's slope); ``bench/auto_estimate.py`` replays both from one cache of
held-out and dense scores per fold-survey.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from plas.engine.auto.candidates import Candidate, Score
from plas.metrics import confusion_matrix, scores


@dataclass(frozen=True)
class Estimate:
    """Accuracy and mean class recall the survey's masks can expect at ``points_per_image``.

    ``accuracy_given`` is the fair score at ``given_per_image``: each sampled image scored with
    the setting chosen on the other images, so no point both chooses and scores.
    ``accuracy_thinned`` is the same fair score (same images, same settings, same points scored)
    from half of each image's points; the two give the slope in log density that carries the
    fair score to the full density. ``accuracy_chosen`` is the winner's own held-out score,
    reported only (optimistic: it won on those points). ``accuracy_se`` is the standard error
    of ``accuracy`` (fair score and slope together), images as clusters."""

    points_per_image: float
    given_per_image: float
    thinned_per_image: float
    accuracy_given: float
    recall_given: float
    accuracy_chosen: float
    recall_chosen: float
    accuracy_thinned: float
    recall_thinned: float
    accuracy: float
    class_recall: float
    accuracy_se: float  # of accuracy, clustered by image


def estimate_accuracy(
    fair: Sequence[np.ndarray],
    fair_thinned: Sequence[np.ndarray],
    truth: Sequence[np.ndarray],
    num_classes: int,
    *,
    points_per_image: float,
    given_per_image: float,
    thinned_per_image: float,
    chosen: Score,
) -> Estimate:
    """Scores at ``points_per_image`` from the nested held-out predictions per image at two
    densities (``fair`` at ``given_per_image``, ``fair_thinned`` at ``thinned_per_image``, each
    image under the same setting, chosen on the other images): the fair score plus its own gain
    per log step of density, taken as at least 0; at most 1. ``chosen`` (the winner's own
    held-out score) is only reported. The standard error is that of the whole estimate, fair
    score and slope together, with images as clusters."""
    if given_per_image > thinned_per_image:
        reach = math.log(points_per_image / given_per_image) / math.log(
            given_per_image / thinned_per_image
        )
    else:  # one point per image in both: no slope to measure
        reach = 0.0
    flat = np.concatenate(truth)
    high = _score(chosen.candidate, np.concatenate(fair), flat, num_classes)
    low = _score(chosen.candidate, np.concatenate(fair_thinned), flat, num_classes)

    def at_full(value: float, below: float) -> float:
        return min(1.0, value + reach * max(0.0, value - below))

    right, right_thinned = correct_per_image(fair, truth), correct_per_image(fair_thinned, truth)
    counts = np.array([t.size for t in truth], float)
    if high.accuracy > low.accuracy:  # the slope is used: its noise is the estimate's too
        right = (1 + reach) * right - reach * right_thinned
    return Estimate(
        points_per_image=points_per_image,
        given_per_image=given_per_image,
        thinned_per_image=thinned_per_image,
        accuracy_given=high.accuracy,
        recall_given=high.class_recall,
        accuracy_chosen=chosen.accuracy,
        recall_chosen=chosen.class_recall,
        accuracy_thinned=low.accuracy,
        recall_thinned=low.class_recall,
        accuracy=at_full(high.accuracy, low.accuracy),
        class_recall=at_full(high.class_recall, low.class_recall),
        accuracy_se=clustered_standard_error(right, counts),
    )


def correct_per_image(predicted: Sequence[np.ndarray], truth: Sequence[np.ndarray]) -> np.ndarray:
    """Correctly predicted held-out points of each image, float [images]: the cluster totals of
    :func:`clustered_standard_error`."""
    return np.array([np.sum(p == t) for p, t in zip(predicted, truth, strict=True)], float)


def clustered_standard_error(totals: np.ndarray, counts: np.ndarray) -> float:
    """Standard error of the pooled ratio sum(totals) / sum(counts) over images, with images as
    clusters (points of one image are not independent): sqrt(m / (m - 1) * sum_i (t_i - r n_i)^2)
    / N for m images, total t_i (correct points, or a lead in correct points) of n_i points,
    r = sum t / N."""
    images, total = counts.size, counts.sum()
    if images < 2 or total == 0:
        return 0.0
    ratio = totals.sum() / total
    return float(np.sqrt(images / (images - 1) * np.sum((totals - ratio * counts) ** 2)) / total)


def _score(
    candidate: Candidate, predicted: np.ndarray, truth: np.ndarray, num_classes: int
) -> Score:
    result = scores(confusion_matrix(predicted, truth, num_classes))
    return Score(candidate, result.pa, result.mpa)
