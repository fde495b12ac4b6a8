"""``unlabelled_rule: auto``: a survey picks its own settings from its own points.

No single setting serves every survey (on EilatMixx the cross-validation picked ``similarity``,
on the Moorea export ``survey`` gained most), and every survey has points of its own to choose
with. :func:`choose_settings` holds out a seeded share of the points of a few sampled images,
propagates each candidate (unlabelled rule x conflict factor, :class:`plas.config.AutoConfig`)
from the rest, and keeps the candidate with the best held-out point accuracy (ties: mean class
recall, then the order the candidates are listed in). Only the points given to it are read:
never a dense mask, never another survey.

Work is shared: the superpixels depend on the conflict factor but not on the unlabelled rule, so
each sampled image is propagated once per factor and every rule re-labels that propagation's
segments (:func:`plas.engine.propagate.segment_classes`, the engine's own rule code).

The same held-out points give the accuracy the survey's masks can expect (:class:`Estimate`).
They measure it at a lower density than the run's (a share of the points is held out), so the
winner is measured twice, from all given points and from half of them, and the accuracy is
extrapolated linearly in log(points per image) from those two densities to the full one:
accuracy grows about linearly in log density over 10-300 points (issue 16's table: 33, 42, 64,
75 mIoU at 10, 25, 100, 300). The slope is taken as no less than 0 (more points do not make masks
worse on average) and the result is capped at 1. The estimate carries the standard error of
the held-out accuracy, with images as clusters: with 10 points per image and 8 images only some
20 points are held out, and the error bar says how far to trust the number.

Cost: ``max_images`` x (len(conflict_factors) + 1) propagations per survey (24 at the defaults)
plus the ``survey`` candidate's point features. Measured (``bench/stage_one_cv.py --auto
--max-side 345``, EilatMixx, each of 3 photo folds a survey of about 16 tiles, one CPU thread on
a shared 2-core machine): 72 s per survey at 10 points per image, 109 s at 25. On those folds
auto scored 28.2 +- 1.8 mIoU at 10 points (3 draws) and 41.7 +- 0.4 at 25 (2 draws), against
32.6 +- 1.4 and 44.3 +- 1.8 for ``similarity``: with 20-50 held-out points per survey the choice
is mostly noise (it picked ``features``, the worst rule there, in 4 of 9 surveys at 10 points),
and the estimate is optimistic (+9.2 and +5.4 points over the pixel accuracy measured on the
dense masks: the winner's held-out score keeps the luck that made it win). Hence ``auto`` is not
the default. On the Moorea export (``--moorea --auto --splits 1``, 21 photos at 690 px, half of
each photo's points given) it chose ``survey`` (the rule issue 16 found best there) on 198
held-out points in 321 s: 71.2 % held-out accuracy against 70.2 for the default and 69.1 for
nearest point, estimated 70.1 +- 4.3; its mean class recall estimate (56.4 against 33.8
measured) counts only the classes a few hundred held-out points hit, and is not to be trusted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from plas.config import MemberConfig, PropagationConfig
from plas.engine.ensemble import vote
from plas.engine.features import (
    FullResolutionFeatures,
    encode,
    inference_encoder,
    processing_size,
    resize_to_processing,
)
from plas.engine.grid import grid_for
from plas.engine.pipeline import propagate
from plas.engine.propagate import segment_classes
from plas.engine.survey import MIN_POINTS, SurveyClassifier, fit_survey_classifier, point_features
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores
from plas.seeds import derive_seed


@dataclass(frozen=True)
class Candidate:
    """One setting a survey may choose: an unlabelled rule and a factor on the conflict weights."""

    rule: str
    conflict_factor: float

    def apply(self, config: PropagationConfig) -> PropagationConfig:
        """``config`` with this setting: the rule, and every member's conflict weight times the
        factor at every density (``density: fixed``), since that is what was measured."""
        engine = config.engine.model_copy(update={"unlabelled_rule": self.rule, "density": "fixed"})
        members, single = (
            tuple(_scaled(m, self.conflict_factor) for m in config.members),
            _scaled(config.single, self.conflict_factor),
        )
        return config.model_copy(update={"engine": engine, "members": members, "single": single})


def _scaled(member: MemberConfig, factor: float) -> MemberConfig:
    return member.model_copy(update={"conflict_weight": member.conflict_weight * factor})


@dataclass(frozen=True)
class Score:
    """A candidate's held-out point accuracy and mean class recall (fractions)."""

    candidate: Candidate
    accuracy: float
    class_recall: float


@dataclass(frozen=True)
class Estimate:
    """Accuracy and mean class recall the survey's masks can expect at ``points_per_image``,
    extrapolated from the winner's scores at ``given_per_image`` and ``thinned_per_image``."""

    points_per_image: float
    given_per_image: float
    thinned_per_image: float
    accuracy_given: float
    recall_given: float
    accuracy_thinned: float
    recall_thinned: float
    accuracy: float
    class_recall: float
    accuracy_se: float  # standard error of accuracy_given, clustered by image


