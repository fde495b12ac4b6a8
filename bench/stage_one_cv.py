"""Stage One under photo-level cross-validation: baselines and PLAS variants at 10-300 points.

EilatMixx tiles at half resolution (690x460); the 12 source photos are split into ``--folds``
folds (tiles of one photo never on both sides). Points are drawn from each tile's mask, ``--draws``
times per count, and every method gets the same points. A PLAS setting that is tuned (the conflict
factor of the density schedule, the unlabelled rule) is chosen, for each held-out fold, by the
mean mIoU over draws on the other folds at that count, and scored on the held-out fold; the
table pools every tile's confusion matrix (each from its own fold's choice) per draw and prints
mean +- std of mIoU over draws. Rows:

- baselines (``nearest``, ``random-walker``, ``feature-xy-nn``, ``coralseg``,
  ``fast-multilevel``);
- ``plas fixed``: today's ensemble (conflict factor 1, similarity rule), and ``plas <rule>``
  with each other unlabelled rule;
- ``plas density (cv)``: the conflict factor chosen per fold from ``--factors``;
- ``plas density+rule (cv)``: factor and unlabelled rule chosen per fold;
- ``plas shipped``: the schedule in plas/engine/density.py with the default rule (fitted on all
  folds, so it is not an honest estimate; the cv rows are);
- ``plas auto`` (``--auto``): each fold is a survey that chooses its rule and conflict factor
  on held-out points of its own (``unlabelled_rule: auto``, plas.engine.auto; it never sees a
  dense mask, so it needs no other fold), with its estimated accuracy against the measured one.

A second table gives the IoU of the ``RAREST`` rarest classes (by pixels over all tiles) per
row, so that a mean that rises while a rare class is erased shows.

Confusion matrices are cached per (method, count) under ``--cache``, in a folder named by the
points drawn and the code version (an edit to plas/ starts a fresh cache), so a rerun (or a run
with more methods) computes only what is missing. ``--moorea`` adds the held-out point table on
the Moorea CoralNet export (half of each image's points in, the other half scored, two splits).

    python bench/stage_one_cv.py                         # the full table (long: about an hour)
    python bench/stage_one_cv.py --points 10 --draws 2 --limit 8   # smoke test
    python bench/stage_one_cv.py --auto --points 10,25 --draws 3   # auto against plas fixed
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plas.baselines.feature_nn import feature_space, nearest_in_space
from plas.baselines.multilevel import (
    MultilevelConfig,
    level_counts,
    superpixel_levels,
    vote_on_levels,
)
from plas.baselines.registry import MethodRegistry
from plas.cache_keys import stable_hash
from plas.config import AutoConfig, PropagationConfig
from plas.engine.auto.choice import choose_settings, sample_order
from plas.engine.context_features import context_features
from plas.engine.density import conflict_scale
from plas.engine.ensemble import vote
from plas.engine.features import FullResolutionFeatures, build_encoder, pixel_features
from plas.engine.grid import grid_for
from plas.engine.pipeline import propagate
from plas.engine.propagate import member_segment_means, segment_classes
from plas.engine.survey import (
    features_at_points,
    fit_survey_classifier,
    point_features,
    survey_regularisation,
    survey_source,
)
from plas.images import read_image
from plas.labels.labelset import read_labelset
from plas.labels.masks import read_index_mask, sample_points
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores
from plas.report.benchmark import downscale_pair
from plas.version import code_version

REPO_ROOT = Path(__file__).resolve().parents[1]
PHOTO_PREFIX = 10  # tiles of one EilatMixx photo share their first 10 characters
BASELINES = ("nearest", "random-walker", "feature-xy-nn", "coralseg", "fast-multilevel")
RULES = {
    "similarity": {"unlabelled_rule": "similarity"},
    "features": {"unlabelled_rule": "features"},
    "graph": {"unlabelled_rule": "graph"},
    "survey": {"unlabelled_rule": "survey"},
    "survey-imagenet": {"unlabelled_rule": "survey", "survey_features": "imagenet"},
    # the ImageNet classifier is stronger than the one survey_weight was set for: heavier too
    **{
        f"survey-imagenet w={w:g}": {
            "unlabelled_rule": "survey",
            "survey_features": "imagenet",
            "survey_weight": w,
        }
        for w in (1.0, 2.0)
    },
}
RAREST = 2  # classes in the rare-class table


@dataclass(frozen=True)
class Tile:
    name: str
    image: np.ndarray
    mask: np.ndarray

    @property
    def photo(self) -> str:
        return self.name[:PHOTO_PREFIX]

    def confusion(self, mask: np.ndarray, num_classes: int) -> np.ndarray:
        """The confusion matrix of a propagated ``mask`` against this tile's dense mask."""
        return confusion_matrix(mask, self.mask, num_classes)


def load_tiles(folder: Path, max_side: int, limit: int | None) -> list[Tile]:
    names = sorted(p.name for p in (folder / "images").iterdir() if p.suffix.lower() == ".png")
    tiles = []
    for name in names[:limit]:
        image, mask = downscale_pair(
            read_image(folder / "images" / name),
            read_index_mask(folder / "labels" / name),
            max_side,
        )
        tiles.append(Tile(name, image, mask))
    return tiles


def photo_folds(tiles: Sequence[Tile], folds: int) -> dict[str, int]:
    """Fold of every source photo: photos in name order, dealt round-robin after a seeded
    shuffle, so each fold holds whole photos."""
    photos = sorted({tile.photo for tile in tiles})
    order = np.random.default_rng(0).permutation(len(photos))
    return {photos[p]: i % folds for i, p in enumerate(order)}


