"""``unlabelled_rule: auto``: a survey picks its own settings from its own points.

No single setting serves every survey (on EilatMixx the cross-validation picked ``similarity``,
on the Moorea export ``survey`` gained most), and every survey has points of its own to choose
with. :func:`choose_settings` deals each sampled image's points into ``AutoConfig.folds`` seeded
folds and holds each out in turn, propagating every candidate (unlabelled rule x conflict
factor, :class:`plas.config.AutoConfig`) from the image's other points, so every point of the
sample is scored once. Only the points given to it are read: never a dense mask, never another
survey.

The choice keeps the default setting (``default_rule``, ``default_conflict_factor``) unless a
candidate's held-out accuracy leads it by ``switch_margin`` standard errors of the lead (2 by
default): the lead is paired (both settings on the same points) and its error counts images,
not points, as independent. At 10-25 points per image a few dozen held-out points cannot tell
settings a few points apart, and choosing the best score alone picked noise (below).

Work is shared: the superpixels depend on the given points and the conflict factor but not on
the unlabelled rule, so each sampled image is propagated once per fold and factor, and every
rule re-labels that propagation's segments (:func:`plas.engine.propagate.segment_classes`, the
engine's own rule code); the image's features are computed once.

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

Cost: ``max_images`` x (``folds`` x len(conflict_factors) + 2) propagations per survey (80 at
the defaults) plus one feature pass per image and the ``survey`` candidate's classifiers (one
per fold and half).

Measured (``bench/stage_one_cv.py --auto --points 10 --draws 3 --max-side 345``, EilatMixx, each
of 3 photo folds a survey of about 16 tiles, one CPU thread on a shared 2-core machine): 209 s
per survey at 10 points per image (the earlier quarter held out once: 72 s). Auto scored 32.6 +-
1.2 mIoU, as ``similarity`` (32.6 +- 1.4; the earlier auto, best score on a quarter held out
once, 28.2 +- 1.8);
it switched in 2 of 9 surveys, both times to ``survey``. The estimate came out +6.8 +- 7.0
points over the pixel accuracy measured on the dense masks (mean absolute error 7.2; before,
+9.2 and 12.3), with a standard error of 7.2 on 80 held-out points in 8 images: the fair score
at the given density alone is +2.4 off (mean absolute error 4.4), and the density step, measured
between 5 and 7.5 points per image on those 80 points, adds the rest. Per survey the estimate
cannot be closer than its standard error; more sampled images would narrow it. Those figures
are the earlier estimate's (the winner's slope); ``bench/auto_estimate.py`` replays both from one
cache of held-out and dense scores per fold-survey.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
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
from plas.engine.survey import (
    MIN_POINTS,
    SurveyClassifier,
    features_at_points,
    fit_survey_classifier,
)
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
    """A candidate's held-out point accuracy and mean class recall (fractions), and its lead in
    accuracy over the default setting with the lead's standard error (paired on the same points,
    images as clusters: :func:`clustered_standard_error`)."""

    candidate: Candidate
    accuracy: float
    class_recall: float
    lead: float = 0.0
    lead_se: float = 0.0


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


@dataclass(frozen=True)
class AutoChoice:
    """What :func:`choose_settings` chose, the default it kept or replaced, every candidate's
    scores, and the estimate."""

    chosen: Candidate
    default: Candidate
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
            "default_rule": self.default.rule,
            "default_conflict_factor": self.default.conflict_factor,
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
                    "lead": s.lead,
                    "lead_se": s.lead_se,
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


def point_ranks(points: Points, image_id: str, seed: int) -> np.ndarray:
    """Each point's place [P] in a permutation seeded from the image id: a point is in fold
    ``rank % folds`` and in half ``rank % 2``, so folds and halves are as even as they can be."""
    order = np.random.default_rng(derive_seed(seed, f"auto-hold-out:{image_id}")).permutation(
        len(points)
    )
    ranks = np.empty(len(points), np.int64)
    ranks[order] = np.arange(len(points))
    return ranks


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
    ranks = [point_ranks(p, i, auto.seed) for p, i in zip(points, image_ids, strict=True)]
    folds, halves = [r % auto.folds for r in ranks], [r % 2 for r in ranks]
    sources = [full_resolution_features(image, config, encoder, device) for image in images]
    classifiers = split_classifiers(
        sources, points, (folds, halves), config, num_classes, classifier_points
    )
    candidates = [
        Candidate(rule, factor)
        for rule in auto.rules
        for factor in auto.conflict_factors
        if rule != "survey" or classifiers is not None
    ]
    if not candidates:
        raise ValueError("no candidate left: 'survey' alone needs points of two classes")
    default = Candidate(auto.default_rule, auto.default_conflict_factor)
    default = default if default in candidates else candidates[0]
    truth = [p.classes for p in points]

    def held_out(
        groups: list[np.ndarray],
        chosen: list[Candidate],
        split: dict[int, SurveyClassifier] | None,
    ) -> dict[Candidate, list[np.ndarray]]:
        return out_of_fold(images, points, groups, chosen, config, encoder, device, sources, split)

    predicted = held_out(folds, candidates, classifiers and classifiers[0])
    winner, scored = pick(predicted, truth, default, auto.switch_margin, num_classes)
    nested = nested_choices(predicted, truth, default, auto.switch_margin, num_classes)
    thinned = held_out(halves, list(dict.fromkeys(nested)), classifiers and classifiers[1])
    estimate = estimate_accuracy(
        [predicted[c][j] for j, c in enumerate(nested)],
        [thinned[c][j] for j, c in enumerate(nested)],
        truth,
        num_classes,
        points_per_image=float(np.mean([len(p) for p in points])),
        given_per_image=mean_given(folds),
        thinned_per_image=mean_given(halves),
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
    truth_all = np.concatenate([truth[i] for i in images])
    counts = np.array([truth[i].size for i in images], float)

    def correct(candidate: Candidate) -> np.ndarray:
        return np.array([np.sum(predicted[candidate][i] == truth[i]) for i in images], float)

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


def mean_given(groups: Sequence[np.ndarray]) -> float:
    """Points per image given to propagation, averaged over each image's held-out groups: the
    density a held-out score is measured at. Public because ``bench/auto_estimate.py`` replays
    the estimate from cached groups."""
    return float(np.mean([np.mean([np.sum(g != k) for k in np.unique(g)]) for g in groups]))


def split_classifiers(
    sources: Sequence[FullResolutionFeatures],
    points: Sequence[Points],
    splits: Sequence[Sequence[np.ndarray]],
    config: PropagationConfig,
    num_classes: int,
    classifier_points: tuple[np.ndarray, np.ndarray] | None,
) -> list[dict[int, SurveyClassifier]] | None:
    """For each split (a group per point of each image), the ``survey`` candidate's classifier
    per held-out group, fitted on the sampled images' points outside that group and
    ``classifier_points`` (never on the points it is scored on); None when ``survey`` is not a
    candidate or some group's remaining points hold one class. Public because
    ``bench/auto_estimate.py`` records the same held-out predictions as auto."""
    if "survey" not in config.auto.rules:
        return None
    # The sampled images' features, already computed for the rules: a second encoder pass
    # per image gave the same rows.
    features = np.concatenate(
        [
            features_at_points(source.features, source.grid, (source.height, source.width), p)
            for source, p in zip(sources, points, strict=True)
        ]
    ).astype(np.float32)
    classes = np.concatenate([p.classes.astype(np.int64) for p in points])
    if classifier_points is not None:
        extra_features, extra_classes = classifier_points
    else:
        extra_features, extra_classes = features[:0], classes[:0]
    found = []
    for groups in splits:
        flat = np.concatenate(groups)
        by_group = {}
        for group in np.unique(flat):
            keep = flat != group
            try:
                by_group[int(group)] = fit_survey_classifier(
                    np.concatenate([features[keep], extra_features]),
                    np.concatenate([classes[keep], extra_classes]),
                    num_classes,
                )
            except ValueError:
                return None
        found.append(by_group)
    return found


def out_of_fold(
    images: Sequence[np.ndarray],
    points: Sequence[Points],
    groups: Sequence[np.ndarray],
    candidates: Sequence[Candidate],
    config: PropagationConfig,
    encoder: nn.Module,
    device: str | torch.device,
    sources: Sequence[FullResolutionFeatures],
    classifiers: dict[int, SurveyClassifier] | None,
) -> dict[Candidate, list[np.ndarray]]:
    """Each candidate's class at every point of every image [P_i], predicted with the point's
    group held out and the image's other points given: one propagation per image, group and
    conflict factor, which every rule of that factor re-labels. Public because
    ``bench/auto_estimate.py`` records the same held-out predictions as auto."""
    predicted = {c: [np.zeros(len(p), np.int64) for p in points] for c in candidates}
    factors = dict.fromkeys(c.conflict_factor for c in candidates)
    for i, (image, image_points, group) in enumerate(zip(images, points, groups, strict=True)):
        for held_group in np.unique(group):
            held = group == held_group
            given = _subset(image_points, np.flatnonzero(~held))
            out = _subset(image_points, np.flatnonzero(held))
            classifier = None if classifiers is None else classifiers[int(held_group)]
            for factor in factors:
                same = [c for c in candidates if c.conflict_factor == factor]
                found = _held_out_predictions(
                    image, given, out, same, config, encoder, device, classifier, sources[i]
                )
                for candidate, values in found.items():
                    predicted[candidate][i][held] = values
    return predicted


def _held_out_predictions(
    image: np.ndarray,
    given: Points,
    held: Points,
    candidates: Sequence[Candidate],
    config: PropagationConfig,
    encoder: nn.Module,
    device: str | torch.device,
    classifier: SurveyClassifier | None,
    source: FullResolutionFeatures,
) -> dict[Candidate, np.ndarray]:
    """Each candidate's class at the ``held`` points [P], from :func:`candidate_masks` of
    ``given``."""
    masks = candidate_masks(image, given, candidates, config, encoder, device, classifier, source)
    return {candidate: mask[held.rows, held.cols] for candidate, mask in masks.items()}


def candidate_masks(
    image: np.ndarray,
    given: Points,
    candidates: Sequence[Candidate],
    config: PropagationConfig,
    encoder: nn.Module,
    device: str | torch.device,
    classifier: SurveyClassifier | None,
    source: FullResolutionFeatures,
) -> dict[Candidate, np.ndarray]:
    """Each candidate's voted mask [H, W] from one propagation of ``given`` (candidates of one
    conflict factor): every rule re-labels the same segments, reading the image's features
    ``source`` (:func:`full_resolution_features`, computed once per image)."""
    factor_config = Candidate("similarity", candidates[0].conflict_factor).apply(config)
    result = propagate(image, given, factor_config, device=device, encoder=encoder)
    members = factor_config.active_members
    flat = given.rows.astype(np.int64) * image.shape[1] + given.cols
    masks = {}
    for candidate in candidates:
        engine = factor_config.engine.model_copy(update={"unlabelled_rule": candidate.rule})
        member_masks = np.stack([
            segment_classes(segments, flat, given.classes, source, member, engine, classifier)[
                segments
            ]
            for segments, member in zip(result.segments, members, strict=True)
        ])  # fmt: skip
        masks[candidate], _ = vote(member_masks, config.tie_break)
    return masks


def full_resolution_features(
    image: np.ndarray, config: PropagationConfig, encoder: nn.Module, device: str | torch.device
) -> FullResolutionFeatures:
    """The features the engine's rules read, as :func:`plas.propagate` computes them, once per
    image for every fold, half and candidate. Public because ``bench/auto_estimate.py`` records
    the same held-out predictions as auto."""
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