@dataclass(frozen=True)
class AutoChoice:
    """What :func:`choose_settings` chose, every candidate's scores, and the estimate."""

    chosen: Candidate
    scores: tuple[Score, ...]
    estimate: Estimate
    image_ids: tuple[str, ...]
    held_out_points: int
    seconds: float

    def to_json(self) -> dict[str, Any]:
        """Plain JSON values, for mask attributes and the run summary."""
        return {
            "rule": self.chosen.rule,
            "conflict_factor": self.chosen.conflict_factor,
            "images": len(self.image_ids),
            "held_out_points": self.held_out_points,
            "seconds": round(self.seconds, 3),
            "estimate": asdict(self.estimate),
            "candidates": [
                {
                    "rule": s.candidate.rule,
                    "conflict_factor": s.candidate.conflict_factor,
                    "accuracy": s.accuracy,
                    "class_recall": s.class_recall,
                }
                for s in self.scores
            ],
        }


def sample_order(
    image_ids: Sequence[str], point_counts: Sequence[int], seed: int, minimum: int = MIN_POINTS
) -> list[int]:
    """Indices of the images with ``minimum`` points or more, in the order auto samples them: by
    a seeded hash of the image id, so a grown survey keeps most of its sample (the first
    ``AutoConfig.max_images`` that can be read are sampled)."""
    eligible = [i for i, count in enumerate(point_counts) if count >= minimum]
    return sorted(eligible, key=lambda i: derive_seed(seed, f"auto-sample:{image_ids[i]}"))


def hold_out(points: Points, image_id: str, fraction: float, seed: int) -> tuple[Points, Points]:
    """The points given to propagation and those held out (at least one each, for two points
    or more), by a permutation seeded from the image id."""
    count = len(points)
    held = min(max(1, round(fraction * count)), count - 1)
    order = np.random.default_rng(derive_seed(seed, f"auto-hold-out:{image_id}")).permutation(count)
    return _subset(points, order[held:]), _subset(points, order[:held])