def draw_points(tile: Tile, count: int, draw: int) -> Points:
    digest = hashlib.sha256(f"stage-one-cv:{draw}:{tile.name}:{count}".encode()).digest()
    return sample_points(tile.mask, count, seed=int.from_bytes(digest[:4], "little"))


class Cache:
    """Confusion matrices per (method, count), one .npz each, keyed ``tile|draw``."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.loaded: dict[tuple[str, int], dict[str, np.ndarray]] = {}

    def table(self, method: str, count: int) -> dict[str, np.ndarray]:
        key = (method, count)
        if key not in self.loaded:
            path = self._path(method, count)
            self.loaded[key] = dict(np.load(path)) if path.exists() else {}
        return self.loaded[key]

    def has(self, method: str, count: int, tile: str, draw: int) -> bool:
        return f"{tile}|{draw}" in self.table(method, count)

    def put(self, method: str, count: int, tile: str, draw: int, matrix: np.ndarray) -> None:
        self.table(method, count)[f"{tile}|{draw}"] = matrix

    def save(self) -> None:
        for (method, count), table in self.loaded.items():
            if table:
                np.savez(self._path(method, count), **table)

    def _path(self, method: str, count: int) -> Path:
        return self.folder / f"{method.replace(' ', '_')}@{count}.npz"


def plas_method(factor: float, rule: str, trained: str | None = None) -> str:
    """Cache name of PLAS at a conflict factor and rule, on the random-init encoder or on the
    per-fold encoder trained on ``trained`` labels ("dense" or "points")."""
    encoder = "" if trained is None else f"encoder-{trained} "
    return f"plas {encoder}f={factor:g} {rule}"


def run_plas(
    tiles: Sequence[Tile],
    counts: Sequence[int],
    draws: int,
    factors: Sequence[float],
    cache: Cache,
    num_classes: int,
    log: Callable[[str], None],
    tune_below: int,
    trained: tuple[str, str] | None = None,
    survey: Sequence[Tile] | None = None,
) -> None:
    """Every (factor, rule) PLAS variant (factors other than 1 only below ``tune_below``
    points); one propagation per factor, rules re-scored on its
    segments (the rule does not change the superpixels). ``trained``: (labels, weights) of a
    trained encoder to use instead of the random-init one; ``survey``: the tiles whose points
    the survey classifiers learn from (default: ``tiles``)."""
    base = PropagationConfig()
    engine = base.engine.model_copy(update={"density": "fixed"})
    labels = None
    if trained is not None:
        labels, weights = trained
        engine = engine.model_copy(update={"weights": weights})
    encoder = build_encoder(engine)
    for count in counts:
        classifiers = {
            kind: _survey_classifiers(
                survey or tiles, count, draws, engine.model_copy(update={"survey_features": kind}),
                encoder, num_classes,
            )
            for kind in ("engine", "imagenet")
        }  # fmt: skip
        for factor in factors if count < tune_below else [1.0]:
            members = tuple(
                m.model_copy(update={"conflict_weight": m.conflict_weight * factor})
                for m in base.members
            )
            config = base.model_copy(update={"engine": engine, "members": members})
            started = time.perf_counter()
            for tile in tiles:
                todo = [
                    d for d in range(draws)
                    if not all(cache.has(plas_method(factor, r, labels), count, tile.name, d) for r in RULES)
                ]  # fmt: skip
                if not todo:
                    continue
                width = tile.mask.shape[1]
                source = _engine_source(tile, encoder, engine)
                context = context_features(tile.image, engine.max_side)
                for draw in todo:
                    points = draw_points(tile, count, draw)
                    result = propagate(tile.image, points, config, encoder=encoder)
                    flat = points.rows.astype(np.int64) * width + points.cols
                    means = member_segment_means(result.segments, source)
                    for rule, update in RULES.items():
                        rule_engine = engine.model_copy(update=update)
                        kind = rule_engine.survey_features
                        masks = np.stack([
                            segment_classes(
                                segments, flat, points.classes, source, member, rule_engine,
                                classifiers[kind][draw], context if kind == "imagenet" else None,
                                member_means,
                            )[segments]
                            for segments, member, member_means in zip(
                                result.segments, members, means, strict=True
                            )
                        ])  # fmt: skip
                        mask, _ = vote(masks, base.tie_break)
                        matrix = tile.confusion(mask, num_classes)
                        cache.put(plas_method(factor, rule, labels), count, tile.name, draw, matrix)
            cache.save()
            log(
                f"plas {labels or ''} factor {factor:g} @ {count}: {time.perf_counter() - started:.0f} s"
            )


def _engine_source(tile, encoder, engine) -> FullResolutionFeatures:
    """The engine's feature T of every pixel of the tile, as the rules read it."""
    features = pixel_features(tile.image, encoder, engine, "cpu")  # [C_T, H, W]
    height, width = tile.mask.shape
    return FullResolutionFeatures(
        features.reshape(features.shape[0], -1).T.contiguous(),
        grid_for(height, width, engine.num_superpixels), height, width,
    )  # fmt: skip


