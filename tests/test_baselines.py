"""Baselines on small synthetic scenes whose correct answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from plas.baselines.multilevel import (
    MultilevelConfig,
    coralseg,
    fast_multilevel,
    join_from_finest,
    level_counts,
    mode_over_levels,
)
from plas.baselines.nearest import nearest_point
from plas.baselines.random_walker import RandomWalkerConfig, random_walker_labels
from plas.baselines.registry import METHOD_NAMES, MethodRegistry, check_method_names
from plas.config import EngineConfig, PropagationConfig
from plas.labels.masks import sample_points
from plas.labels.points import Points

U = 255  # unlabelled
PALETTE = np.array([(40, 90, 160), (220, 180, 60), (170, 40, 120)], np.uint8)


def blob_scene(height: int = 96, width: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """A disc and a rectangle on a background: three flat colours with mild noise."""
    rows, cols = np.mgrid[:height, :width]
    truth = np.zeros((height, width), np.uint8)
    truth[(rows - 48) ** 2 + (cols - 40) ** 2 < 26**2] = 1
    truth[(rows > 20) & (rows < 80) & (cols > 80) & (cols < 118)] = 2
    noise = np.random.default_rng(1).normal(0, 6, (height, width, 3))
    image = np.clip(PALETTE[truth].astype(float) + noise, 0, 255).astype(np.uint8)
    return image, truth


def accuracy(pred: np.ndarray, truth: np.ndarray) -> float:
    return float((pred == truth).mean())


def test_level_counts_follow_a_geometric_schedule_from_10x_to_a_tenth() -> None:
    counts = level_counts(300)
    assert len(counts) == 15
    assert counts[0] == 3000 and counts[-1] == 30
    ratios = np.array(counts[:-1]) / np.array(counts[1:])
    assert np.allclose(ratios, (3000 / 30) ** (1 / 14), rtol=0.02)
    assert min(level_counts(1)) == 1  # never zero superpixels


def test_join_takes_the_finest_label_then_the_next_coarser() -> None:
    levels = np.array(
        [
            [[0, U, U, U]],  # finest
            [[1, 1, U, U]],
            [[2, 2, 2, U]],  # coarsest
        ],
        np.uint8,
    )
    assert join_from_finest(levels).tolist() == [[0, 1, 2, U]]


def test_mode_counts_labelled_levels_and_breaks_ties_by_the_finest() -> None:
    levels = np.array(
        [
            [[0, 1, U, U, 2]],  # finest
            [[1, 1, U, 0, 1]],
            [[1, 0, U, U, U]],
            [[U, 0, U, U, U]],  # coarsest
        ],
        np.uint8,
    )
    # pixel 0: 1 has two votes, 0 one; pixel 1: two each, the finest level said 1; pixel 2: no
    # level voted; pixel 3: only 0; pixel 4: one each, the finest level said 2
    assert mode_over_levels(levels).tolist() == [[1, 1, U, 0, 2]]


def test_multilevel_recovers_flat_colour_regions_better_than_nearest_point() -> None:
    image, truth = blob_scene()
    points = sample_points(truth, 50, seed=0)
    mode = fast_multilevel(image, points)
    join = coralseg(image, points)
    nearest = nearest_point(image, points)
    assert accuracy(mode.mask, truth) > 0.98
    assert accuracy(join.mask, truth) > 0.93
    assert (
        accuracy(nearest.mask, truth)
        < min(accuracy(mode.mask, truth), accuracy(join.mask, truth)) - 0.05
    )
    for result in (mode, join):
        assert result.mask.dtype == np.uint8 and result.mask.shape == truth.shape
        assert result.agreement.max() <= MultilevelConfig().levels
        assert (result.agreement[result.mask != U] >= 1).all()


def test_coralseg_recovers_three_stripes_exactly_from_few_points() -> None:
    truth = np.repeat(np.repeat(np.arange(3, dtype=np.uint8), 30)[None, :], 60, axis=0)  # [60, 90]
    image = PALETTE[truth]
    points = sample_points(truth, 12, seed=0)
    assert np.array_equal(coralseg(image, points).mask, truth)


def test_multilevel_working_resolution_returns_full_size_masks() -> None:
    image, truth = blob_scene(192, 256)
    points = sample_points(truth, 60, seed=3)
    full = fast_multilevel(image, points, MultilevelConfig(max_side=None))
    small = fast_multilevel(image, points, MultilevelConfig(max_side=128))
    assert small.mask.shape == truth.shape
    assert accuracy(small.mask, truth) > 0.97
    assert accuracy(full.mask, truth) > 0.97


def test_nearest_point_equals_a_hand_computed_voronoi() -> None:
    height, width = 23, 31
    points = Points(
        rows=np.array([0, 5, 20, 11, 17]),
        cols=np.array([0, 25, 3, 14, 29]),
        classes=np.array([2, 0, 1, 0, 3]),
    )
    result = nearest_point(np.zeros((height, width, 3), np.uint8), points)
    rows, cols = np.mgrid[:height, :width]
    squared = (rows[None] - points.rows[:, None, None]) ** 2 + (
        cols[None] - points.cols[:, None, None]
    ) ** 2
    ordered = np.sort(squared, axis=0)
    unambiguous = ordered[0] < ordered[1]  # skip pixels equidistant from two points
    expected = points.classes[squared.argmin(axis=0)]
    assert unambiguous.mean() > 0.9
    assert np.array_equal(result.mask[unambiguous], expected[unambiguous])
    assert np.array_equal(result.segments[0][unambiguous], squared.argmin(axis=0)[unambiguous])


def test_nearest_point_majority_on_a_shared_pixel_and_no_points() -> None:
    points = Points(rows=np.array([2, 2, 2]), cols=np.array([3, 3, 3]), classes=np.array([1, 4, 4]))
    assert (nearest_point(np.zeros((5, 6, 3), np.uint8), points).mask == 4).all()
    empty = nearest_point(np.zeros((5, 6, 3), np.uint8), Points.empty())
    assert (empty.mask == U).all()
    assert (coralseg(np.zeros((5, 6, 3), np.uint8), Points.empty()).mask == U).all()


def test_random_walker_follows_colour_edges_where_the_nearest_point_does_not() -> None:
    image, truth = blob_scene()
    points = sample_points(truth, 12, seed=3)
    walked = random_walker_labels(image, points, RandomWalkerConfig(max_side=None))
    nearest = nearest_point(image, points)
    assert walked.mask.shape == truth.shape and walked.mask.dtype == np.uint8
    assert accuracy(walked.mask, truth) > 0.97
    assert accuracy(walked.mask, truth) > accuracy(nearest.mask, truth) + 0.05
    # On a working resolution the mask comes back at full size and still follows the edges.
    small = random_walker_labels(image, points, RandomWalkerConfig(max_side=64))
    assert small.mask.shape == truth.shape and accuracy(small.mask, truth) > 0.93


def test_random_walker_iterative_solver_approximates_the_direct_one() -> None:
    image, truth = blob_scene()
    points = sample_points(truth, 12, seed=3)
    direct = random_walker_labels(image, points, RandomWalkerConfig(max_side=None)).mask
    iterative = random_walker_labels(
        image, points, RandomWalkerConfig(max_side=None, solver="conjugate-gradient")
    ).mask
    assert accuracy(iterative, truth) > 0.97
    assert (direct == iterative).mean() > 0.99


def test_random_walker_without_points_or_with_one_class() -> None:
    image, truth = blob_scene()
    assert (random_walker_labels(image, Points.empty()).mask == U).all()
    one_class = Points(np.array([5, 90]), np.array([5, 120]), np.array([2, 2]))
    assert (random_walker_labels(image, one_class).mask == 2).all()


def test_points_outside_the_image_are_refused() -> None:
    points = Points(rows=np.array([9]), cols=np.array([0]), classes=np.array([0]))
    with pytest.raises(ValueError, match="outside"):
        nearest_point(np.zeros((5, 6, 3), np.uint8), points)


def test_registry_runs_baselines_by_name_and_names_unknown_methods() -> None:
    image, truth = blob_scene()
    points = sample_points(truth, 30, seed=0)
    registry = MethodRegistry()
    results = registry.method("nearest")([image, image], [points, points])
    assert len(results) == 2 and np.array_equal(results[0].mask, results[1].mask)
    with pytest.raises(ValueError, match="known methods"):
        registry.method("watershed")
    with pytest.raises(ValueError, match="watershed"):
        check_method_names(["nearest", "watershed"])
    assert {"coralseg", "fast-multilevel", "random-walker", "plas-ensemble"} <= set(METHOD_NAMES)


@pytest.fixture(scope="module")
def encoder():
    from plas.engine.features import build_encoder

    return build_encoder(EngineConfig(), "cpu")


def test_feature_nearest_neighbour_separates_distinct_colours(encoder) -> None:
    from plas.baselines.feature_nn import feature_nearest_neighbour

    truth = np.repeat(np.repeat(np.arange(3, dtype=np.uint8), 30)[None, :], 60, axis=0)  # [60, 90]
    one_each = Points(
        rows=np.array([30, 30, 30]), cols=np.array([15, 45, 75]), classes=np.array([0, 1, 2])
    )
    result = feature_nearest_neighbour(PALETTE[truth], one_each, encoder=encoder)
    interior = np.zeros(truth.shape, bool)
    interior[3:-3, 3:-3] = True
    for boundary in (30, 60):
        interior[:, boundary - 3 : boundary + 3] = False  # 3x3 convolutions blur edges
    assert np.array_equal(result.mask[interior], truth[interior])
    assert np.array_equal(result.segments[0][interior], truth[interior])  # point i <-> region i
    image, blobs = blob_scene()
    assert (
        accuracy(
            feature_nearest_neighbour(
                image, sample_points(blobs, 30, seed=0), encoder=encoder
            ).mask,
            blobs,
        )
        > 0.95
    )


def test_feature_xy_nearest_neighbour_tells_same_coloured_regions_apart(encoder) -> None:
    from plas.baselines.feature_nn import feature_nearest_neighbour

    truth = np.zeros((40, 80), np.uint8)
    truth[:, 40:] = 1  # one colour, two classes: only position separates them
    image = np.full((40, 80, 3), (60, 140, 90), np.uint8)
    points = Points(rows=np.array([20, 20]), cols=np.array([10, 70]), classes=np.array([0, 1]))
    joint = feature_nearest_neighbour(image, points, encoder=encoder, position_weight=1.0)
    assert accuracy(joint.mask, truth) > 0.97
    features_only = feature_nearest_neighbour(image, points, encoder=encoder)
    assert accuracy(features_only.mask, truth) < accuracy(joint.mask, truth)
    registry = MethodRegistry(encoder=encoder)
    assert np.array_equal(registry.method("feature-xy-nn")([image], [points])[0].mask, joint.mask)


def test_registry_builds_the_engine_single_and_ensemble(encoder) -> None:
    image, truth = blob_scene(48, 64)
    points = sample_points(truth, 30, seed=0)
    quick = PropagationConfig(engine=EngineConfig(max_steps=5, num_superpixels=25))
    registry = MethodRegistry(propagation=quick, encoder=encoder)
    single = registry.method("plas-single")([image, image], [points, points])
    assert len(single) == 2 and np.array_equal(single[0].mask, single[1].mask)
    assert single[0].segments.shape[0] == 1 and accuracy(single[0].mask, truth) > 0.8
    ensemble = registry.method("plas-ensemble")([image], [points])[0]
    assert ensemble.segments.shape[0] == 3 and ensemble.agreement.max() == 3
