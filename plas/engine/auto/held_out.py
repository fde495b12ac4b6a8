"""The held-out propagation that the choice (:mod:`plas.engine.auto.choice`) and the estimate
(:mod:`plas.engine.auto.estimate`) share, and that ``bench/auto_estimate.py`` replays.

Each image's points are dealt by a seeded rank (:func:`point_ranks`) into ``AutoConfig.folds``
folds, each held out in turn; the choice and the estimate read the same held-out predictions.
Work is shared: the superpixels depend on the given points and the conflict factor but not on
the unlabelled rule, so each sampled image is propagated once per fold and factor, and every
rule re-labels that propagation's segments (:func:`plas.engine.propagate.segment_classes`, the
engine's own rule code); the image's features are computed once.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from plas.config import AutoConfig, PropagationConfig
from plas.engine.auto.candidates import Candidate
from plas.engine.classifier import SurveyClassifier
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
from plas.engine.propagate import member_segment_means, segment_classes
from plas.engine.survey import features_at_points, fit_survey_classifier, survey_regularisation
from plas.labels.points import Points
from plas.seeds import derive_seed


def point_ranks(points: Points, image_id: str, seed: int) -> np.ndarray:
    """Each point's place [P] in a permutation seeded from the image id: a point is in fold
    ``rank % folds``, so the folds are as even as they can be."""
    order = np.random.default_rng(derive_seed(seed, f"auto-hold-out:{image_id}")).permutation(
        len(points)
    )
    ranks = np.empty(len(points), np.int64)
    ranks[order] = np.arange(len(points))
    return ranks


def hold_out_groups(
    points: Sequence[Points], image_ids: Sequence[str], auto: AutoConfig
) -> list[np.ndarray]:
    """Each image's fold (of ``auto.folds``) of every point [P_i], from :func:`point_ranks`: the
    groups auto holds out in turn, for auto and for ``bench/auto_estimate.py``, which records the
    same held-out predictions."""
    return [
        point_ranks(p, i, auto.seed) % auto.folds for p, i in zip(points, image_ids, strict=True)
    ]


def _subset(points: Points, index: np.ndarray) -> Points:
    index = np.sort(index)
    return Points(points.rows[index], points.cols[index], points.classes[index])


def mean_given(groups: Sequence[np.ndarray]) -> float:
    """Points per image given to propagation, averaged over each image's held-out groups: the
    density a held-out score is measured at. Public because ``bench/auto_estimate.py`` replays
    the estimate from cached groups."""
    return float(np.mean([np.mean([np.sum(g != k) for k in np.unique(g)]) for g in groups]))


def split_classifiers(
    sources: Sequence[FullResolutionFeatures],
    points: Sequence[Points],
    groups: Sequence[np.ndarray],
    config: PropagationConfig,
    num_classes: int,
    classifier_points: tuple[np.ndarray, np.ndarray] | None,
    survey_sources: Sequence[FullResolutionFeatures | None] | None = None,
) -> dict[int, SurveyClassifier] | None:
    """The ``survey`` candidate's classifier per held-out group (``groups``: a group per point of
    each image), fitted on the sampled images' points outside that group and
    ``classifier_points`` (never on the points it is scored on); None when ``survey`` is not a
    candidate or some group's remaining points hold one class. ``survey_sources``: per image,
    the classifier's own features where they are not ``sources``' T
    (:func:`plas.engine.survey.survey_source`). Public because ``bench/auto_estimate.py``
    records the same held-out predictions as auto."""
    if "survey" not in config.auto.rules:
        return None
    # The sampled images' features, already computed for the rules: a second encoder pass
    # per image gave the same rows.
    readers = _survey_readers(sources, survey_sources)
    features = np.concatenate(
        [
            features_at_points(source.features, source.grid, (source.height, source.width), p)
            for source, p in zip(readers, points, strict=True)
        ]
    ).astype(np.float32)
    classes = np.concatenate([p.classes.astype(np.int64) for p in points])
    if classifier_points is not None:
        extra_features, extra_classes = classifier_points
    else:
        extra_features, extra_classes = features[:0], classes[:0]
    flat = np.concatenate(groups)
    found = {}
    for group in np.unique(flat):
        keep = flat != group
        try:
            found[int(group)] = fit_survey_classifier(
                np.concatenate([features[keep], extra_features]),
                np.concatenate([classes[keep], extra_classes]),
                num_classes,
                survey_regularisation(config.engine),
            )
        except ValueError:
            return None
    return found


def _survey_readers(
    sources: Sequence[FullResolutionFeatures],
    survey_sources: Sequence[FullResolutionFeatures | None] | None,
) -> list[FullResolutionFeatures]:
    """Per image, the features the survey classifier reads: its own where given, else T."""
    if survey_sources is None:
        return list(sources)
    return [s if own is None else own for s, own in zip(sources, survey_sources, strict=True)]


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
    survey_sources: Sequence[FullResolutionFeatures | None] | None = None,
) -> dict[Candidate, list[np.ndarray]]:
    """Each candidate's class at every point of every image [P_i], predicted with the point's
    group held out and the image's other points given: one propagation per image, group and
    conflict factor, which every rule of that factor re-labels (``survey_sources``: as
    :func:`split_classifiers`'). Public because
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
                    image, given, out, same, config, encoder, device, classifier, sources[i],
                    None if survey_sources is None else survey_sources[i],
                )  # fmt: skip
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
    survey_source: FullResolutionFeatures | None,
) -> dict[Candidate, np.ndarray]:
    """Each candidate's class at the ``held`` points [P], from :func:`candidate_masks` of
    ``given``."""
    masks = candidate_masks(
        image, given, candidates, config, encoder, device, classifier, source, survey_source
    )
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
    survey_source: FullResolutionFeatures | None = None,
) -> dict[Candidate, np.ndarray]:
    """Each candidate's voted mask [H, W] from one propagation of ``given`` (candidates of one
    conflict factor): every rule re-labels the same segments, reading the image's features
    ``source`` (:func:`full_resolution_features`, computed once per image; ``survey_source``:
    the survey classifier's own, :func:`plas.engine.survey.survey_source`)."""
    factor_config = Candidate("similarity", candidates[0].conflict_factor).apply(config)
    result = propagate(image, given, factor_config, device=device, encoder=encoder)
    members = factor_config.active_members
    flat = given.rows.astype(np.int64) * image.shape[1] + given.cols
    means = member_segment_means(result.segments, source)  # the same for every rule
    masks = {}
    for candidate in candidates:
        engine = factor_config.engine.model_copy(update={"unlabelled_rule": candidate.rule})
        member_masks = np.stack([
            segment_classes(
                segments, flat, given.classes, source, member, engine, classifier, survey_source,
                member_means,
            )[segments]
            for segments, member, member_means in zip(result.segments, members, means, strict=True)
        ])  # fmt: skip
        masks[candidate], _ = vote(member_masks, config.tie_break)
    return masks


def full_resolution_features(
    image: np.ndarray, config: PropagationConfig, encoder: nn.Module, device: str | torch.device
) -> FullResolutionFeatures:
    """The features the engine's rules read, as :func:`plas.propagate` computes them, once per
    image for every fold and candidate. Public because ``bench/auto_estimate.py`` records
    the same held-out predictions as auto."""
    device = torch.device(device)
    engine = config.engine
    height, width = image.shape[:2]
    size = processing_size(height, width, engine.max_side)
    pixels = resize_to_processing(torch.from_numpy(np.stack([image])).to(device), size)
    grid = grid_for(*size, engine.num_superpixels)
    features = encode(pixels, grid, inference_encoder(encoder, engine.precision, device), engine)
    return FullResolutionFeatures(features[0], grid, height, width)