def _survey_classifiers(tiles, count, draws, engine, encoder, num_classes):
    """Per draw, the survey classifier fitted on every tile's drawn points (the survey's input),
    on ``engine.survey_features``."""
    rows: dict[int, list[np.ndarray]] = defaultdict(list)
    labels: dict[int, list[np.ndarray]] = defaultdict(list)
    for tile in tiles:
        reader = survey_source(tile.image, engine) or _engine_source(tile, encoder, engine)
        for draw in range(draws):
            points = draw_points(tile, count, draw)
            rows[draw].append(
                features_at_points(reader.features, reader.grid, tile.mask.shape, points)
            )
            labels[draw].append(points.classes.astype(np.int64))
    return {
        draw: fit_survey_classifier(
            np.concatenate(rows[draw]),
            np.concatenate(labels[draw]),
            num_classes,
            survey_regularisation(engine),
        )  # fmt: skip
        for draw in range(draws)
    }


def run_baselines(
    tiles: Sequence[Tile],
    counts: Sequence[int],
    draws: int,
    methods: Sequence[str],
    cache: Cache,
    num_classes: int,
    log: Callable[[str], None],
) -> None:
    """Each baseline through its library parts, with the work that depends on the image alone
    (the feature space, the SLIC levels of a count) done once per tile for all draws."""
    engine = PropagationConfig().engine
    encoder = build_encoder(engine)
    registry = MethodRegistry(encoder=encoder)
    multilevel = MultilevelConfig()
    for count in counts:
        started = time.perf_counter()
        for tile in tiles:
            todo = {
                m: [d for d in range(draws) if not cache.has(m, count, tile.name, d)]
                for m in methods
            }
            if not any(todo.values()):
                continue
            if todo.get("feature-xy-nn"):
                space = feature_space(
                    tile.image, encoder=encoder, config=engine,
                    position_weight=registry.position_weight, bandwidths=registry.propagation.single,
                )  # fmt: skip
            if todo.get("coralseg") or todo.get("fast-multilevel"):
                levels = superpixel_levels(tile.image, level_counts(count, multilevel), multilevel)
            for method, pending in todo.items():
                for draw in pending:
                    points = draw_points(tile, count, draw)
                    if method in ("coralseg", "fast-multilevel"):
                        combine = "join" if method == "coralseg" else "mode"
                        mask = vote_on_levels(levels, points, tile.mask.shape, combine).mask
                    elif method == "feature-xy-nn":
                        mask = nearest_in_space(space, points, tile.mask.shape).mask
                    else:
                        mask = registry.method(method)([tile.image], [points])[0].mask
                    cache.put(method, count, tile.name, draw, tile.confusion(mask, num_classes))
        cache.save()
        log(f"baselines @ {count}: {time.perf_counter() - started:.0f} s")


ENCODER_POINTS = 100  # the points-only encoder learns from this many points per training tile


def run_trained_encoders(
    tiles: Sequence[Tile],
    folds: dict[str, int],
    counts: Sequence[int],
    draws: int,
    cache: Cache,
    num_classes: int,
    log: Callable[[str], None],
    overrides: Mapping[str, float] | None = None,
    dense_counts: Sequence[int] | None = None,
    objectives: Sequence[str] = ("dense", "points"),
    factors: Sequence[float] = (1.0,),
    tune_below: int = 0,
    only_folds: Sequence[int] = (),
) -> None:
    """Per held-out fold (``only_folds`` when given: separate processes can train folds side
    by side, each with its own cache), an encoder trained on the other folds' dense masks and
    one trained on their points only (``ENCODER_POINTS`` per tile, draw 0), each of
    ``objectives``, then every PLAS variant of :func:`run_plas` with it on the fold at
    ``counts`` (the dense encoder at ``dense_counts`` when given), its survey classifiers fitted
    on every tile's points on the trained features. A trained encoder is cached by its card, so
    a rerun only scores."""
    from plas.config import EncoderTrainConfig
    from plas.encoder.data import EncoderSample
    from plas.encoder.train import fit_encoder

    for fold in sorted(set(folds.values()) & set(only_folds or folds.values())):
        train = [t for t in tiles if folds[t.photo] != fold]
        test = [t for t in tiles if folds[t.photo] == fold]
        for labels in objectives:
            label_counts = dense_counts if labels == "dense" and dense_counts else counts
            if not label_counts:
                continue
            samples = [
                EncoderSample(t.image, t.mask if labels == "dense" else draw_points(t, ENCODER_POINTS, 0), t.name)
                for t in train
            ]  # fmt: skip
            started = time.perf_counter()
            trained = fit_encoder(
                samples, EncoderTrainConfig(labels=labels, scale=1.0, **(overrides or {})),
                out_dir=cache.folder / "encoders" / f"fold{fold}-{labels}", progress=log,
            )  # fmt: skip
            log(f"encoder fold {fold} {labels}: {time.perf_counter() - started:.0f} s")
            run_plas(
                test, label_counts, draws, factors, cache, num_classes, log, tune_below,
                trained=(labels, trained.weights), survey=tiles,
            )  # fmt: skip


def _encoder_overrides(args: argparse.Namespace) -> dict[str, float]:
    """The EncoderTrainConfig fields the command line set (the others keep their defaults)."""
    given = {
        "iterations": args.encoder_iterations,
        "learning_rate": args.encoder_learning_rate,
        "crop_size": args.encoder_crop_size,
    }
    return {name: value for name, value in given.items() if value is not None}


AUTO = "plas auto"


