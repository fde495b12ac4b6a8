"""How close ``unlabelled_rule: auto``'s estimated accuracy comes to the accuracy its masks
measure on the dense masks, for estimators that differ only in how they read the held-out points.

Each photo fold of ``bench/stage_one_cv.py`` (EilatMixx, photo-level folds) is a survey. Once per
(count, draw, fold) this bench propagates every tile of the fold with each candidate of
``AutoConfig`` held out as auto holds points out (``folds`` groups), held out by halves (for the
survey's own slope, which auto no longer measures), and at full density, and caches each
candidate's held-out predictions and its confusion matrix per tile against the dense mask
(``--cache``). The estimators are then replayed from the cache, so
changing one costs no propagation, each at ``max_images`` 8 and 16 (every tile of a fold):

- ``power law, b 0.29 (shipped)``: :func:`plas.engine.auto.estimate_accuracy` on the cached
  predictions (the ``survey`` classifiers were fitted without the held-out group of every tile
  of the fold, not only the sampled ones: a small difference);
- ``power law, b (cv)``: the same law with the exponent measured on the other two folds' dense
  masks (photo-level CV), the honest check of :data:`plas.engine.auto.DENSITY_EXPONENT`;
- ``own slope``: the survey's own gain between half and all but a fold of its points, carried
  on in log density (the estimate before the power law), and the same times a factor k fitted
  on the other two folds;
- ``no density step``: the fair score at the held-out density.

The measured accuracy of a survey is the pixel accuracy, pooled over every tile of the fold, of
the masks made with the setting auto chose (points are drawn uniformly over labelled pixels, so
point and pixel accuracy estimate one number). ``draws`` is the mean error per point draw.

    python bench/auto_estimate.py --points 10,25 --draws 3 --max-side 345   # fill, then report
    python bench/auto_estimate.py --points 10,25 --draws 3 --report-only    # reprint from the cache

Measured (3 draws x 3 folds, 345 px, AMD EPYC; 110-250 s per fold-survey on one thread),
estimate minus measured, mean +- std over the 9 fold-surveys [mean |error|]: at 10 points per
image the shipped estimate is +5.0 +- 4.9 [5.7] on 8 images and +2.0 +- 3.4 [2.6] on 16 (the
survey's own slope: +6.1 +- 7.1 [7.0] and +2.5 +- 4.5 [4.2]); at 25 points -0.8 +- 4.5 [3.4] and
-0.1 +- 2.6 [2.2] (own slope: -0.8 +- 5.7 [4.5] and +0.9 +- 4.6 [3.9]).
"""

from __future__ import annotations

import argparse
import functools
import math
import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from plas.config import PropagationConfig
from plas.engine.auto import (
    DENSITY_EXPONENT,
    Candidate,
    candidates_of,
    clustered_standard_error,
    correct_per_image,
    estimate_accuracy,
)
from plas.engine.auto.choice import nested_choices, pick, sample_order
from plas.engine.auto.held_out import (
    candidate_masks,
    full_resolution_features,
    hold_out_groups,
    mean_given,
    out_of_fold,
    point_ranks,
    split_classifiers,
)
from plas.engine.features import build_encoder
from plas.engine.survey import fit_survey_classifier, point_features
from plas.labels.labelset import read_labelset
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stage_one_cv import Tile, draw_points, load_tiles, photo_folds  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]


@dataclass
class SurveyRecord:
    """What one fold-survey's propagations give, in ``sample_order`` (the first ``max_images``
    are what auto samples): per tile its points' classes, held-out predictions per candidate
    (``folds`` split as auto's, and halves split: :func:`halves_of`), and the dense confusion
    matrix per candidate."""

    names: list[str]
    truth: list[np.ndarray]
    folds: list[np.ndarray]
    halves: list[np.ndarray]
    candidates: list[Candidate]
    predicted_folds: dict[Candidate, list[np.ndarray]]
    predicted_halves: dict[Candidate, list[np.ndarray]]
    confusion: dict[Candidate, list[np.ndarray]]
    seconds: float


def auto_config(base: PropagationConfig) -> PropagationConfig:
    return base.model_copy(
        update={"engine": base.engine.model_copy(update={"unlabelled_rule": "auto"})}
    )


