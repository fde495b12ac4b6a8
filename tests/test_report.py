"""Percent cover with its interval, the agreement layer, point suggestions and figures."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from plas.config import EngineConfig
from plas.engine.features import build_encoder, pixel_features
from plas.labels.labelset import LabelSet
from plas.labels.masks import points_at, sample_points
from plas.labels.points import Points
from plas.report.cover import image_cover, survey_cover, wilson_interval, write_cover
from plas.report.figures import plot_disagreement
from plas.report.suggest import default_min_distance, suggest_points, suggestions_frame
from plas.report.uncertainty import agreement_table, disagreement, full_agreement_fraction

LABELS = LabelSet.from_codes(["CCA", "Porit", "Sand"])


def test_wilson_interval_matches_known_values() -> None:
    low, high = wilson_interval(np.array([5, 0, 20]), np.array([10, 20, 20]))
    assert low[0] == pytest.approx(0.2366, abs=1e-4) and high[0] == pytest.approx(0.7634, abs=1e-4)
    assert low[1] == 0.0 and high[1] == pytest.approx(3.8415 / 23.8415, abs=1e-4)
    assert high[2] == 1.0 and low[2] == pytest.approx(1 - 3.8415 / 23.8415, abs=1e-4)
    assert np.isnan(wilson_interval(np.array([0]), np.array([0]))[0][0])
    wide, _ = wilson_interval(np.array([5]), np.array([10]), confidence=0.99)
    assert wide[0] < low[0]


def test_cover_from_a_known_mask_and_points(tmp_path) -> None:
    mask = np.full((10, 10), 255, np.uint8)
    mask[:, :5] = 0  # 50 pixels
    mask[:, 5:8] = 1  # 30 pixels
    mask[:2, 8:] = 255  # 4 ignored, 16 Sand
    mask[2:, 8:] = 2
    points = Points(rows=np.arange(10), cols=np.arange(10), classes=np.array([0] * 6 + [1] * 4))
    per_image = image_cover({"a": mask, "b": mask}, {"a": points}, LABELS, "reef-1")
    a = per_image[per_image["image"] == "a"].set_index("code")
    assert a["labelled_pixels"].iloc[0] == 96
    assert a.loc["CCA", "mask_cover_percent"] == pytest.approx(100 * 50 / 96)
    assert a.loc["Sand", "mask_cover_percent"] == pytest.approx(100 * 16 / 96)
    assert a.loc["Porit", "point_cover_percent"] == pytest.approx(40.0)
    low, high = wilson_interval(np.array([4]), np.array([10]))
    assert a.loc["Porit", "point_ci_low_percent"] == pytest.approx(100 * low[0])
    assert a.loc["Porit", "point_ci_high_percent"] == pytest.approx(100 * high[0])
    assert (
        a.loc["Sand", "point_cover_percent"] == 0.0 and a.loc["Sand", "point_ci_high_percent"] > 0
    )
    b = per_image[per_image["image"] == "b"]
    assert b["point_cover_percent"].isna().all()  # a mask but no points

    per_survey = survey_cover(per_image).set_index("code")
    assert per_survey.loc["CCA", "images"] == 2
    assert per_survey.loc["CCA", "mask_cover_percent"] == pytest.approx(100 * 50 / 96)
    assert per_survey.loc["Porit", "points"] == 10  # only image a has points
    assert per_survey["mask_cover_percent"].sum() == pytest.approx(100.0)

    paths = write_cover(per_image, survey_cover(per_image), tmp_path)
    assert pd.read_parquet(paths["cover_per_image_parquet"]).shape == per_image.shape
    csv = pd.read_csv(paths["cover_per_survey_csv"])
    assert set(csv["code"]) == {"CCA", "Porit", "Sand"}
    assert paths["cover_plot"].stat().st_size > 1000


def test_agreement_fraction_and_disagreement() -> None:
    agreement = np.array([[3, 3, 2, 1], [3, 0, 3, 3]], np.uint8)
    assert full_agreement_fraction(agreement, 3) == pytest.approx(5 / 8)
    assert disagreement(agreement, 3)[0].tolist() == pytest.approx([0, 0, 1 / 3, 2 / 3])
    assert disagreement(agreement, 3)[1, 1] == 1.0
    table = agreement_table({"x": agreement}, 3)
    assert table.loc[0, "unlabelled_fraction"] == pytest.approx(1 / 8)


def _reef_with_a_small_patch() -> tuple[np.ndarray, np.ndarray]:
    """A textured blue-green image, 90x120, with one small orange patch (rows 8-19, cols 96-107),
    and its encoder features [C, H, W] from the engine's random-init encoder."""
    rng = np.random.default_rng(0)
    image = np.clip(rng.normal((40, 110, 120), 12, (90, 120, 3)), 0, 255).astype(np.uint8)
    image[8:20, 96:108] = (230, 140, 40)
    config = EngineConfig()
    return image, pixel_features(image, build_encoder(config), config, "cpu").numpy()