def run_auto(
    tiles: Sequence[Tile],
    folds: dict[str, int],
    counts: Sequence[int],
    draws: int,
    cache: Cache,
    num_classes: int,
    log: Callable[[str], None],
    max_images: int,
    survey_features: str = "engine",
) -> None:
    """``unlabelled_rule: auto`` with each fold as a survey: it chooses on held-out points of its
    own tiles' drawn points (never a dense mask), then propagates every tile with its choice
    (its ``survey`` candidate reading ``survey_features``).
    Beside each fold's masks the cache keeps the choice's estimate (``AUTO estimate``, keyed
    ``fold<k>|draw``: estimated accuracy and class recall, the fair held-out accuracy it came
    from, seconds, the chosen rule's index in ``RULES`` and factor, the estimate's standard
    error, and the chosen setting's own held-out accuracy)."""
    base = _with_survey_features(survey_features)
    config = base.model_copy(
        update={
            "engine": base.engine.model_copy(update={"unlabelled_rule": "auto"}),
            "auto": base.auto.model_copy(update={"max_images": max_images}),
        }
    )
    encoder = build_encoder(base.engine)
    for count in counts:
        for draw in range(draws):
            for fold in sorted(set(folds.values())):
                survey = [t for t in tiles if folds[t.photo] == fold]
                if all(cache.has(AUTO, count, t.name, draw) for t in survey):
                    continue
                points = [draw_points(t, count, draw) for t in survey]
                ids = [t.name for t in survey]
                order = sample_order(ids, [len(p) for p in points], config.auto.seed)
                sample = order[:max_images]
                others = [i for i in range(len(survey)) if i not in sample]
                classifier_points = point_features(
                    [survey[i].image for i in others], [points[i] for i in others],
                    base.engine, encoder,
                )  # fmt: skip
                choice = choose_settings(
                    [survey[i].image for i in sample], [points[i] for i in sample],
                    [ids[i] for i in sample], config, num_classes, encoder=encoder,
                    classifier_points=classifier_points,
                )  # fmt: skip
                chosen = choice.chosen.apply(base)
                classifier = _chosen_classifier(
                    choice, [t.image for t in survey], points, base, encoder, num_classes
                )
                for tile, tile_points in zip(survey, points, strict=True):
                    mask = propagate(
                        tile.image, tile_points, chosen, encoder=encoder,
                        survey_classifier=classifier,
                    ).mask  # fmt: skip
                    cache.put(AUTO, count, tile.name, draw, tile.confusion(mask, num_classes))
                estimate = choice.estimate
                cache.put(
                    f"{AUTO} estimate", count, f"fold{fold}", draw,
                    np.array([
                        estimate.accuracy, estimate.class_recall, estimate.accuracy_given,
                        choice.seconds, list(RULES).index(choice.chosen.rule),
                        choice.chosen.conflict_factor, estimate.accuracy_se,
                        estimate.accuracy_chosen,
                    ]),
                )  # fmt: skip
                cache.save()
                log(
                    f"auto @ {count} draw {draw} fold {fold}: {choice.chosen.rule} "
                    f"f={choice.chosen.conflict_factor:g}, choice {choice.seconds:.0f} s"
                )


def _with_survey_features(survey_features: str) -> PropagationConfig:
    """The library's configuration with the ``survey`` rule's classifier reading
    ``survey_features``."""
    base = PropagationConfig()
    engine = base.engine.model_copy(update={"survey_features": survey_features})
    return base.model_copy(update={"engine": engine})


def _survey_classifier(images, points, engine, encoder, num_classes):
    """The ``survey`` rule's classifier on every image's points, reading ``engine``'s survey
    features with their regularisation."""
    rows, labels = point_features(images, points, engine, encoder)
    return fit_survey_classifier(rows, labels, num_classes, survey_regularisation(engine))


def _chosen_classifier(choice, images, points, base, encoder, num_classes):
    """:func:`_survey_classifier` when auto chose the ``survey`` rule, else None."""
    if choice.chosen.rule != "survey":
        return None
    return _survey_classifier(images, points, base.engine, encoder, num_classes)


def print_auto(cache: Cache, tiles: Sequence[Tile], folds: dict[str, int], counts, draws) -> None:
    """Per count: auto's mIoU over all tiles, and per fold its estimated point accuracy (and
    class recall) against the pixel accuracy (and mean class recall) its masks measure on the
    dense masks (points are drawn uniformly over labelled pixels, so the two estimate one
    number); beside it, what the chosen setting's own held-out score would have claimed."""
    names = [t.name for t in tiles]
    print("plas auto: each fold a survey choosing on its own points")
    for count in counts:
        done = complete_draws(cache, AUTO, count, names, draws)
        if not done:
            continue
        miou = [pooled_miou(cache, AUTO, count, names, d) for d in range(done)]
        estimates = cache.table(f"{AUTO} estimate", count)
        errors, recall_errors, seconds, chosen, errors_se, own = [], [], [], [], [], []
        for fold in sorted(set(folds.values())):
            fold_tiles = [t.name for t in tiles if folds[t.photo] == fold]
            for d in range(done):
                measured = scores(sum(cache.table(AUTO, count)[f"{n}|{d}"] for n in fold_tiles))
                values = estimates[f"fold{fold}|{d}"]
                errors.append(100 * (values[0] - measured.pa))
                recall_errors.append(100 * (values[1] - measured.mpa))
                seconds.append(values[3])
                errors_se.append(100 * values[6])
                own.append(100 * (values[7] - measured.pa))
                chosen.append(f"{list(RULES)[int(values[4])]} f={values[5]:g}")
        print(
            f"  {count} points, {done} draws: mIoU {np.mean(miou):.1f} ±{np.std(miou):.1f}; "
            f"estimate - measured accuracy {np.mean(errors):+.1f} ±{np.std(errors):.1f} (mean |error| "
            f"{np.mean(np.abs(errors)):.1f}, max {np.max(np.abs(errors)):.1f}, its standard "
            f"error {np.mean(errors_se):.1f}; the chosen setting's own held-out score - measured "
            f"{np.mean(own):+.1f}), class recall "
            f"{np.mean(recall_errors):+.1f} (mean |error| {np.mean(np.abs(recall_errors)):.1f}); "
            f"choice {np.mean(seconds):.0f} s per fold-survey; chose "
            + ", ".join(f"{c} x{chosen.count(c)}" for c in sorted(set(chosen)))
        )


