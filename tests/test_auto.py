"""``unlabelled_rule: auto`` (plas.engine.auto, plas.stage_one): a survey chooses its setting on
held-out points of its own, on real SUIM scenes ingested into a real store."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace

import numpy as np
import pytest

import plas.engine.auto as auto_module
import plas.images
import plas.labels.masks
from plas.catalog import load_catalog
from plas.config import AutoConfig, EngineConfig, PropagationConfig
from plas.engine.auto import Candidate, Score, extrapolate, hold_out, sample_order
from plas.engine.features import build_encoder
from plas.engine.pipeline import propagate
from plas.images import read_image
from plas.metrics import confusion_matrix, scores
from plas.stage_one import AUTO_SETTINGS_KEY, choose_jobs_settings, survey_jobs, survey_points_key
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
    reader runs (the masks are gone too), the held-out points are the survey's own, and the
    'survey' candidate's classifier is fitted without them."""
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
    held: dict[str, object] = {}

    def spy_hold_out(points, image_id, fraction, seed):
        given, out = hold_out(points, image_id, fraction, seed)
        held[image_id] = (points, given, out)
        return given, out

    monkeypatch.setattr(auto_module, "hold_out", spy_hold_out)
    fitted: list[int] = []
    fit = auto_module.fit_survey_classifier

    def spy_fit(features, classes, num_classes):
        fitted.append(classes.size)
        return fit(features, classes, num_classes)

    monkeypatch.setattr(auto_module, "fit_survey_classifier", spy_fit)

    choice = choose_jobs_settings(jobs, CONFIG, 8, encoder=build_encoder(ENGINE))

    uris = {job.uri for job in jobs}
    assert opened and set(opened) <= uris
    points_of = {job.image_id: job.points for job in jobs}
    assert set(held) == set(choice.image_ids) and len(held) == 2
    for image_id, (points, given, out) in held.items():
        assert points == points_of[image_id]  # the survey's own points, as stored
        own = set(zip(points.rows, points.cols, points.classes))
        given_set = set(zip(given.rows, given.cols, given.classes))
        out_set = set(zip(out.rows, out.cols, out.classes))
        assert out_set and given_set and out_set <= own and given_set | out_set == own
        assert not given_set & out_set
    assert choice.held_out_points == sum(len(out) for _, _, out in held.values())
    # Every point of the survey fits the classifier except the held-out ones.
    assert fitted == [sum(len(job.points) for job in jobs) - choice.held_out_points]


def test_scores_are_the_engine_own_masks_and_the_choice_is_deterministic(survey):
    """Re-labelling one propagation per factor with each rule gives exactly the masks that
    propagating with that rule gives; the winner is the best held-out accuracy; a second run
    chooses the same."""
    config = CONFIG.model_copy(
        update={"auto": AutoConfig(max_images=2, rules=("similarity", "features", "graph"))}
    )
    jobs = survey_jobs(load_catalog(survey), SURVEY)
    encoder = build_encoder(ENGINE)
    choice = choose_jobs_settings(jobs, config, 8, encoder=encoder)

    by_id = {job.image_id: job for job in jobs}
    splits = [hold_out(by_id[i].points, i, 0.25, 0) for i in choice.image_ids]
    images = [read_image(by_id[i].uri) for i in choice.image_ids]
    truth = np.concatenate([out.classes for _, out in splits])
    assert len(choice.scores) == 6
    for score in choice.scores:
        direct = score.candidate.apply(config)
        predicted = np.concatenate([
            propagate(image, given, direct, encoder=encoder).mask[out.rows, out.cols]
            for image, (given, out) in zip(images, splits, strict=True)
        ])  # fmt: skip
        expected = scores(confusion_matrix(predicted, truth, 8))
        assert (score.accuracy, score.class_recall) == (expected.pa, expected.mpa)
    best = max((s.accuracy, s.class_recall) for s in choice.scores)
    winner = next(s for s in choice.scores if s.candidate == choice.chosen)
    assert (winner.accuracy, winner.class_recall) == best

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


def test_hold_out_keeps_a_point_on_each_side_and_too_few_points_are_refused():
    from plas.labels.points import Points

    two = Points(np.array([1, 2]), np.array([3, 4]), np.array([0, 1]))
    given, out = hold_out(two, "image", 0.25, 0)
    assert (len(given), len(out)) == (1, 1)
    assert sample_order(["a", "b", "c"], [1, 2, 0], 0) == [1]
    image = np.zeros((32, 32, 3), np.uint8)
    one = Points(np.array([1]), np.array([1]), np.array([0]))
    with pytest.raises(ValueError, match="two points"):
        auto_module.choose_settings([image], [one], ["a"], CONFIG, 2, encoder=None)


def test_the_estimate_extrapolates_in_log_density_and_never_below_what_was_measured():
    candidate = Candidate("graph", 1.0)
    given, thinned = Score(candidate, 0.8, 0.6), Score(candidate, 0.7, 0.65)
    estimate = extrapolate(
        given, thinned, points_per_image=24, given_per_image=18, thinned_per_image=9
    )
    reach = math.log(24 / 18) / math.log(18 / 9)
    assert estimate.accuracy == pytest.approx(0.8 + 0.1 * reach)
    assert estimate.class_recall == 0.6  # fewer points scored better: no correction
    capped = extrapolate(
        Score(candidate, 0.99, 0.5), Score(candidate, 0.5, 0.5),
        points_per_image=300, given_per_image=225, thinned_per_image=112,
    )  # fmt: skip
    assert capped.accuracy == 1.0


def test_the_standard_error_counts_images_not_points():
    from plas.engine.auto import clustered_standard_error

    right, wrong = np.array([1, 2]), np.array([0, 0])
    truth = [np.array([1, 2]), np.array([1, 2])]
    # p = 1/2; per image (c_i - p n_i) = +1, -1; sqrt(2/1 * 2) / 4 points
    assert clustered_standard_error([right, wrong], truth) == pytest.approx(0.5)
    assert clustered_standard_error([right, right], truth) == 0.0
    assert clustered_standard_error([right], truth[:1]) == 0.0  # one image: no spread to measure


def test_the_engine_refuses_auto_unresolved(suim_dir):
    from plas.labels.points import Points

    image = read_image(sorted((suim_dir / "images").glob("*.jpg"))[0])
    with pytest.raises(ValueError, match="resolve it first"):
        propagate(image, Points(np.array([5]), np.array([5]), np.array([0])), CONFIG)
