"""``unlabelled_rule: auto`` (plas.engine.auto, plas.stage_one): a survey chooses its setting on
held-out points of its own, on real SUIM scenes ingested into a real store."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace

import numpy as np
import pytest

import plas.cache_keys
import plas.engine.auto.held_out as held_out_module
import plas.images
import plas.labels.masks
from plas.catalog import load_catalog
from plas.config import AutoConfig, EngineConfig, PropagationConfig
from plas.engine.auto import DENSITY_EXPONENT, Candidate, Score, estimate_accuracy
from plas.engine.auto.choice import choose_settings, nested_choices, pick, sample_order
from plas.engine.auto.held_out import point_ranks
from plas.engine.features import build_encoder
from plas.engine.pipeline import propagate
from plas.images import read_image
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores
from plas.stage_one import (
    AUTO_SETTINGS_KEY,
    ImageJob,
    choose_jobs_settings,
    survey_jobs,
    survey_points_key,
)
from support.suim import SURVEY, add_images, ingest, suim_names, write_catalog

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ENGINE = EngineConfig(max_side=96, max_steps=5, unlabelled_rule="auto")
CONFIG = PropagationConfig(ensemble=False, engine=ENGINE, auto=AutoConfig(max_images=2))


@pytest.fixture
def survey(tmp_path, suim_dir):
    """Four SUIM scenes ingested with 24 points each, sampled from their dense masks."""
    catalog = write_catalog(tmp_path, suim_dir, n_images=4, points=24)
    ingest(catalog)
    return catalog


def test_auto_reads_only_the_survey_images_and_points_never_a_dense_mask(survey, monkeypatch):
    """Checked, not assumed: every file auto opens is one of the survey's images, no mask
    reader runs (the masks are gone too), every point of a sampled image is held out exactly
    once and never given in the same propagation, the estimate propagates nothing beyond the
    choice's folds, and each 'survey' classifier is fitted without the points it is scored
    on."""
    jobs = survey_jobs(load_catalog(survey), SURVEY)
    shutil.rmtree(survey.parent / "masks")  # the dense ground truth: nothing left to read

    def no_masks(*args, **kwargs):
        raise AssertionError("auto read a dense mask")

    monkeypatch.setattr(plas.labels.masks, "read_index_mask", no_masks)
    monkeypatch.setattr(plas.labels.masks, "read_colour_mask", no_masks)
    opened: list[str] = []

    def spy_read(uri, **kwargs):
        opened.append(str(uri))
        return read_image(uri, **kwargs)

    monkeypatch.setattr(plas.images, "read_image", spy_read)
    ranked: dict[str, object] = {}

    def spy_ranks(points, image_id, seed):
        ranks = point_ranks(points, image_id, seed)
        ranked[image_id] = (points, ranks)
        return ranks

    monkeypatch.setattr(held_out_module, "point_ranks", spy_ranks)
    propagations: list[tuple[set, set]] = []
    predict = held_out_module._held_out_predictions

    def spy_predict(image, given, held, *args):
        propagations.append((
            set(zip(given.rows, given.cols, given.classes)),
            set(zip(held.rows, held.cols, held.classes)),
        ))  # fmt: skip
        return predict(image, given, held, *args)

    monkeypatch.setattr(held_out_module, "_held_out_predictions", spy_predict)
    fitted: list[int] = []
    fit = held_out_module.fit_survey_classifier

    def spy_fit(features, classes, num_classes, *options):
        fitted.append(classes.size)
        return fit(features, classes, num_classes, *options)

    monkeypatch.setattr(held_out_module, "fit_survey_classifier", spy_fit)

    choice = choose_jobs_settings(jobs, CONFIG, 8, encoder=build_encoder(ENGINE))

    uris = {job.uri for job in jobs}
    assert opened and set(opened) <= uris
    points_of = {job.image_id: job.points for job in jobs}
    assert set(ranked) == set(choice.image_ids) and len(ranked) == 2
    own: set = set()
    for image_id, (points, ranks) in ranked.items():
        assert points == points_of[image_id]  # the survey's own points, as stored
        assert sorted(ranks) == list(range(len(points)))  # the folds partition them
        own |= set(zip(points.rows, points.cols, points.classes))
    held_once = [held for given, held in propagations]
    for given, held in propagations:
        assert held and given and not given & held and given | held <= own
    factors = len(CONFIG.auto.conflict_factors)
    # One propagation per image, fold and conflict factor (16 here, 128 at the defaults' 16
    # images), and no more: the estimate reads the choice's own held-out predictions.
    assert len(propagations) == 2 * CONFIG.auto.folds * factors == 16
    folds = held_once[::factors]  # one per image and fold
    assert sorted(p for held in folds for p in held) == sorted(own)  # every point once
    assert choice.held_out_points == len(own) == 48
    # Each classifier is fitted on every point of the survey but those it is scored on: one per
    # fold.
    total = sum(len(job.points) for job in jobs)
    ranks = np.concatenate([ranks for _, ranks in ranked.values()])
    assert fitted == [total - np.sum(ranks % CONFIG.auto.folds == k) for k in range(4)]


def test_scores_are_the_engine_own_masks_and_the_choice_is_deterministic(survey):
    """Re-labelling one propagation per fold and factor with each rule gives exactly the masks
    that propagating with that rule gives; the choice is the margin rule on those scores; a
    second run chooses the same."""
    config = CONFIG.model_copy(
        update={"auto": AutoConfig(max_images=2, rules=("similarity", "features", "graph"))}
    )
    jobs = survey_jobs(load_catalog(survey), SURVEY)
    encoder = build_encoder(ENGINE)
    choice = choose_jobs_settings(jobs, config, 8, encoder=encoder)

    by_id = {job.image_id: job for job in jobs}
    images = [read_image(by_id[i].uri) for i in choice.image_ids]
    points = [by_id[i].points for i in choice.image_ids]
    folds = [point_ranks(p, i, 0) % 4 for p, i in zip(points, choice.image_ids, strict=True)]
    truth = np.concatenate([p.classes for p in points])
    assert len(choice.scores) == 6
    for score in choice.scores:
        direct = score.candidate.apply(config)
        predicted = []
        for image, image_points, fold in zip(images, points, folds, strict=True):
            values = np.zeros(len(image_points), np.int64)
            for k in range(4):
                given = image_points.rows[fold != k], image_points.cols[fold != k]
                mask = propagate(
                    image, Points(*given, image_points.classes[fold != k]), direct,
                    encoder=encoder,
                ).mask  # fmt: skip
                values[fold == k] = mask[image_points.rows[fold == k], image_points.cols[fold == k]]
            predicted.append(values)
        expected = scores(confusion_matrix(np.concatenate(predicted), truth, 8))
        assert (score.accuracy, score.class_recall) == (expected.pa, expected.mpa)
    default = next(s for s in choice.scores if s.candidate == Candidate("similarity", 1.0))
    assert choice.default == default.candidate and default.lead == 0
    winner = next(s for s in choice.scores if s.candidate == choice.chosen)
    assert winner is default or winner.lead >= 2 * winner.lead_se > 0
    estimate = choice.estimate  # the fair score carried to the survey's density by the law
    left = (estimate.given_per_image / estimate.points_per_image) ** DENSITY_EXPONENT
    assert estimate.given_per_image == 18 and estimate.points_per_image == 24
    assert estimate.accuracy == pytest.approx(1 - left * (1 - estimate.accuracy_given))

    again = choose_jobs_settings(jobs, config, 8, encoder=encoder)
    assert {**again.to_json(), "seconds": 0} == {**choice.to_json(), "seconds": 0}


def test_a_grown_survey_chooses_again_from_a_sample_that_mostly_stays(survey, suim_dir):
    catalog = load_catalog(survey)
    jobs = survey_jobs(catalog, SURVEY)
    key = survey_points_key(AUTO_SETTINGS_KEY, jobs)
    assert (
        survey_points_key(AUTO_SETTINGS_KEY, survey_jobs(catalog, SURVEY)) == key
    )  # same survey, same key

    add_images(survey.parent, suim_dir, suim_names(suim_dir)[4:5])
    ingest(survey)
    grown = survey_jobs(catalog, SURVEY)
    assert len(grown) == 5 and survey_points_key(AUTO_SETTINGS_KEY, grown) != key
    relabelled = [replace(jobs[0], key="another-point-set"), *jobs[1:]]
    assert survey_points_key(AUTO_SETTINGS_KEY, relabelled) != key
    order = [jobs[i].image_id for i in sample_order([j.image_id for j in jobs], [24] * 4, 0)]
    grown_ids = [j.image_id for j in grown]
    grown_order = [grown_ids[i] for i in sample_order(grown_ids, [24] * 5, 0)]
    assert [i for i in grown_order if i in order] == order  # the new image only slots in


def test_the_cached_choice_is_keyed_by_the_code_version(monkeypatch):
    """The flow caches the pickled AutoChoice under this key: code that changes its shape (or
    anything else) must miss, never unpickle an old choice into the new classes. The key holds
    the code version itself, besides the job keys that hold it too."""
    one = Points(np.array([1, 2]), np.array([3, 4]), np.array([0, 1]))
    jobs = [ImageJob("a", "a.jpg", "a.jpg", one, key="mask-key")]
    key = survey_points_key(AUTO_SETTINGS_KEY, jobs)
    monkeypatch.setattr(plas.cache_keys, "code_version", lambda: "0.0.0+src.edited")
    assert survey_points_key(AUTO_SETTINGS_KEY, jobs) != key


def test_two_points_are_one_each_side_and_too_few_points_are_refused():
    two = Points(np.array([1, 2]), np.array([3, 4]), np.array([0, 1]))
    assert sorted(point_ranks(two, "image", 0) % 4) == [0, 1]  # two folds of one point
    assert sample_order(["a", "b", "c"], [1, 2, 0], 0) == [1]
    image = np.zeros((32, 32, 3), np.uint8)
    one = Points(np.array([1]), np.array([1]), np.array([0]))
    with pytest.raises(ValueError, match="two points"):
        choose_settings([image], [one], ["a"], CONFIG, 2, encoder=None)


def _predictions(correct: list[list[int]], points: int = 20):
    """Per image, predictions right on the first ``correct[i]`` of ``points`` points of class 1."""
    return [np.where(np.arange(points) < c, 1, 0) for c in correct]


def test_a_candidate_replaces_the_default_only_with_a_clear_paired_lead():
    default, other = Candidate("similarity", 1.0), Candidate("features", 1.0)
    truth = [np.ones(20, np.int64)] * 4
    noisy = {default: _predictions([10, 14, 10, 12]), other: _predictions([16, 10, 13, 12])}
    chosen, scored = pick(noisy, truth, default, 2.0, 2)
    lead = next(s for s in scored if s.candidate == other)
    assert lead.accuracy > scored[0].accuracy and lead.lead == pytest.approx(5 / 80)
    assert lead.lead < 2 * lead.lead_se and chosen == default  # ahead, but within the noise
    assert pick(noisy, truth, default, 0.0, 2)[0] == other  # no margin: the best score wins
    clear = {default: _predictions([10, 10, 10, 10]), other: _predictions([13, 12, 14, 13])}
    assert pick(clear, truth, default, 2.0, 2)[0] == other
    assert pick(clear, truth, default, 2.0, 2, images=[0])[0] == default  # one image: no spread


def test_the_fair_estimate_scores_each_image_with_what_the_others_chose():
    """A candidate that wins only on one image (by luck) does not score that image: the other
    images chose the default."""
    default, lucky = Candidate("similarity", 1.0), Candidate("features", 1.0)
    truth = [np.ones(20, np.int64)] * 4
    predicted = {default: _predictions([10, 10, 10, 10]), lucky: _predictions([20, 10, 10, 10])}
    chosen = nested_choices(predicted, truth, default, 0.0, 2)
    assert chosen[0] == default  # the image that made it win is scored with the default
    assert [int(predicted[c][j].sum()) for j, c in enumerate(chosen)] == [10, 10, 10, 10]
    assert pick(predicted, truth, default, 0.0, 2)[0] == lucky  # what it would claim instead


def test_the_estimate_carries_the_fair_score_by_a_power_law_in_density():
    """The fair (nested) score's error rate shrinks by (given / full) ** DENSITY_EXPONENT: the
    winner's lucky score (0.95 here) moves nothing, the standard error shrinks by the same
    factor, and the step is smaller for better masks."""
    truth = [np.ones(20, np.int64)] * 4
    lucky = Score(Candidate("graph", 1.0), 0.95, 0.95)
    density = {"points_per_image": 24, "given_per_image": 18}
    fair = _predictions([15, 16, 14, 15])
    estimate = estimate_accuracy(fair, truth, 2, chosen=lucky, **density)
    left = 0.75**DENSITY_EXPONENT
    assert estimate.accuracy_given == 0.75
    assert estimate.accuracy == pytest.approx(1 - 0.25 * left)
    assert estimate.accuracy_chosen == 0.95  # reported, not used
    unscaled = estimate_accuracy(fair, truth, 2, chosen=lucky, **density, exponent=0.0)
    assert unscaled.accuracy == 0.75
    assert unscaled.accuracy_se > 0
    assert estimate.accuracy_se == pytest.approx(left * unscaled.accuracy_se)
    better = estimate_accuracy(_predictions([18] * 4), truth, 2, chosen=lucky, **density)
    assert 0 < better.accuracy - 0.9 < estimate.accuracy - 0.75  # less error left to remove
    perfect = estimate_accuracy(_predictions([20] * 4), truth, 2, chosen=lucky, **density)
    assert perfect.accuracy == 1.0


@pytest.mark.slow
def test_the_density_exponent_describes_the_dense_masks_of_the_shared_tiles(eilat_dir):
    """DENSITY_EXPONENT is a measurement, so it is checked against one: the default engine's
    pixel error against EilatMixx's dense masks, from 10 and from 25 sampled points per tile,
    pooled over one tile of each of the 12 photos and two point draws, falls by about
    (25 / 10) ** -DENSITY_EXPONENT (one draw of 12 tiles alone scatters by about 0.07)."""
    from plas.labels.labelset import read_labelset
    from plas.labels.masks import read_index_mask, sample_points
    from plas.report.benchmark import downscale_pair

    num_classes = len(read_labelset(eilat_dir / "legend.txt", "index_names"))
    first_of_photo = {}  # a photo's tiles share the first 10 characters of their name
    for path in sorted((eilat_dir / "images").glob("*.png")):
        first_of_photo.setdefault(path.name[:10], path.name)
    config = PropagationConfig()
    encoder = build_encoder(config.engine)
    totals = {count: np.zeros((num_classes, num_classes + 1), np.int64) for count in (10, 25)}
    for k, name in enumerate(first_of_photo.values()):
        image, mask = downscale_pair(
            read_image(eilat_dir / "images" / name),
            read_index_mask(eilat_dir / "labels" / name),
            345,
        )
        for count, draw in ((c, d) for c in totals for d in range(2)):
            points = sample_points(mask, count, seed=2 * k + draw)
            predicted = propagate(image, points, config, encoder=encoder).mask
            totals[count] += confusion_matrix(predicted, mask, num_classes)
    errors = {count: 1 - scores(total).pa for count, total in totals.items()}
    exponent = math.log(errors[10] / errors[25]) / math.log(25 / 10)
    assert abs(exponent - DENSITY_EXPONENT) < 0.15


def test_the_standard_error_counts_images_not_points():
    from plas.engine.auto import clustered_standard_error

    counts = np.array([2.0, 2.0])
    # two images of 2 points, all right and all wrong: p = 1/2; per image (c_i - p n_i) = +1, -1;
    # sqrt(2/1 * 2) / 4 points
    assert clustered_standard_error(np.array([2.0, 0.0]), counts) == pytest.approx(0.5)
    assert clustered_standard_error(np.array([2.0, 2.0]), counts) == 0.0
    assert clustered_standard_error(np.array([2.0]), counts[:1]) == 0.0  # one image: no spread


def test_the_default_must_be_a_candidate():
    with pytest.raises(ValueError, match="default_rule"):
        AutoConfig(rules=("graph", "survey"))
    with pytest.raises(ValueError, match="default_conflict_factor"):
        AutoConfig(default_conflict_factor=0.1)


def test_the_engine_refuses_auto_unresolved(suim_dir):
    image = read_image(sorted((suim_dir / "images").glob("*.jpg"))[0])
    with pytest.raises(ValueError, match="resolve it first"):
        propagate(image, Points(np.array([5]), np.array([5]), np.array([0])), CONFIG)