def pooled_miou(cache: Cache, method: str, count: int, tiles: Sequence[str], draw: int) -> float:
    table = cache.table(method, count)
    return 100 * scores(sum(table[f"{tile}|{draw}"] for tile in tiles)).miou


def cross_validated(
    cache: Cache,
    candidates: Sequence[str],
    count: int,
    tiles: Sequence[Tile],
    folds: dict[str, int],
    draws: int,
) -> tuple[list[float], list[str]]:
    """mIoU per draw when each held-out fold uses the candidate best on the other folds; none
    when no fold has tiles on both sides (a smoke test's few tiles)."""
    chosen = []
    matrices = [None] * draws
    for fold in sorted(set(folds.values())):
        train = [t.name for t in tiles if folds[t.photo] != fold]
        test = [t.name for t in tiles if folds[t.photo] == fold]
        if not train or not test:
            continue
        best = max(
            candidates,
            key=lambda m: np.mean([pooled_miou(cache, m, count, train, d) for d in range(draws)]),
        )
        chosen.append(best)
        table = cache.table(best, count)
        for d in range(draws):
            fold_matrix = sum(table[f"{tile}|{d}"] for tile in test)
            matrices[d] = fold_matrix if matrices[d] is None else matrices[d] + fold_matrix
    if not chosen:
        return [], chosen
    return [100 * scores(m).miou for m in matrices], chosen


def complete_draws(cache: Cache, method: str, count: int, names: Sequence[str], draws: int) -> int:
    """How many leading draws ``method`` has for every tile at ``count``."""
    table = cache.table(method, count)
    done = 0
    while done < draws and all(f"{name}|{done}" in table for name in names):
        done += 1
    return done


def print_table(cache, tiles, folds, counts, draws, factors, baselines) -> None:
    """One row per method, one column per count. At each count every row uses the same draws:
    those that PLAS fixed has for every tile (a shortened run prints how many)."""
    names = [t.name for t in tiles]
    fixed = plas_method(1.0, "similarity")
    draws_at = {c: complete_draws(cache, fixed, c, names, draws) for c in counts}
    counts = [c for c in counts if draws_at[c]]
    rows: list[tuple[str, dict[int, str]]] = []

    def values_of(method: str | Mapping[int, str]) -> dict[int, list[float]]:
        """Per count with every draw done, the pooled mIoU per draw of ``method`` (one cache
        name, or one per count)."""
        at = {c: method for c in counts} if isinstance(method, str) else method
        return {
            c: [pooled_miou(cache, at[c], c, names, d) for d in range(draws_at[c])]
            for c in counts
            if complete_draws(cache, at[c], c, names, draws_at[c]) == draws_at[c]
        }

    def row(label: str, method: str | None = None, values: dict[int, list[float]] | None = None):
        if method is not None:
            values = values_of(method)
        cells = {c: f"{np.mean(v):5.1f} ±{np.std(v):4.1f}" for c, v in (values or {}).items()}
        rows.append((label, cells))

    for method in baselines:
        row(method, method)
    row("plas fixed", fixed)
    for rule in RULES:
        if rule != "similarity":
            row(f"plas {rule}", plas_method(1.0, rule))
    choices: dict[str, dict[int, list[str]]] = defaultdict(dict)
    for label, rules in (
        ("plas density (cv)", ["similarity"]),
        ("plas density+rule (cv)", list(RULES)),
    ):
        values = {}
        for count in counts:
            candidates = [
                plas_method(f, r) for f, r in itertools.product(factors, rules)
                if complete_draws(cache, plas_method(f, r), count, names, draws_at[count]) == draws_at[count]
            ]  # fmt: skip
            per_draw, choices[label][count] = cross_validated(
                cache, candidates, count, tiles, folds, draws_at[count]
            )
            if per_draw:
                values[count] = per_draw
        row(label, values=values)

    def shipped(trained: str | None = None) -> dict[int, list[float]]:
        """The default rule at the density schedule's conflict factor of each count."""
        return values_of({c: plas_method(conflict_scale(c), "similarity", trained) for c in counts})

    row("plas shipped (density auto)", values=shipped())
    row("plas auto (own points)", AUTO)
    for labels in ("dense", "points"):
        if any(cache.table(plas_method(1.0, "similarity", labels), c) for c in counts):
            row(f"plas + {labels} encoder (cv)", values=shipped(labels))
            for rule in RULES:
                row(f"  {labels} encoder {rule}", plas_method(1.0, rule, labels))
    print(
        f"EilatMixx {len(tiles)} tiles, {len(set(folds.values()))} photo folds; mIoU, mean ±std over point draws"
    )
    print(f"{'draws':<36}" + "".join(f"{draws_at[c]:>13}" for c in counts))
    print(f"{'method':<36}" + "".join(f"{c:>13}" for c in counts))
    for label, values in rows:
        print(f"{label:<36}" + "".join(f"{values.get(c, '-'):>13}" for c in counts))
    ours = {"plas shipped": shipped(), "plas auto": values_of(AUTO)}
    _print_lead({b: values_of(b) for b in baselines}, ours, counts)
    for label, per_count in choices.items():
        print(
            f"{label} chose, per fold: "
            + "; ".join(f"{c}: {', '.join(v)}" for c, v in per_count.items())
        )
    rare_rows = [(method, method) for method in baselines]
    rare_rows += [("plas fixed", fixed)]
    rare_rows += [(f"plas {r}", plas_method(1.0, r)) for r in RULES if r != "similarity"]
    rare_rows += [("plas auto (own points)", AUTO)]
    rare_rows += [
        (f"  {t} encoder similarity", plas_method(1.0, "similarity", t))
        for t in ("dense", "points")
    ]
    _print_rare_classes(cache, tiles, counts, draws_at, rare_rows)
    _print_partial_encoders(cache, tiles, folds, counts, draws_at, fixed)


