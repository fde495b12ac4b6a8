"""The choice of a survey's setting from held-out points of its own.

:func:`choose_settings` deals each sampled image's points into ``AutoConfig.folds`` seeded
folds and holds each out in turn, propagating every candidate (unlabelled rule x conflict
factor, :class:`plas.config.AutoConfig`) from the image's other points, so every point of the
sample is scored once (:mod:`plas.engine.auto.held_out`). Only the points given to it are read:
never a dense mask, never another survey.

The choice keeps the default setting (``default_rule``, ``default_conflict_factor``) unless a
candidate's held-out accuracy leads it by ``switch_margin`` standard errors of the lead (2 by
default): the lead is paired (both settings on the same points) and its error counts images,
not points, as independent. At 10-25 points per image a few dozen held-out points cannot tell
settings a few points apart, and choosing the best score alone picked noise (below).

Cost: ``max_images`` x ``folds`` x len(conflict_factors) propagations per survey (128 at the
defaults) plus one feature pass per image and the ``survey`` candidate's classifiers (one per
fold); the estimate reads the same held-out predictions and propagates nothing more.

Measured (``bench/stage_one_cv.py --auto --points 10 --draws 3 --max-side 345``, EilatMixx, each
of 3 photo folds a survey of about 16 tiles, ``max_images`` 8, one CPU thread on a shared 2-core
machine): 209 s per survey at 10 points per image, when auto also propagated half of each
image's points for a score it no longer keeps (10 propagations per image, now 8; the earlier
quarter held out once: 72 s).
Auto scored 32.6 +- 1.2 mIoU, as ``similarity`` (32.6 +- 1.4; the earlier auto, best score on a
quarter held out once, 28.2 +- 1.8); it switched in 2 of 9 surveys, both times to ``survey``.
Choosing on 16 tiles instead of 8 moved the chosen setting's mIoU on the dense masks by -0.1 +-
0.2 at 10 points per image and +0.2 +- 1.1 at 25 (paired, 9 fold-surveys each, from
``bench/auto_estimate.py``'s cache). How close the estimate comes is in
:mod:`plas.engine.auto.estimate`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from plas.config import PropagationConfig
from plas.engine.auto.candidates import Candidate, Score, candidates_of
from plas.engine.auto.estimate import (
    clustered_standard_error,
    correct_per_image,
    estimate_accuracy,
)
from plas.engine.auto.held_out import (
    full_resolution_features,
    hold_out_groups,
    mean_given,
    out_of_fold,
    split_classifiers,
)
from plas.engine.auto.record import AutoChoice
from plas.engine.survey import MIN_POINTS, survey_source
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores
from plas.seeds import derive_seed


def sample_order(
    image_ids: Sequence[str], point_counts: Sequence[int], seed: int, minimum: int = MIN_POINTS
) -> list[int]:
    """Indices of the images with ``minimum`` points or more, in the order auto samples them: by
    a seeded hash of the image id, so a grown survey keeps most of its sample (the first
    ``AutoConfig.max_images`` that can be read are sampled)."""
    eligible = [i for i, count in enumerate(point_counts) if count >= minimum]
    return sorted(eligible, key=lambda i: derive_seed(seed, f"auto-sample:{image_ids[i]}"))


def choose_settings(
    images: Sequence[np.ndarray],
    points: Sequence[Points],
    image_ids: Sequence[str],
    config: PropagationConfig,
    num_classes: int,
    *,
    encoder: nn.Module,
    device: str | torch.device = "cpu",
    classifier_points: tuple[np.ndarray, np.ndarray] | None = None,
) -> AutoChoice:
    """Choose the survey's setting from the sampled ``images`` and all their ``points``
    (:func:`sample_order` picks them); ``classifier_points`` (features [P, C_T], classes [P])
    are more of the survey's points, from other images, for the ``survey`` candidate's
    classifier. Raises ValueError when there is no image, or one has fewer than two points."""
    started = time.perf_counter()
    auto = config.auto
    if not images or any(len(p) < MIN_POINTS for p in points):
        raise ValueError("auto needs sampled images with two points or more each")
    folds = hold_out_groups(points, image_ids, auto)
    sources = [full_resolution_features(image, config, encoder, device) for image in images]
    survey_sources = [
        survey_source(image, config.engine, device) if "survey" in auto.rules else None
        for image in images
    ]
    classifiers = split_classifiers(
        sources, points, folds, config, num_classes, classifier_points, survey_sources
    )
    candidates = candidates_of(auto, survey=classifiers is not None)
    if not candidates:
        raise ValueError("no candidate left: 'survey' alone needs points of two classes")
    default = Candidate(auto.default_rule, auto.default_conflict_factor)
    default = default if default in candidates else candidates[0]
    truth = [p.classes for p in points]
    predicted = out_of_fold(
        images, points, folds, candidates, config, encoder, device, sources, classifiers,
        survey_sources,
    )  # fmt: skip
    winner, scored = pick(predicted, truth, default, auto.switch_margin, num_classes)
    nested = nested_choices(predicted, truth, default, auto.switch_margin, num_classes)
    estimate = estimate_accuracy(
        [predicted[c][j] for j, c in enumerate(nested)],
        truth,
        num_classes,
        points_per_image=float(np.mean([len(p) for p in points])),
        given_per_image=mean_given(folds),
        chosen=next(s for s in scored if s.candidate == winner),
    )
    return AutoChoice(
        chosen=winner,
        default=default,
        scores=scored,
        estimate=estimate,
        image_ids=tuple(image_ids),
        held_out_points=int(sum(t.size for t in truth)),
        seconds=time.perf_counter() - started,
    )


def pick(
    predicted: Mapping[Candidate, Sequence[np.ndarray]],
    truth: Sequence[np.ndarray],
    default: Candidate,
    margin: float,
    num_classes: int,
    images: Sequence[int] | None = None,
) -> tuple[Candidate, tuple[Score, ...]]:
    """The setting to use and every candidate's scores, from held-out ``predicted`` classes per
    image (of ``images``, default all) against ``truth``: the best accuracy (ties: class recall,
    then the candidates' order) among ``default`` and the candidates whose lead over it is
    positive and at least ``margin`` standard errors. Fewer than two images measure no spread,
    so they keep the default."""
    images = range(len(truth)) if images is None else images
    if not images:
        return default, ()
    truth_of = [truth[i] for i in images]
    truth_all = np.concatenate(truth_of)
    counts = np.array([t.size for t in truth_of], float)

    def correct(candidate: Candidate) -> np.ndarray:
        return correct_per_image([predicted[candidate][i] for i in images], truth_of)

    baseline = correct(default)
    scored = []
    for candidate, values in predicted.items():
        result = scores(
            confusion_matrix(np.concatenate([values[i] for i in images]), truth_all, num_classes)
        )
        lead = correct(candidate) - baseline
        scored.append(
            Score(
                candidate,
                result.pa,
                result.mpa,
                lead=float(lead.sum() / counts.sum()),
                lead_se=clustered_standard_error(lead, counts),
            )
        )
    eligible = [
        i
        for i, s in enumerate(scored)
        if s.candidate == default
        or (len(images) >= 2 and s.lead > 0 and s.lead >= margin * s.lead_se)
    ]
    best = max(eligible, key=lambda i: (scored[i].accuracy, scored[i].class_recall, -i))
    return scored[best].candidate, tuple(scored)


def nested_choices(
    predicted: Mapping[Candidate, Sequence[np.ndarray]],
    truth: Sequence[np.ndarray],
    default: Candidate,
    margin: float,
    num_classes: int,
) -> list[Candidate]:
    """For each image, the setting :func:`pick` chooses on the other images (leave one image
    out): scoring each image with it scores the choosing procedure, in which no point both
    chooses and scores, so the winner's luck does not inflate it."""
    images = range(len(truth))
    others = [[k for k in images if k != j] for j in images]
    return [pick(predicted, truth, default, margin, num_classes, rest)[0] for rest in others]