def thin(points: Points, image_id: str, seed: int) -> Points:
    """Half of ``points`` (at least one), seeded from the image id: the second, lower density
    of the estimate."""
    keep = max(1, len(points) // 2)
    order = np.random.default_rng(derive_seed(seed, f"auto-thin:{image_id}")).permutation(
        len(points)
    )
    return _subset(points, order[:keep])


def _subset(points: Points, index: np.ndarray) -> Points:
    index = np.sort(index)
    return Points(points.rows[index], points.cols[index], points.classes[index])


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
    splits = [
        hold_out(p, i, auto.held_out_fraction, auto.seed)
        for p, i in zip(points, image_ids, strict=True)
    ]
    given = [g for g, _ in splits]
    truth = np.concatenate([held.classes for _, held in splits])
    classifier = _candidate_classifier(
        images, given, config, num_classes, encoder, device, classifier_points
    )
    candidates = [
        Candidate(rule, factor)
        for rule in auto.rules
        for factor in auto.conflict_factors
        if rule != "survey" or classifier is not None
    ]
    if not candidates:
        raise ValueError("no candidate left: 'survey' alone needs points of two classes")
    predicted: dict[Candidate, list[np.ndarray]] = {c: [] for c in candidates}
    for image, (image_given, held) in zip(images, splits, strict=True):
        for factor in auto.conflict_factors:
            same_factor = [c for c in candidates if c.conflict_factor == factor]
            found = _held_out_predictions(
                image, image_given, held, same_factor, config, encoder, device, classifier
            )
            for candidate, values in found.items():
                predicted[candidate].append(values)
    scored = tuple(_score(c, np.concatenate(predicted[c]), truth, num_classes) for c in candidates)
    best = max(range(len(scored)), key=lambda i: (scored[i].accuracy, scored[i].class_recall, -i))
    winner = scored[best]
    fewer = [thin(g, i, auto.seed) for g, i in zip(given, image_ids, strict=True)]
    thinned = [
        _held_out_predictions(
            image, image_fewer, held, [winner.candidate], config, encoder, device, classifier
        )[winner.candidate]
        for image, image_fewer, (_, held) in zip(images, fewer, splits, strict=True)
    ]
    estimate = extrapolate(
        winner,
        _score(winner.candidate, np.concatenate(thinned), truth, num_classes),
        points_per_image=float(np.mean([len(p) for p in points])),
        given_per_image=float(np.mean([len(g) for g in given])),
        thinned_per_image=float(np.mean([len(f) for f in fewer])),
        accuracy_se=clustered_standard_error(
            predicted[winner.candidate], [held.classes for _, held in splits]
        ),
    )
    return AutoChoice(
        chosen=winner.candidate,
        scores=scored,
        estimate=estimate,
        image_ids=tuple(image_ids),
        held_out_points=int(truth.size),
        seconds=time.perf_counter() - started,
    )


def extrapolate(
    given: Score,
    thinned: Score,
    *,
    points_per_image: float,
    given_per_image: float,
    thinned_per_image: float,
    accuracy_se: float = 0.0,
) -> Estimate:
    """Scores at ``points_per_image`` from those at two lower densities, linear in log(points):
    the slope per log step is at least 0 and the result at most 1 (see the module docstring)."""
    if given_per_image > thinned_per_image:
        reach = math.log(points_per_image / given_per_image) / math.log(
            given_per_image / thinned_per_image
        )
    else:  # one point per image in both: no slope to measure
        reach = 0.0

    def at_full(high: float, low: float) -> float:
        return min(1.0, high + reach * max(0.0, high - low))

    return Estimate(
        points_per_image=points_per_image,
        given_per_image=given_per_image,
        thinned_per_image=thinned_per_image,
        accuracy_given=given.accuracy,
        recall_given=given.class_recall,
        accuracy_thinned=thinned.accuracy,
        recall_thinned=thinned.class_recall,
        accuracy=at_full(given.accuracy, thinned.accuracy),
        class_recall=at_full(given.class_recall, thinned.class_recall),
        accuracy_se=accuracy_se,
    )


def clustered_standard_error(predicted: Sequence[np.ndarray], truth: Sequence[np.ndarray]) -> float:
    """Standard error of the pooled accuracy of per-image ``predicted`` against ``truth``, with
    images as clusters (points of one image are not independent): sqrt(m / (m - 1) *
    sum_i (c_i - p n_i)^2) / N for m images, c_i correct of n_i points, p = sum c / N."""
    correct = np.array([np.sum(p == t) for p, t in zip(predicted, truth, strict=True)], float)
    counts = np.array([t.size for t in truth], float)
    images, total = counts.size, counts.sum()
    if images < 2 or total == 0:
        return 0.0
    share = correct.sum() / total
    return float(np.sqrt(images / (images - 1) * np.sum((correct - share * counts) ** 2)) / total)


def _candidate_classifier(
    images, given, config, num_classes, encoder, device, classifier_points
) -> SurveyClassifier | None:
    """The ``survey`` candidate's classifier, fitted on the given points of the sampled images
    and ``classifier_points`` (never on held-out points); None when not a candidate or the
    points hold one class."""
    if "survey" not in config.auto.rules:
        return None
    features, classes = point_features(images, given, config.engine, encoder, device)
    if classifier_points is not None:
        features = np.concatenate([features, classifier_points[0]])
        classes = np.concatenate([classes, classifier_points[1]])
    try:
        return fit_survey_classifier(features, classes, num_classes)
    except ValueError:
        return None


def _held_out_predictions(
    image: np.ndarray,
    given: Points,
    held: Points,
    candidates: Sequence[Candidate],
    config: PropagationConfig,
    encoder: nn.Module,
    device: str | torch.device,
    classifier: SurveyClassifier | None,
) -> dict[Candidate, np.ndarray]:
    """Each candidate's class at the ``held`` points [P], from one propagation of ``given``
    (candidates of one conflict factor): every rule re-labels the same segments."""
    factor_config = Candidate("similarity", candidates[0].conflict_factor).apply(config)
    result = propagate(image, given, factor_config, device=device, encoder=encoder)
    source = _full_resolution_features(image, config, encoder, device)
    members = factor_config.active_members
    flat = given.rows.astype(np.int64) * image.shape[1] + given.cols
    found = {}
    for candidate in candidates:
        engine = factor_config.engine.model_copy(update={"unlabelled_rule": candidate.rule})
        masks = np.stack([
            segment_classes(segments, flat, given.classes, source, member, engine, classifier)[
                segments
            ]
            for segments, member in zip(result.segments, members, strict=True)
        ])  # fmt: skip
        mask, _ = vote(masks, config.tie_break)
        found[candidate] = mask[held.rows, held.cols]
    return found


def _full_resolution_features(
    image: np.ndarray, config: PropagationConfig, encoder: nn.Module, device: str | torch.device
) -> FullResolutionFeatures:
    """The features the engine's rules read, as :func:`plas.propagate` computes them."""
    device = torch.device(device)
    engine = config.engine
    height, width = image.shape[:2]
    size = processing_size(height, width, engine.max_side)
    pixels = resize_to_processing(torch.from_numpy(np.stack([image])).to(device), size)
    grid = grid_for(*size, engine.num_superpixels)
    features = encode(pixels, grid, inference_encoder(encoder, engine.precision, device), engine)
    return FullResolutionFeatures(features[0], grid, height, width)


def _score(
    candidate: Candidate, predicted: np.ndarray, truth: np.ndarray, num_classes: int
) -> Score:
    result = scores(confusion_matrix(predicted, truth, num_classes))
    return Score(candidate, result.pa, result.mpa)