def _print_lead(baselines, ours, counts) -> None:
    """Each of ``ours`` minus the best baseline at each count, paired on the same draws (every
    argument: label -> count -> mIoU per draw): the lead the targets are judged on."""
    for label, values in ours.items():
        cells = []
        for count in counts:
            done = {b: v[count] for b, v in baselines.items() if count in v}
            if not done or count not in values:
                cells.append(f"{count}: -")
                continue
            best = max(done, key=lambda b: np.mean(done[b]))
            lead = np.subtract(values[count], done[best])
            cells.append(f"{count}: {np.mean(lead):+.1f} ±{np.std(lead):.1f} vs {best}")
        print(f"{label} - best baseline, paired over draws: " + "; ".join(cells))


def _print_rare_classes(cache, tiles, counts, draws_at, rows) -> None:
    """IoU of the rarest classes (pooled over all tiles, mean over draws) per row and count."""
    pixels = np.bincount(
        np.concatenate([t.mask[t.mask != 255].ravel() for t in tiles]).astype(np.int64)
    )
    present = np.flatnonzero(pixels)
    rarest = present[np.argsort(pixels[present])][:RAREST]
    share = ", ".join(f"class {c} {100 * pixels[c] / pixels.sum():.1f} %" for c in rarest)
    print(f"IoU of the rarest classes ({share}), mean over draws")
    print(f"{'method':<36}" + "".join(f"{f'{c} @ {k}':>10}" for k in counts for c in rarest))
    names = [t.name for t in tiles]
    for label, method in rows:
        cells = []
        for count in counts:
            table = cache.table(method, count)
            if not all(f"{n}|{d}" in table for n in names for d in range(draws_at[count])):
                cells += ["-"] * len(rarest)
                continue
            per_draw = [
                scores(sum(table[f"{n}|{d}"] for n in names)).per_class_iou
                for d in range(draws_at[count])
            ]
            cells += [f"{100 * np.mean([p[int(c)] for p in per_draw]):.1f}" for c in rarest]
        print(f"{label:<36}" + "".join(f"{cell:>10}" for cell in cells))


def _print_partial_encoders(cache, tiles, folds, counts, draws_at, fixed) -> None:
    """Trained-encoder rows (factor 1, similarity) whose folds are not all done: scored on the
    folds that are, beside PLAS fixed on the same tiles."""
    for labels in ("dense", "points"):
        method = plas_method(1.0, "similarity", labels)
        for count in counts:
            done = [
                t.name for t in tiles
                if all(cache.has(method, count, t.name, d) for d in range(draws_at[count]))
            ]  # fmt: skip
            if not done or len(done) == len(tiles):
                continue
            ours = [pooled_miou(cache, method, count, done, d) for d in range(draws_at[count])]
            base = [pooled_miou(cache, fixed, count, done, d) for d in range(draws_at[count])]
            gain = np.subtract(ours, base)
            fold_ids = sorted({folds[t.photo] for t in tiles if t.name in done})
            print(
                f"{labels} encoder @ {count} on the {len(done)} tiles of folds {fold_ids}: "
                f"{np.mean(ours):.1f} vs plas fixed {np.mean(base):.1f} "
                f"(gain {np.mean(gain):+.1f}, per draw {np.min(gain):+.1f}..{np.max(gain):+.1f})"
            )


@dataclass(frozen=True)
class PointImage:
    """A Moorea photo at the working size, with its points (scaled) split into input and held out."""

    name: str
    image: np.ndarray
    points: Points


def load_moorea(
    folder: Path, max_side: int, limit: int | None = None
) -> tuple[list[PointImage], int]:
    """The Moorea CoralNet export at ``max_side``: images and their points (``Off`` dropped, as
    the README's catalogue does), and the number of classes."""
    from plas.baselines.common import resize_image, working_shape
    from plas.labels.coralnet import points_by_image, read_point_csv

    labelset = read_labelset(folder / "labelset.csv", "coralnet").without(["Off"])
    table, _ = read_point_csv(folder / "all_annotations.csv", labelset, label_map={"Off": None})
    result = []
    for name, points in sorted(points_by_image(table).items())[:limit]:
        image = read_image(folder / "images" / name)
        shape = working_shape(*image.shape[:2], max_side)
        result.append(
            PointImage(name, resize_image(image, shape), points.resized(image.shape[:2], shape))
        )
    return result, len(labelset)


def split_points(points: Points, split: int) -> tuple[Points, Points]:
    """Half of the points in, the other half held out, by a seeded permutation per split."""
    order = np.random.default_rng(split).permutation(len(points))
    half = len(points) // 2

    def subset(index: np.ndarray) -> Points:
        index = np.sort(index)
        return Points(points.rows[index], points.cols[index], points.classes[index])

    return subset(order[:half]), subset(order[half:])