def test_suggestions_find_a_small_region_that_random_points_miss() -> None:
    image, features = _reef_with_a_small_patch()
    patch = np.zeros(image.shape[:2], bool)
    patch[8:20, 96:108] = True
    existing = sample_points(np.where(patch, 255, 0).astype(np.uint8), 10, seed=3)
    random_extra = sample_points(np.zeros(patch.shape, np.uint8), 6, seed=5)
    assert not patch[
        random_extra.rows, random_extra.cols
    ].any()  # 1.3 % of the image: chance misses it
    rows, cols = suggest_points(features, existing, 6)
    assert len(rows) == 6
    assert patch[rows, cols].any()


def test_suggestions_keep_away_from_points_and_are_deterministic() -> None:
    _, features = _reef_with_a_small_patch()
    existing = Points(
        rows=np.array([20, 45, 5, 80]), cols=np.array([60, 20, 5, 110]), classes=np.zeros(4)
    )
    rows, cols = suggest_points(features, existing, 8, min_distance=12.0)
    assert len(rows) == 8
    all_rows = np.concatenate([existing.rows, rows])
    all_cols = np.concatenate([existing.cols, cols])
    gaps = np.hypot(all_rows[:, None] - all_rows[None], all_cols[:, None] - all_cols[None])
    np.fill_diagonal(gaps, np.inf)
    assert gaps.min() >= 12.0  # away from existing points and from each other
    again = suggest_points(features, existing, 8, min_distance=12.0)
    assert np.array_equal(again[0], rows) and np.array_equal(again[1], cols)
    other_seed = suggest_points(features, existing, 8, min_distance=12.0, seed=1)
    assert len(other_seed[0]) == 8
    assert len(suggest_points(features, Points.empty(), 3)[0]) == 3  # an image with no points yet
    crowded = suggest_points(features, existing, 50, min_distance=40.0)
    assert 0 < len(crowded[0]) < 50  # no room left 40 px from every point
    assert default_min_distance((100, 100), 0, 4) == pytest.approx(25.0)
    frame = suggestions_frame("img.jpg", rows, cols)
    assert list(frame.columns) == ["image", "row", "column", "label_code"]


def test_points_at_labels_from_the_mask_and_drops_ignore() -> None:
    mask = np.array([[0, 1, 255], [2, 255, 1]], np.uint8)
    points = points_at(mask, np.array([0, 0, 1, 1]), np.array([1, 2, 0, 1]))
    assert points.rows.tolist() == [0, 1] and points.cols.tolist() == [1, 0]
    assert points.classes.tolist() == [1, 2]


def test_disagreement_figure_is_written(tmp_path) -> None:
    image = np.random.default_rng(0).integers(0, 255, (30, 40, 3), dtype=np.uint8)
    agreement = np.random.default_rng(1).integers(0, 4, (30, 40)).astype(np.uint8)
    path = plot_disagreement(image, agreement, 3, tmp_path / "d.png", "tile")
    assert path.stat().st_size > 1000
