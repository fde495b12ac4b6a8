"""Point labels into segments: a segment with points takes their majority class; one without
takes a class by ``EngineConfig.unlabelled_rule``, or the configured fallback class.

- ``similarity`` (default): the class of the most similar labelled segment by the method's own
  membership kernel on the mean of F = [X, T] per segment, -|X_a - X_b|^2 / (2 sx^2) -
  |T_a - T_b|^2 / (2 st^2) with the member's bandwidths. On EilatMixx (690x460, 300 points) it
  scores the ensemble ~2 mIoU above ``features``: a segment takes its class from a similar
  segment nearby rather than from a similar one across the image.
- ``features``: the nearest labelled segment by T alone (Euclidean), as the authors' code does.
- ``graph``: harmonic label propagation (Zhu, Ghahramani and Lafferty 2003) over the graph of
  touching segments, each edge weighted by its border length times the kernel's feature term
  between the two segments' mean T: a segment takes the class a random walk through similar neighbours reaches first,
  so a strong boundary is not crossed to reach a similar segment beyond it. Parts of the graph
  that no labelled segment reaches fall back to ``similarity``.
- ``survey``: the same kernel's weights over the labelled segments, summed per class, combined
  with a classifier fitted on every labelled point of the survey (:mod:`plas.engine.survey`), so
  a segment of a class that no point of its image hit can still be named.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from plas.config import EngineConfig, MemberConfig
from plas.engine.assign import segment_borders
from plas.engine.classifier import SurveyClassifier
from plas.engine.features import FullResolutionFeatures
from plas.labels import IGNORE

BAND_BYTES = 1 << 20  # features added per band: they stay in L2 while every member reads them


def segment_means(
    segments: torch.Tensor, count: int, source: FullResolutionFeatures
) -> torch.Tensor:
    """Mean feature T of every segment: float [S, C_T], from flat ``segments [H * W]``.

    After ``max_side`` each full-resolution pixel counts with the feature of its nearest
    processing-resolution pixel (exact means would upsample every feature again, per member,
    only to choose which labelled segment is most similar).
    """
    return _means_of_members([segments], [count], source)[0]


def member_segment_means(
    segments: Sequence[np.ndarray], source: FullResolutionFeatures
) -> list[torch.Tensor]:
    """:func:`segment_means` of each member's segments [H, W] (ids 0..S-1) of one image,
    reading the features once: what every unlabelled rule compares, so a caller that labels the
    same segments several times (the members, or auto's rules) computes them once.

    At full resolution on a CPU the sums run a band of pixels at a time, every member adding the
    band while it is in cache: the same sums in the same order as one pass per member, which
    read the [H * W, C_T] table once per member (three members at 690x460, one thread of an
    Intel Xeon Ice Lake: 33 ms against 46).
    """
    device = source.features.device
    flat = [torch.from_numpy(s.ravel().astype(np.int64)).to(device) for s in segments]
    return _means_of_members(flat, [int(s.max()) + 1 for s in segments], source)


def _means_of_members(
    segments: Sequence[torch.Tensor], counts: Sequence[int], source: FullResolutionFeatures
) -> list[torch.Tensor]:
    """Segment means of flat ``segments [H * W]`` with ``counts`` ids each (see above)."""
    features = source.features  # [n, C_T] at the processing resolution
    channels, device = features.shape[1], features.device
    sums = [torch.zeros(count, channels, device=device) for count in counts]
    if source.same_size:
        band = max(1, BAND_BYTES // features[:1].nbytes) if device.type == "cpu" else len(features)
        for start in range(0, features.shape[0], band):
            rows = features[start : start + band]
            for total, member in zip(sums, segments, strict=True):
                total.index_add_(0, member[start : start + band], rows)
    else:
        nearest = (source.nearest_rows[:, None] * source.grid.width + source.nearest_cols).ravel()
        for total, member in zip(sums, segments, strict=True):
            pairs, repeats = torch.unique(member * features.shape[0] + nearest, return_counts=True)
            total.index_add_(
                0,
                pairs // features.shape[0],
                features[pairs % features.shape[0]] * repeats[:, None],
            )
    return [
        total / torch.bincount(member, minlength=count).clamp_min(1)[:, None]
        for total, member, count in zip(sums, segments, counts, strict=True)
    ]


def segment_centroids(
    segments: torch.Tensor, count: int, source: FullResolutionFeatures
) -> torch.Tensor:
    """Mean X, Y of every segment in superpixel-cell units (as the centres' X, Y): [S, 2]."""
    x = source.x.repeat(source.height)  # [H * W], row-major
    y = source.y.repeat_interleave(source.width)
    sizes = torch.bincount(segments, minlength=count).clamp_min(1)
    sums = torch.stack(
        (
            torch.bincount(segments, weights=x, minlength=count),
            torch.bincount(segments, weights=y, minlength=count),
        ),
        dim=1,
    )
    return (sums / sizes[:, None]).float()


def segment_classes(
    segments: np.ndarray,
    point_pixels: np.ndarray,
    point_classes: np.ndarray,
    source: FullResolutionFeatures,
    member: MemberConfig,
    engine: EngineConfig,
    survey_classifier: SurveyClassifier | None = None,
    survey_source: FullResolutionFeatures | None = None,
    means: torch.Tensor | None = None,
) -> np.ndarray:
    """Class of every segment, uint8 [S] (255 where no point exists in the image at all).

    Majority ties inside a segment go to the lowest class index. Segments without points follow
    ``engine.fallback_class`` when set, else ``engine.unlabelled_rule`` with the member's
    bandwidths (see the module docstring). ``survey_source``: the features the survey classifier
    reads, pooled per segment (:func:`plas.engine.survey.survey_source`; None: ``source``'s T).
    ``means``: :func:`segment_means` of ``segments`` when the caller has them
    (:func:`member_segment_means`).
    """
    flat = segments.ravel()
    count = int(flat.max()) + 1
    fallback_class = engine.fallback_class
    if point_pixels.size == 0:
        fill = IGNORE if fallback_class is None else fallback_class
        return np.full(count, fill, dtype=np.uint8)
    num_classes = int(point_classes.max()) + 1
    votes = np.bincount(
        flat[point_pixels].astype(np.int64) * num_classes + point_classes,
        minlength=count * num_classes,
    ).reshape(count, num_classes)
    labelled = votes.sum(axis=1) > 0
    classes = votes.argmax(axis=1).astype(np.uint8)
    if labelled.all():
        return classes
    if fallback_class is not None:
        classes[~labelled] = fallback_class
        return classes
    device = source.features.device
    flat_segments = torch.from_numpy(flat.astype(np.int64)).to(device)
    if means is None:
        means = segment_means(flat_segments, count, source)  # [S, C_T]
    labelled_ids = torch.from_numpy(np.flatnonzero(labelled)).to(device)
    unlabelled_ids = torch.from_numpy(np.flatnonzero(~labelled)).to(device)
    if engine.unlabelled_rule == "features":
        nearest = torch.cdist(means[unlabelled_ids], means[labelled_ids]).argmin(dim=1)
        classes[~labelled] = classes[labelled_ids[nearest].cpu().numpy()]
        return classes
    scaled = torch.cat(
        (
            segment_centroids(flat_segments, count, source) / member.sigma_xy,
            means / member.sigma_feature,
        ),
        dim=1,
    )  # [S, 2 + C_T]: -|a - b|^2 / 2 here is the membership kernel's exponent
    distance = torch.cdist(scaled[unlabelled_ids], scaled[labelled_ids])  # [U, L]
    if engine.unlabelled_rule in ("similarity", "graph"):
        nearest = classes[labelled_ids[distance.argmin(dim=1)].cpu().numpy()]
    if engine.unlabelled_rule == "similarity":
        classes[~labelled] = nearest
        return classes
    if engine.unlabelled_rule == "graph":
        features = scaled[:, 2:].double().cpu().numpy()  # T / st: position is in the graph
        classes[~labelled] = _graph_classes(segments, labelled, classes, features, nearest)
        return classes
    assert survey_classifier is not None, "checked by plas.propagate"
    if survey_source is not None:
        means = segment_means(flat_segments, count, survey_source)
    evidence = _survey_evidence(
        distance,
        classes[labelled_ids.cpu().numpy()],
        means[unlabelled_ids],
        engine,
        survey_classifier,
    )
    classes[~labelled] = evidence.argmax(dim=1).cpu().numpy().astype(np.uint8)
    return classes


def _graph_classes(
    segments: np.ndarray,
    labelled: np.ndarray,
    classes: np.ndarray,
    features: np.ndarray,
    similarity_classes: np.ndarray,
) -> np.ndarray:
    """Class of every unlabelled segment by the harmonic solution on the segment graph: uint8 [U].

    Edge weight between touching segments a, b: border length x exp(-|t_a - t_b|^2 / 2) on
    their mean features scaled by the member's bandwidth (``features [S, C_T]``, T / st; where
    they lie is in the graph itself). The unlabelled nodes' class probabilities P
    solve L_UU P = W_UL Y_L (L the graph Laplacian, Y one-hot classes of the labelled nodes): the
    chance that a random walk from the segment meets each class first. An unlabelled component
    with no labelled neighbour anywhere keeps ``similarity_classes`` (the similarity rule's
    answer for each unlabelled segment, [U]).
    """
    count = labelled.size
    source, target, border = segment_borders(segments)
    weight = border * np.exp(-0.5 * np.square(features[source] - features[target]).sum(axis=1))
    keep = weight > 0
    graph = coo_matrix((weight[keep], (source[keep], target[keep])), shape=(count, count)).tocsr()
    _, component = connected_components(graph, directed=False)
    solved = np.isin(component, component[labelled]) & ~labelled
    result = similarity_classes.copy()
    if solved.any():
        dense = graph.toarray()
        num_classes = int(classes[labelled].max()) + 1
        one_hot = np.zeros((int(labelled.sum()), num_classes))
        one_hot[np.arange(one_hot.shape[0]), classes[labelled]] = 1
        laplacian = np.diag(dense[solved].sum(axis=1)) - dense[np.ix_(solved, solved)]
        probabilities = np.linalg.solve(laplacian, dense[np.ix_(solved, labelled)] @ one_hot)
        result[solved[~labelled]] = probabilities.argmax(axis=1)
    return result.astype(np.uint8)


def _survey_evidence(
    distance: torch.Tensor,
    labelled_classes: np.ndarray,
    unlabelled_means: torch.Tensor,
    engine: EngineConfig,
    classifier: SurveyClassifier,
) -> torch.Tensor:
    """log p_image(c) + w log p_survey(c) per unlabelled segment, [U, num_classes].

    p_image: the labelled segments' kernel weights exp(-d^2 / 2), summed per class and
    normalised, raised to ``survey_floor`` for classes the image's points never hit.
    p_survey: the survey classifier on the segment's mean feature (T, or the survey source's).
    """
    num_classes = max(classifier.num_classes, int(labelled_classes.max()) + 1)
    exponent = -0.5 * distance.square()
    kernel = torch.exp(exponent - exponent.amax(dim=1, keepdim=True))  # [U, L]
    owner = torch.as_tensor(labelled_classes.astype(np.int64), device=distance.device)
    in_image = torch.zeros(distance.shape[0], num_classes, device=distance.device)
    in_image.index_add_(1, owner, kernel)
    in_image = in_image / in_image.sum(dim=1, keepdim=True)
    survey = torch.zeros_like(in_image)
    survey[:, : classifier.num_classes] = classifier.probabilities(unlabelled_means)
    return torch.log(in_image.clamp_min(engine.survey_floor)) + engine.survey_weight * torch.log(
        survey.clamp_min(1e-9)
    )