def halves_of(points: list[Points], image_ids: list[str], seed: int) -> list[np.ndarray]:
    """Each tile's half of every point [P_i], from the ranks auto's folds are dealt by, so a half
    is as even as a fold; what auto held out for its thinned score before it dropped it."""
    return [point_ranks(p, i, seed) % 2 for p, i in zip(points, image_ids, strict=True)]


def record_survey(
    survey: list[Tile], count: int, draw: int, num_classes: int, encoder: torch.nn.Module
) -> SurveyRecord:
    """Every candidate on every tile of ``survey``: held out (both splits) and at full density."""
    started = time.perf_counter()
    base = PropagationConfig()
    config = auto_config(base)
    points = [draw_points(t, count, draw) for t in survey]
    ids = [t.name for t in survey]
    order = sample_order(ids, [len(p) for p in points], config.auto.seed)
    tiles = [survey[i] for i in order]
    points = [points[i] for i in order]
    images = [t.image for t in tiles]
    names = [t.name for t in tiles]
    folds = hold_out_groups(points, names, config.auto)
    halves = halves_of(points, names, config.auto.seed)
    sources = [full_resolution_features(image, config, encoder, "cpu") for image in images]
    classifiers = [
        split_classifiers(sources, points, groups, config, num_classes, None)
        for groups in (folds, halves)
    ]
    survey_rule = all(c is not None for c in classifiers)  # on both splits, or on neither
    candidates = candidates_of(config.auto, survey=survey_rule)

    def held_out(groups, split):
        return out_of_fold(
            images, points, groups, candidates, config, encoder, "cpu", sources,
            split if survey_rule else None,
        )  # fmt: skip

    predicted_folds = held_out(folds, classifiers[0])
    predicted_halves = held_out(halves, classifiers[1])
    rows, labels = point_features(images, points, base.engine, encoder)
    classifier = fit_survey_classifier(rows, labels, num_classes)
    confusion: dict[Candidate, list[np.ndarray]] = {c: [] for c in candidates}
    for tile, tile_points, source in zip(tiles, points, sources, strict=True):
        for factor in config.auto.conflict_factors:
            same = [c for c in candidates if c.conflict_factor == factor]
            masks = candidate_masks(
                tile.image, tile_points, same, base, encoder, "cpu", classifier, source
            )
            for candidate, mask in masks.items():
                confusion[candidate].append(tile.confusion(mask, num_classes))
    return SurveyRecord(
        names=names,
        truth=[p.classes.astype(np.int64) for p in points],
        folds=folds,
        halves=halves,
        candidates=candidates,
        predicted_folds=predicted_folds,
        predicted_halves=predicted_halves,
        confusion=confusion,
        seconds=time.perf_counter() - started,
    )


def fill(args: argparse.Namespace) -> None:
    """Record every (count, draw, fold) survey not yet in the cache."""
    eilat = args.data / "eilatmixx"
    tiles = load_tiles(eilat, args.max_side, None)
    folds = photo_folds(tiles, args.folds)
    num_classes = len(read_labelset(eilat / "legend.txt", "index_names"))
    encoder = build_encoder(PropagationConfig().engine)
    args.cache.mkdir(parents=True, exist_ok=True)
    for draw in range(args.draws):  # whole draws first: a stopped run has every count
        for count in args.counts:
            for fold in sorted(set(folds.values())):
                path = args.cache / f"side{args.max_side}-{count}-{draw}-{fold}.pkl"
                if path.exists():
                    continue
                survey = [t for t in tiles if folds[t.photo] == fold]
                record = record_survey(survey, count, draw, num_classes, encoder)
                path.write_bytes(pickle.dumps(record))
                print(
                    f"recorded {count} points draw {draw} fold {fold}: {len(survey)} tiles, "
                    f"{record.seconds:.0f} s",
                    file=sys.stderr,
                    flush=True,
                )


