"""The accuracy a survey's masks can expect, from the held-out points the choice read, and the
standard errors of held-out scores with images as clusters.

The same held-out points give the accuracy the survey's masks can expect (:class:`Estimate`),
but not as the winner's own score, which keeps the luck that made it win. The fair score is
nested: each sampled image is scored with the setting the same rule chooses on the other
sampled images (leave one image out), so no point both chooses and scores; it measures the
choosing procedure, which is what the survey's masks get.

The fair score is measured at a lower density than the run's (a fold of each image's points is
held out: 7.5 of 10 points per image given, at 4 folds), so it is carried to the full density
by a fixed law: the masks' error rate falls as a power of the points per image, error ~
density^-b, so ``accuracy = 1 - (1 - fair) * (given / full) ** b`` (and the same for mean class
recall). ``b`` is :data:`DENSITY_EXPONENT`, measured on the dense masks, not on the survey: the
survey's own gain between two densities (each sampled image also scored from half of its
points) is noisier on 80-160 held-out points than the gain it would measure (on the CV folds
below: 12 +- 8 points per unit of log density, against 9.5 +- 1.8 on the dense masks), and it
added that noise and a bias to every estimate. So auto no longer measures it (it cost a fifth of
auto's propagations); ``bench/auto_estimate.py`` still does, from its cache. A power of the
error, not a straight line in log density, so the step shrinks as a survey's masks get better.
The standard error is the fair score's (images as clusters), scaled by the same factor; it
leaves out the exponent's own uncertainty (+-0.06, which moves a step of 3 points by about 0.6
at 10 points per image).

Measured (``bench/auto_estimate.py --points 10,25 --draws 3 --report-only``, EilatMixx, 3 photo
folds x 3 point draws = 9 fold-surveys per count, 345 px), estimate minus the pixel accuracy of
the chosen setting's masks against the dense masks, mean +- std over the 9, mean |error| in
brackets, ``b`` fitted on the other two folds' dense masks (photo-level CV):

    density step, max_images     10 points per image     25 points per image
    survey's own slope, 8        +6.1 +- 7.1 (7.0)       -0.8 +- 5.7 (4.5)
    power law, b, 8              +5.0 +- 4.8 (5.7)       -0.8 +- 4.4 (3.4)
    survey's own slope, 16       +2.5 +- 4.5 (4.2)       +0.9 +- 4.6 (3.9)
    power law, b, 16             +2.0 +- 3.3 (2.7)       -0.1 +- 2.6 (2.2)

Per survey the estimate cannot be closer than its standard error (3.7-6.6 points on 80-160 held-out
points); more sampled images narrow it (``AutoConfig.max_images``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from plas.engine.auto.candidates import Candidate, Score
from plas.metrics import confusion_matrix, scores

DENSITY_EXPONENT = 0.29
"""``b`` in error ~ (points per image)^-b: the pixel error of the masks of auto's chosen setting
against the dense masks, at 10 and 25 points per image, log(error_10 / error_25) / log(2.5),
mean over 3 photo folds x 3 point draws of EilatMixx at 345 px (0.29 +- 0.06; 0.25-0.33 by fold;
``bench/auto_estimate.py`` prints it). Measured between 10 and 25 points per image and used for
any density: the step it gives is short (given / full is 3/4 at 4 folds), so an exponent off by
0.1 moves the estimate by about 1 point at 60 % accuracy. On the Moorea export (about 100 points
per image, 16 sampled images, 2 random halvings, ``bench/stage_one_cv.py --moorea --auto``) it put
the estimate +0.3 and -1.9 points from the held-out accuracy (the survey's own slope: -1.4 and
-2.4; its own exponents 0.09 and 0.22). On EilatMixx (one draw, all 47 tiles, the default
setting) the exponent rises with density, 0.27 / 0.37 / 0.39 from 10 to 25, 25 to 50 and 50 to
100 points, so at 100 points per image the step comes out about 0.5 points short."""


@dataclass(frozen=True)
class Estimate:
    """Accuracy and mean class recall the survey's masks can expect at ``points_per_image``.

    ``accuracy_given`` is the fair score at ``given_per_image``: each sampled image scored with
    the setting chosen on the other images, so no point both chooses and scores; ``accuracy``
    carries it to ``points_per_image`` by :data:`DENSITY_EXPONENT`. ``accuracy_chosen`` is the
    winner's own held-out score, reported only (optimistic: it won on those points).
    ``accuracy_se`` is the standard error of ``accuracy``, images as clusters."""

    points_per_image: float
    given_per_image: float
    accuracy_given: float
    recall_given: float
    accuracy_chosen: float
    recall_chosen: float
    accuracy: float
    class_recall: float
    accuracy_se: float  # of accuracy, clustered by image


def estimate_accuracy(
    fair: Sequence[np.ndarray],
    truth: Sequence[np.ndarray],
    num_classes: int,
    *,
    points_per_image: float,
    given_per_image: float,
    chosen: Score,
    exponent: float = DENSITY_EXPONENT,
) -> Estimate:
    """Scores at ``points_per_image`` from the nested held-out predictions per image (``fair`` at
    ``given_per_image``, each image under the setting chosen on the other images): the error
    rate of the fair score (and of its mean class recall) times (given / full) ** ``exponent``.
    ``chosen`` (the winner's own held-out score) is only reported. The standard error is the fair
    score's, images as clusters, times the same factor."""
    flat = np.concatenate(truth)
    high = _score(chosen.candidate, np.concatenate(fair), flat, num_classes)
    # The share of the error left at full density; never above 1 (more points, no worse masks).
    left = min(1.0, given_per_image / points_per_image) ** exponent
    counts = np.array([t.size for t in truth], float)
    return Estimate(
        points_per_image=points_per_image,
        given_per_image=given_per_image,
        accuracy_given=high.accuracy,
        recall_given=high.class_recall,
        accuracy_chosen=chosen.accuracy,
        recall_chosen=chosen.class_recall,
        accuracy=1 - left * (1 - high.accuracy),
        class_recall=1 - left * (1 - high.class_recall),
        accuracy_se=left * clustered_standard_error(correct_per_image(fair, truth), counts),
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