def moorea_table(
    images: Sequence[PointImage],
    num_classes: int,
    splits: int,
    methods,
    max_side: int,
    survey_features: str = "engine",
) -> None:
    """Held-out point accuracy and mean class recall per method, averaged over splits; auto's
    ``survey`` candidate reads ``survey_features``."""
    engine = PropagationConfig().engine
    encoder = build_encoder(engine)
    registry = MethodRegistry(encoder=encoder)
    print(
        f"Moorea CoralNet export, {len(images)} images at {max_side} px, {splits} splits; "
        f"scored at the held-out half of each image's points; auto's survey rule reads "
        f"{survey_features} features"
    )
    print(f"{'method':<36}{'accuracy':>16}{'class recall':>16}")
    for method in methods:
        accuracy, recall, notes = [], [], []
        for split in range(splits):
            halves = [split_points(item.points, split) for item in images]
            classifier, chosen = None, None
            if method == AUTO:
                chosen, classifier, note = _moorea_auto(
                    images, [given for given, _ in halves], num_classes, encoder, survey_features
                )
                notes.append(note)
            if method in ("plas survey", "plas survey imagenet"):
                classifier = _survey_classifier(
                    [item.image for item in images], [p for p, _ in halves],
                    engine.model_copy(update=MOOREA_ENGINE[method]), encoder, num_classes,
                )  # fmt: skip
            matrix = np.zeros((num_classes, num_classes + 1), np.int64)
            for item, (given, held_out) in zip(images, halves, strict=True):
                if chosen is None:
                    mask = _method_mask(method, registry, encoder, item.image, given, classifier)
                else:
                    mask = propagate(
                        item.image, given, chosen, encoder=encoder, survey_classifier=classifier
                    ).mask
                truth = np.full(item.image.shape[:2], 255, np.uint8)
                truth[held_out.rows, held_out.cols] = held_out.classes
                matrix += confusion_matrix(mask, truth, num_classes)
            score = scores(matrix)
            accuracy.append(100 * score.pa)
            recall.append(100 * score.mpa)
        print(
            f"{method:<36}{np.mean(accuracy):>10.1f} ±{np.std(accuracy):3.1f}"
            f"{np.mean(recall):>10.1f} ±{np.std(recall):3.1f}",
            flush=True,
        )
        for split, note in enumerate(notes):
            print(
                f"  split {split}: {note}; measured {accuracy[split]:.1f} / {recall[split]:.1f}",
                flush=True,
            )


def _moorea_auto(images, given, num_classes, encoder, survey_features):
    """``unlabelled_rule: auto`` on the given halves (the survey's points; the held-out halves
    are never seen): the chosen configuration, its classifier (the ``survey`` rule), and a line
    with the choice, its estimate at the given density and its cost."""
    base = _with_survey_features(survey_features)
    config = base.model_copy(
        update={"engine": base.engine.model_copy(update={"unlabelled_rule": "auto"})}
    )
    names = [item.name for item in images]
    order = sample_order(names, [len(p) for p in given], config.auto.seed)
    sample, others = order[: config.auto.max_images], order[config.auto.max_images :]
    choice = choose_settings(
        [images[i].image for i in sample], [given[i] for i in sample], [names[i] for i in sample],
        config, num_classes, encoder=encoder,
        classifier_points=point_features(
            [images[i].image for i in others], [given[i] for i in others], base.engine, encoder
        ),
    )  # fmt: skip
    classifier = _chosen_classifier(
        choice, [item.image for item in images], given, base, encoder, num_classes
    )
    estimate = choice.estimate
    note = (
        f"chose {choice.chosen.rule} f={choice.chosen.conflict_factor:g} in {choice.seconds:.0f} s "
        f"({len(sample)} images, {choice.held_out_points} held-out points); estimated "
        f"{100 * estimate.accuracy:.1f} (±{100 * estimate.accuracy_se:.1f}) / "
        f"{100 * estimate.class_recall:.1f} at {estimate.points_per_image:.0f} points"
    )
    return choice.chosen.apply(base), classifier, note


MOOREA_ENGINE = {  # the Moorea table's PLAS rows other than auto: their engine settings
    "plas survey": {"unlabelled_rule": "survey"},
    "plas survey imagenet": {"unlabelled_rule": "survey", "survey_features": "imagenet"},
    "plas fixed": {"density": "fixed"},
}