def replay(record: SurveyRecord, max_images: int, num_classes: int) -> dict[str, object]:
    """Every estimator's inputs on the first ``max_images`` tiles of ``record``, the shipped
    estimate (:func:`plas.engine.auto.estimate_accuracy`), and the measured accuracy of the
    setting auto chose there (pooled over every tile)."""
    config = PropagationConfig().auto
    sample = slice(max_images)
    truth = record.truth[sample]
    folds, halves = record.folds[sample], record.halves[sample]
    on_folds = {c: v[sample] for c, v in record.predicted_folds.items()}
    on_halves = {c: v[sample] for c, v in record.predicted_halves.items()}
    default = Candidate(config.default_rule, config.default_conflict_factor)
    winner, scored = pick(on_folds, truth, default, config.switch_margin, num_classes)
    chosen_per_image = nested_choices(on_folds, truth, default, config.switch_margin, num_classes)
    points_per_image = float(np.mean([t.size for t in truth]))
    given, thinned = mean_given(folds), mean_given(halves)
    flat_truth = np.concatenate(truth)

    def pooled(values: list[np.ndarray]) -> tuple[float, float]:
        result = scores(confusion_matrix(np.concatenate(values), flat_truth, num_classes))
        return result.pa, result.mpa

    nested = [on_folds[c][j] for j, c in enumerate(chosen_per_image)]
    nested_thin = [on_halves[c][j] for j, c in enumerate(chosen_per_image)]
    estimate = functools.partial(
        estimate_accuracy, nested, truth, num_classes, points_per_image=points_per_image,
        given_per_image=given, chosen=next(s for s in scored if s.candidate == winner),
    )  # fmt: skip
    counts = np.array([t.size for t in truth], float)
    measured = scores(sum(record.confusion[winner]))
    per_tile = np.mean([scores(m).pa for m in record.confusion[winner]])
    return {
        "winner": winner,
        "measured": (measured.pa, measured.mpa),
        "measured_tile_mean": per_tile,
        "shipped": estimate(),
        "estimate": estimate,  # the shipped law, with another exponent if given one
        "fair": pooled(nested),
        "fair_thin": pooled(nested_thin),
        "reach": math.log(points_per_image / given) / math.log(given / thinned),
        "images": len(truth),
        "se_fair": clustered_standard_error(correct_per_image(nested, truth), counts),
    }


def estimators(
    r: dict[str, object], shrink: float = 1.0, exponent: float = DENSITY_EXPONENT
) -> dict[str, tuple[float, float]]:
    """(accuracy, class recall) by estimator name, from one :func:`replay`: the shipped power
    law, the same law with ``exponent`` (fitted on other folds), the survey's own slope in log
    density (the estimate before the power law), without and with a CV factor ``shrink``, and
    no density step."""
    reach = r["reach"]

    def slope(k: float = 1.0) -> tuple[float, ...]:
        return tuple(
            min(1.0, h + max(0.0, k * reach * (h - lo)))
            for h, lo in zip(r["fair"], r["fair_thin"], strict=True)
        )

    cv = r["estimate"](exponent=exponent)
    return {
        f"power law, b {DENSITY_EXPONENT:g} (shipped)": (
            r["shipped"].accuracy,
            r["shipped"].class_recall,
        ),
        "power law, b (cv)": (cv.accuracy, cv.class_recall),
        "own slope, >= 0 (before)": slope(),
        "own slope x k (cv)": slope(shrink),
        "no density step": tuple(r["fair"]),
    }


def fit_shrink(train: list[dict[str, object]], shrinks: np.ndarray) -> float:
    """The factor on the survey's own slope with the least mean |error| on ``train`` (other
    folds)."""

    def loss(k: float) -> float:
        return float(np.mean([
            abs(estimators(r, k)["own slope x k (cv)"][0] - r["measured"][0]) for r in train
        ]))  # fmt: skip

    return float(min(shrinks, key=loss))


def dense_exponents(replays: dict[tuple[int, int, int], dict[str, object]]) -> dict[int, float]:
    """``b`` in error ~ (points per image)^-b per photo fold, mean over draws, from the measured
    pixel error of the chosen setting at the lowest and highest count (what
    :data:`plas.engine.auto.DENSITY_EXPONENT` quotes); empty with one count."""
    counts = sorted({k[0] for k in replays})
    low, high = counts[0], counts[-1]
    found: dict[int, list[float]] = {}
    for count, draw, fold in replays:
        if count == low and (high, draw, fold) in replays and high > low:
            error_low = 1 - replays[low, draw, fold]["measured"][0]
            error_high = 1 - replays[high, draw, fold]["measured"][0]
            found.setdefault(fold, []).append(
                math.log(error_low / error_high) / math.log(high / low)
            )
    return {fold: float(np.mean(values)) for fold, values in found.items()}


def report(args: argparse.Namespace) -> None:
    """The error table: estimate - measured per estimator and sample size, mean +- std over the
    fold-surveys of every draw, mean |error|; the shrink k and the exponent b of the cv rows are
    fitted on the other folds."""
    num_classes = len(read_labelset(args.data / "eilatmixx" / "legend.txt", "index_names"))
    records = {}
    for path in sorted(args.cache.glob(f"side{args.max_side}-*.pkl")):
        count, draw, fold = (int(x) for x in path.stem.split("-")[1:])
        if count in args.counts and draw < args.draws:
            records[count, draw, fold] = pickle.loads(path.read_bytes())
    shrinks = np.round(np.arange(0.0, 2.01, 0.1), 2)
    rows: dict[tuple[str, int], dict[int, str]] = {}
    for max_images in (8, 16):
        replays = {k: replay(v, max_images, num_classes) for k, v in records.items()}
        by_fold = dense_exponents(replays)
        exponents = {
            fold: float(np.mean([b for f, b in by_fold.items() if f != fold]))
            if len(by_fold) > 1
            else DENSITY_EXPONENT
            for fold in {k[2] for k in replays}
        }
        print(
            f"max_images {max_images}: b from the dense masks by fold "
            + ", ".join(f"{f}: {b:.3f}" for f, b in sorted(by_fold.items()))
            + f"; all folds {np.mean(list(by_fold.values()) or [math.nan]):.3f}"
        )
        for count in args.counts:
            keys = [k for k in replays if k[0] == count]
            if not keys:
                continue
            fitted = {
                fold: fit_shrink([replays[k] for k in keys if k[2] != fold], shrinks)
                for fold in {k[2] for k in keys}
            }
            errors: dict[str, list[float]] = {}
            recall_errors: dict[str, list[float]] = {}
            covered = []
            for key in keys:
                r = replays[key]
                for name, (acc, rec) in estimators(r, fitted[key[2]], exponents[key[2]]).items():
                    errors.setdefault(name, []).append(100 * (acc - r["measured"][0]))
                    recall_errors.setdefault(name, []).append(100 * (rec - r["measured"][1]))
                shipped = r["shipped"]
                covered.append(abs(shipped.accuracy - r["measured"][0]) <= 2 * shipped.accuracy_se)
            for name, values in errors.items():
                by_draw = [
                    np.mean([v for k, v in zip(keys, values, strict=True) if k[1] == draw])
                    for draw in sorted({k[1] for k in keys})
                ]
                rows.setdefault((name, max_images), {})[count] = (
                    f"{np.mean(values):+5.1f} ±{np.std(values):4.1f} |{np.mean(np.abs(values)):4.1f}|"
                    f" r{np.mean(recall_errors[name]):+5.1f} draws "
                    + "/".join(f"{d:+.1f}" for d in by_draw)
                )
            info = [replays[k] for k in keys]
            print(
                f"{count} points, max_images {max_images}: {len(keys)} surveys; "
                f"images {np.mean([r['images'] for r in info]):.1f}; se fair "
                f"{100 * np.mean([r['se_fair'] for r in info]):.1f}, shipped se "
                f"{100 * np.mean([r['shipped'].accuracy_se for r in info]):.1f}; shipped +-2 se "
                f"covers {np.mean(covered):.0%}; k per fold {fitted}; measured tile-mean - "
                f"pooled "
                f"{100 * np.mean([r['measured_tile_mean'] - r['measured'][0] for r in info]):+.1f};"
                f" chose "
                + ", ".join(f"{c.rule} {c.conflict_factor:g}" for c in (r["winner"] for r in info))
            )
    print(f"{'estimator':<28}{'images':>7}" + "".join(f"{c:>46}" for c in args.counts))
    for (name, max_images), cells in rows.items():
        print(
            f"{name:<28}{max_images:>7}" + "".join(f"{cells.get(c, '-'):>46}" for c in args.counts)
        )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO_ROOT.parent / "shared" / "data")
    parser.add_argument("--max-side", type=int, default=345)
    parser.add_argument("--points", default="10,25")
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--folds", type=int, default=3)
    parser.add_argument("--cache", type=Path, default=REPO_ROOT / "var" / "bench" / "auto_estimate")
    parser.add_argument("--report-only", action="store_true", help="print from the cache")
    args = parser.parse_args(argv)
    args.counts = [int(c) for c in args.points.split(",")]
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    if not args.report_only:
        fill(args)
    report(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