def _method_mask(method, registry, encoder, image, points, classifier) -> np.ndarray:
    """The mask of a baseline or registry method, or of PLAS with an engine setting changed."""
    if method not in MOOREA_ENGINE:
        return registry.method(method)([image], [points])[0].mask
    config = PropagationConfig()
    config = config.model_copy(
        update={"engine": config.engine.model_copy(update=MOOREA_ENGINE[method])}
    )
    return propagate(image, points, config, encoder=encoder, survey_classifier=classifier).mask


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO_ROOT.parent / "shared" / "data")
    parser.add_argument("--max-side", type=int, default=690)
    parser.add_argument("--points", default="10,25,50,100,300")
    parser.add_argument("--draws", type=int, default=5)
    parser.add_argument("--folds", type=int, default=3)
    parser.add_argument("--factors", default="1,0.01", help="conflict factors the cv may pick")
    parser.add_argument(
        "--tune-below", type=int, default=50,
        help="try factors other than 1 only below this many points (the members' weights were "
        "calibrated at 300)",
    )  # fmt: skip
    parser.add_argument("--baselines", default=",".join(BASELINES))
    parser.add_argument("--limit", type=int, help="first N tiles only (smoke test)")
    parser.add_argument("--cache", type=Path, default=REPO_ROOT / "var" / "bench" / "stage_one_cv")
    parser.add_argument("--table-only", action="store_true", help="print from the cache")
    parser.add_argument(
        "--moorea", action="store_true", help="the Moorea held-out point table only"
    )
    parser.add_argument("--splits", type=int, default=2, help="--moorea: random halvings")
    parser.add_argument(
        "--survey-features",
        choices=["engine", "imagenet"],
        default="engine",
        help="what auto's survey candidate reads, in --auto and --moorea "
        "(EngineConfig.survey_features)",
    )
    parser.add_argument(
        "--moorea-methods", default="",
        help="--moorea: the PLAS rows after the baselines, e.g. 'plas-ensemble,plas survey' "
        "(default: all, auto included)",
    )  # fmt: skip
    parser.add_argument(
        "--encoders", default="", help="point counts at which to train and score per-fold "
        "encoders (--encoder-objectives), e.g. 100,300; none by default"
    )  # fmt: skip
    parser.add_argument("--encoder-iterations", type=int, help="default: EncoderTrainConfig's")
    parser.add_argument(
        "--encoder-objectives", default="dense,points", help="which encoders --encoders trains"
    )
    parser.add_argument("--encoder-learning-rate", type=float, help="default: EncoderTrainConfig's")
    parser.add_argument(
        "--encoder-crop-size", type=int,
        help="default: EncoderTrainConfig's; the cache does not key on the --encoder-* settings, so "
        "give each its own --cache",
    )  # fmt: skip
    parser.add_argument("--skip-plas", action="store_true", help="baselines only")
    parser.add_argument(
        "--auto", action="store_true",
        help="only PLAS auto (each fold a survey), PLAS fixed with each rule and nearest on the "
        "same draws; with --moorea: nearest, plas-ensemble and plas auto",
    )  # fmt: skip
    parser.add_argument(
        "--auto-images",
        type=int,
        default=AutoConfig().max_images,
        help="auto: AutoConfig.max_images per fold-survey (default: the library's)",
    )
    parser.add_argument(
        "--dense-encoders",
        default="",
        help="counts for the dense encoder (default: those of --encoders)",
    )
    parser.add_argument(
        "--encoders-only", action="store_true", help="only train and score the encoders"
    )
    parser.add_argument(
        "--encoder-folds",
        default="",
        help="the held-out folds whose encoders to train (default: all)",
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    eilat = args.data / "eilatmixx"
    if not (eilat / "images").is_dir():
        print(f"EilatMixx not found at {eilat} (--data)", file=sys.stderr)
        return 2
    baselines = [m for m in args.baselines.split(",") if m]
    if args.moorea:
        images, num_classes = load_moorea(args.data / "moorea-coralnet", args.max_side, args.limit)
        methods = [*baselines, "plas-ensemble", *MOOREA_ENGINE, AUTO]
        if args.moorea_methods:
            methods = [*baselines, *args.moorea_methods.split(",")]
        if args.auto:
            methods = ["nearest", "plas-ensemble", AUTO]
        moorea_table(images, num_classes, args.splits, methods, args.max_side, args.survey_features)
        return 0
    counts = [int(c) for c in args.points.split(",")]
    factors = [float(f) for f in args.factors.split(",")]
    tiles = load_tiles(eilat, args.max_side, args.limit)
    folds = photo_folds(tiles, args.folds)
    num_classes = len(read_labelset(eilat / "legend.txt", "index_names"))
    # The folder names the points drawn and the code (plas.version.code_version), so results
    # from another sampling rule or from code that has since changed are never mixed in.
    first = draw_points(tiles[0], 10, 0)
    fingerprint = stable_hash(first.rows, first.cols, first.classes)[:10]
    cache = Cache(args.cache / f"side{args.max_side}-points-{fingerprint}-code-{code_version()}")

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    encoder_counts = [int(c) for c in args.encoders.split(",") if c]
    objectives = [o for o in args.encoder_objectives.split(",") if o]
    if args.encoders_only:
        dense_counts = [int(c) for c in args.dense_encoders.split(",") if c]
        run_trained_encoders(tiles, folds, encoder_counts, args.draws, cache, num_classes, log,
                             _encoder_overrides(args), dense_counts, objectives, factors,
                             args.tune_below, [int(f) for f in args.encoder_folds.split(",") if f])  # fmt: skip
        return 0
    if args.auto:
        for count in [] if args.table_only else counts:  # a stopped run has whole counts
            run_auto(
                tiles, folds, [count], args.draws, cache, num_classes, log, args.auto_images,
                args.survey_features,
            )  # fmt: skip
            run_plas(tiles, [count], args.draws, [1.0], cache, num_classes, log, args.tune_below)
            run_baselines(tiles, [count], args.draws, ["nearest"], cache, num_classes, log)
        print_table(cache, tiles, folds, counts, args.draws, [1.0], ["nearest"])
        print_auto(cache, tiles, folds, counts, args.draws)
        return 0
    if not args.table_only:
        run_baselines(tiles, counts, args.draws, baselines, cache, num_classes, log)
        if not args.skip_plas:
            run_plas(tiles, counts, args.draws, factors, cache, num_classes, log, args.tune_below)
        run_trained_encoders(tiles, folds, encoder_counts, args.draws, cache, num_classes, log,
                             _encoder_overrides(args), objectives=objectives, factors=factors,
                             tune_below=args.tune_below)  # fmt: skip
    print_table(cache, tiles, folds, counts, args.draws, factors, baselines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
