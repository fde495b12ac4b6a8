"""Engine parts, each against a direct formula, and the fixes to the authors' released code."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from skimage.color import rgb2lab
from skimage.measure import label as label_components

from plas.config import PAPER_ENSEMBLE, EngineConfig, MemberConfig
from plas.engine import propagate as propagate_module
from plas.engine.assign import (
    CANDIDATES,
    assign_pixels,
    connected_segments,
    kept_borders,
    segment_borders,
)
from plas.engine.classifier import SurveyClassifier
from plas.engine.ensemble import vote
from plas.engine.features import (
    FullResolutionFeatures,
    banded_ssn_forward,
    build_encoder,
    inference_encoder,
    pixel_features,
    pixel_xy,
    rgb_to_lab,
    standardise,
)
from plas.engine.grid import grid_for
from plas.engine.pipeline import cuda_precision
from plas.engine.propagate import (
    member_segment_means,
    segment_centroids,
    segment_classes,
    segment_means,
)
from plas.engine.superpixels import (
    PointFeatures,
    feature_scale,
    initial_centres,
    loss_and_gradient,
    optimise_centres,
    with_ones,
)
from plas.engine.survey import fit_survey_classifier

pytestmark = pytest.mark.usefixtures("one_torch_thread")


QUICK = EngineConfig(max_steps=12)


def _features(height: int, width: int, channels: int = 6, seed: int = 0) -> torch.Tensor:
    """Smooth random features [1, N, C] with edges, like an encoder's."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, channels, 4, 5, generator=g)
    smooth = F.interpolate(coarse, size=(height, width), mode="bilinear")
    return smooth.permute(0, 2, 3, 1).reshape(1, height * width, channels)


# --- features -----------------------------------------------------------------------------


def test_lab_matches_skimage_inside_and_outside_the_unit_range():
    rng = np.random.default_rng(0)
    for values in (rng.random((4, 5, 3)), rng.normal(0, 1.5, (4, 5, 3))):
        ours = rgb_to_lab(torch.from_numpy(values).permute(2, 0, 1)[None])[0].permute(1, 2, 0)
        np.testing.assert_allclose(ours.numpy(), rgb2lab(values), rtol=1e-6, atol=1e-6)


def test_each_channel_is_standardised_by_its_own_std():
    rng = np.random.default_rng(0)
    image = (
        np.stack([rng.normal(100, s, (20, 30)) for s in (5, 20, 40)], axis=-1)
        .clip(0, 255)
        .astype(np.uint8)
    )
    out = standardise(torch.from_numpy(image).permute(2, 0, 1)[None])[0]
    np.testing.assert_allclose(out.mean(dim=(1, 2)).numpy(), 0, atol=1e-5)
    # The authors divide by the red channel's std for all three: green and blue would be 4x, 8x.
    np.testing.assert_allclose(out.std(dim=(1, 2), correction=0).numpy(), 1, rtol=1e-5)


@pytest.mark.parametrize(
    ("shape", "grid_shape"),
    [
        ((460, 690), (8, 12)),
        ((480, 640), (8, 11)),
        ((500, 500), (10, 10)),
        ((690, 460), (12, 8)),
        ((8, 12), (8, 12)),
        ((3, 100), (1, 57)),
        ((1, 1), (1, 1)),
    ],
)
def test_grid_follows_aspect_ratio_and_agrees_with_scaling_and_centres(shape, grid_shape):
    grid = grid_for(*shape, 100)
    assert (grid.rows, grid.cols) == grid_shape
    features = _features(*shape, channels=3)
    xy = pixel_xy(grid, "cpu")
    centres = initial_centres(xy, features, grid)
    assert centres.shape == (1, grid.num_cells, 5)  # 88 centres at 4:3, not 12 x 8
    assert xy[:, 0].max() < grid.cols and xy[:, 1].max() < grid.rows
    cells = grid.cell_of_pixels()
    assert torch.bincount(cells, minlength=grid.num_cells).min() >= 1
    # Each centre is its cell's mean X: one X unit per cell, the scaling the losses use.
    x_sums = torch.zeros(grid.num_cells, dtype=torch.float64).index_add_(
        0, cells, xy[:, 0].double()
    )
    torch.testing.assert_close(
        centres[0, :, 0].double(), x_sums / torch.bincount(cells), rtol=1e-6, atol=1e-6
    )


def test_encoder_handles_odd_sizes_and_bf16_stays_close_to_fp32():
    config = EngineConfig()
    encoder = build_encoder(config)
    image = np.random.default_rng(0).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    fp32 = pixel_features(image, encoder, config.model_copy(update={"precision": "fp32"}), "cpu")
    bf16 = pixel_features(image, encoder, config, "cpu")
    assert fp32.shape == (95, 37, 53)
    assert torch.linalg.vector_norm(fp32, dim=0).mean().item() == pytest.approx(1.0, rel=1e-5)
    assert ((bf16 - fp32).norm() / fp32.norm()).item() < 2e-2
    native_bf16 = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    requested = inference_encoder(encoder, "bf16", torch.device("cpu"))
    # bf16 only where the CPU computes in it; emulated bf16 is slower than fp32.
    assert requested.dtype == (torch.bfloat16 if native_bf16 else torch.float32)
    with torch.inference_mode():
        xylab = torch.rand(1, 5, 37, 53)
        folded = inference_encoder(encoder, "fp32", torch.device("cpu"))
        torch.testing.assert_close(folded(xylab), encoder(xylab), rtol=1e-4, atol=1e-5)


def test_fast_copy_is_made_once_and_again_when_the_weights_change():
    encoder = build_encoder(EngineConfig())
    cpu = torch.device("cpu")
    first = inference_encoder(encoder, "fp32", cpu)
    assert inference_encoder(encoder, "fp32", cpu) is first  # not copied again for every image
    xylab = torch.rand(1, 5, 24, 32)
    before = first(xylab)
    with torch.no_grad():  # as a training step or load_state_dict changes them: in place
        encoder.conv1_bn_relu_layer.conv.weight.mul_(2.0)
    second = inference_encoder(encoder, "fp32", cpu)
    assert second is not first
    with torch.inference_mode():
        torch.testing.assert_close(second(xylab), encoder.eval()(xylab), rtol=1e-4, atol=1e-5)
    assert not torch.allclose(second(xylab), before)


def test_encoder_is_seeded():
    a = build_encoder(EngineConfig(seed=3)).state_dict()
    b = build_encoder(EngineConfig(seed=3)).state_dict()
    c = build_encoder(EngineConfig(seed=4)).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_weights_load_plain_prefixed_and_wrapped(tmp_path):
    source = build_encoder(EngineConfig(seed=7))
    state = source.state_dict()
    layouts = {
        "plain.pth": state,
        "prefixed.pth": {f"CNN.{k}": v for k, v in state.items()},
        "authors.pth": {
            "net": {**{f"CNN.{k}": v for k, v in state.items()}, "other.w": torch.ones(1)}
        },
    }
    xylab = torch.rand(1, 5, 9, 11)
    with torch.inference_mode():
        expected = source(xylab)
    for name, layout in layouts.items():
        torch.save(layout, tmp_path / name)
        loaded = build_encoder(EngineConfig(seed=0, weights=tmp_path / name))
        with torch.inference_mode():
            torch.testing.assert_close(loaded(xylab), expected)


def test_mismatched_weights_are_a_clear_error(tmp_path):
    state = build_encoder(EngineConfig()).state_dict()
    broken = dict(state)
    broken.pop("conv7_relu_layer.conv.weight")
    broken["head.weight"] = torch.zeros(1)
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(
        ValueError, match=r"broken.pth.*missing keys \['conv7_relu_layer.conv.weight'\]"
    ):
        build_encoder(EngineConfig(weights=tmp_path / "broken.pth"))
    torch.save(state, tmp_path / "narrow.pth")
    with pytest.raises(ValueError, match="conv7_relu_layer.conv.weight has shape"):
        build_encoder(EngineConfig(weights=tmp_path / "narrow.pth", feature_channels=20))


def test_full_resolution_features_upsample_like_interpolate():
    low = torch.rand(7 * 9, 4)
    grid = grid_for(7, 9, 10)
    source = FullResolutionFeatures(low, grid, 20, 25)
    bands = list(source.bands(rows=6))
    ours = torch.cat([features for _, _, features in bands])
    expected = F.interpolate(low.T.reshape(1, 4, 7, 9), size=(20, 25), mode="bilinear")
    torch.testing.assert_close(ours, expected[0].reshape(4, -1).T, rtol=1e-5, atol=1e-6)
    xy = torch.cat([xy for _, xy, _ in bands]).view(20, 25, 2)
    # X, Y in the processing grid's units at each full-resolution pixel's centre.
    assert xy[0, 0, 0].item() == pytest.approx((0.5 * 9 / 25 - 0.5) * grid.x_scale)
    assert xy[19, 24, 1].item() == pytest.approx((19.5 * 7 / 20 - 0.5) * grid.y_scale)


# --- superpixels --------------------------------------------------------------------------


def _optimise(members, height=24, width=36, seed=0, engine=QUICK):
    grid = grid_for(height, width, 30)
    features = _features(height, width)
    xy = pixel_xy(grid, "cpu")
    index = torch.tensor([0, 5, 200, 431, height * width - 1])
    classes = torch.tensor([0, 1, 1, 2, 0])
    points = PointFeatures.gather(xy, features, [index], [classes])
    centres = optimise_centres(xy, features, points, grid, members, engine, [seed])
    return centres[0], initial_centres(xy, features, grid)[0]


def test_members_are_independent_of_each_other():
    a, b, c = PAPER_ENSEMBLE
    other = MemberConfig(sigma_feature=0.3, sigma_xy=0.9, conflict_weight=10.0)
    first, _ = _optimise((a, b, c))
    second, _ = _optimise((a, other, c))
    # The released code optimised one shared tensor in place: member 3 started where 2 ended.
    torch.testing.assert_close(first[0], second[0], rtol=0, atol=0)
    torch.testing.assert_close(first[2], second[2], rtol=0, atol=0)
    assert not torch.equal(first[1], second[1])


def test_best_iterate_is_a_copy_not_the_last_step():
    # A huge learning rate makes every step worse than the start: the best is the initial grid
    # (the released code aliased the live parameter and so returned the last iterate).
    diverging = QUICK.model_copy(update={"learning_rate": 50.0, "stop_learning_rate": 1e-9})
    best, start = _optimise(PAPER_ENSEMBLE[:1], engine=diverging)
    torch.testing.assert_close(best[0], start, rtol=0, atol=0)
    moving, _ = _optimise(PAPER_ENSEMBLE[:1])
    assert not torch.equal(moving[0], start)


def test_final_iterate_competes_for_the_lowest_loss():
    # One step: the loop evaluates only the start; the iterate after the update is scored on one
    # more draw and, being better, is returned (a selection among evaluated iterates only would
    # give back the initial grid).
    one_step = QUICK.model_copy(update={"max_steps": 1, "learning_rate": 0.01})
    best, start = _optimise(PAPER_ENSEMBLE[:1], engine=one_step)
    assert not torch.equal(best[0], start)
    assert (best[0] - start).abs().max() <= 0.01 + 1e-6  # one Adam step of size lr


def test_a_point_at_the_origin_counts_in_the_conflict_loss():
    grid = grid_for(10, 10, 4)
    features = _features(10, 10)
    xy = pixel_xy(grid, "cpu")
    points = PointFeatures.gather(xy, features, [torch.tensor([0, 1])], [torch.tensor([0, 1])])
    assert points.counts.tolist() == [2]
    centres = initial_centres(xy, features, grid)
    pixel = torch.cat((xy, features[0]), dim=1)[None]
    _, _, conflict, _ = loss_and_gradient(
        with_ones(pixel),
        with_ones(torch.cat((points.xy, points.features), -1)),
        points.class_slots,
        points.slots,
        points.counts,
        centres,
        torch.tensor([0.6]),
        torch.tensor([0.5]),
        torch.tensor([1.0]),
    )
    assert conflict.item() > 0.1  # the released code dropped (0, 0): no pair, conflict 0


# --- assignment ---------------------------------------------------------------------------


def _check_tiled_assignment(height: int, width: int, upsampled: bool, device: str) -> None:
    low_h, low_w = (height // 2, width // 2) if upsampled else (height, width)
    grid = grid_for(low_h, low_w, 100)
    assert grid.num_cells > CANDIDATES
    features = (_features(low_h, low_w, channels=5, seed=1)[0] * 2).to(device)
    xy = pixel_xy(grid, device)
    g = torch.Generator().manual_seed(0)
    centres = initial_centres(xy, features[None], grid).repeat(3, 1, 1)
    centres = centres + 0.3 * torch.randn(centres.shape, generator=g).to(device)
    sx = torch.tensor([m.sigma_xy for m in PAPER_ENSEMBLE], device=device)
    st = torch.tensor([m.sigma_feature for m in PAPER_ENSEMBLE], device=device)
    source = FullResolutionFeatures(features, grid, height, width)
    with cuda_precision(torch.device(device)):  # the engine's precision settings
        labels = assign_pixels(source, centres, sx, st)  # [3, N]
    full = torch.cat([torch.cat((b_xy, b_f), 1) for _, b_xy, b_f in source.bands(rows=height)])
    # The paper's membership, with explicit distances: softmax is monotone, so argmax it.
    scale = feature_scale(centres, sx, st)  # [3, 1, D]
    logits = -0.5 * ((full[None, :, None, :] - centres[:, None]) ** 2 * scale[:, :, None]).sum(-1)
    chosen = logits.gather(2, labels[..., None].long())[..., 0]
    torch.testing.assert_close(chosen, logits.amax(-1), rtol=0, atol=1e-4)  # only exact ties differ
    assert (labels == logits.argmax(-1)).float().mean() > 0.999


@pytest.mark.parametrize("upsampled", [False, True])
def test_tiled_assignment_equals_the_full_argmax(upsampled):
    _check_tiled_assignment(70, 101, upsampled, "cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("upsampled", [False, True])
def test_tiled_assignment_equals_the_full_argmax_on_cuda(upsampled):
    """On CUDA the engine allows TF32 for convolutions only: the assignment's matmuls keep the
    fp32 accuracy its certificate margin was sized for."""
    torch.backends.cuda.matmul.allow_tf32 = True  # a caller's global setting must not leak in
    try:
        with cuda_precision(torch.device("cuda")):
            assert not torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
        _check_tiled_assignment(230, 345, upsampled, "cuda")
    finally:
        torch.backends.cuda.matmul.allow_tf32 = False


def test_segment_means_at_full_and_processing_resolution():
    low = torch.rand(6 * 8, 3)
    segments = torch.randint(0, 4, (12 * 16,))
    same = segment_means(segments[: 6 * 8], 4, FullResolutionFeatures(low, grid_for(6, 8, 4), 6, 8))
    for s in range(4):
        torch.testing.assert_close(same[s], low[segments[: 6 * 8] == s].mean(0))
    # Upsampled 2x: every full-resolution pixel counts with its nearest low-resolution feature.
    up = segment_means(segments, 4, FullResolutionFeatures(low, grid_for(6, 8, 4), 12, 16))
    nearest = low.view(6, 8, 3).repeat_interleave(2, 0).repeat_interleave(2, 1).reshape(-1, 3)
    for s in range(4):
        torch.testing.assert_close(up[s], nearest[segments == s].mean(0))


def test_member_means_summed_in_bands_are_each_members_means(monkeypatch):
    # Five pixels a band, so the 48-pixel image takes ten bands that both members add.
    monkeypatch.setattr(propagate_module, "BAND_BYTES", 5 * 3 * 4)
    low = torch.rand(6 * 8, 3)
    source = FullResolutionFeatures(low, grid_for(6, 8, 4), 6, 8)
    rng = np.random.default_rng(0)
    members = [rng.permutation(np.arange(6 * 8) % count).reshape(6, 8) for count in (4, 7)]
    members[1][members[1] == 2] = 3  # an id with no pixel: its mean is 0
    for segments, means in zip(members, member_segment_means(members, source), strict=True):
        flat = torch.from_numpy(segments.ravel())
        expected = [
            low[flat == s].mean(0) if (flat == s).any() else torch.zeros(3)
            for s in range(int(segments.max()) + 1)
        ]
        torch.testing.assert_close(means, torch.stack(expected))


def test_segment_centroids_are_mean_positions_in_cell_units():
    grid = grid_for(6, 8, 4)
    segments = torch.randint(0, 3, (6 * 8,))
    source = FullResolutionFeatures(torch.rand(48, 2), grid, 6, 8)
    centroids = segment_centroids(segments, 3, source)
    xy = pixel_xy(grid, "cpu")
    for s in range(3):
        torch.testing.assert_close(centroids[s], xy[segments == s].mean(0))


@pytest.mark.parametrize(("sigma_xy", "expected"), [(0.631, 0), (1e6, 1)])
def test_unlabelled_segment_takes_the_most_similar_by_the_membership_kernel(sigma_xy, expected):
    """Left (class 0, T = 0) is next to the unlabelled middle (T = 0.6); right (class 1, T = 1)
    is nearer in T but far away. Position and feature together (the member's kernel) give the
    neighbour's class; with position weightless it is the authors' T-only rule (class 1)."""
    height, width = 4, 30
    segments = np.zeros((height, width), dtype=np.int32)
    segments[:, 10:13] = 1
    segments[:, 13:] = 2
    t = torch.tensor([0.0, 0.6, 1.0])[torch.from_numpy(segments.ravel()).long()][:, None]
    source = FullResolutionFeatures(t, grid_for(height, width, 100), height, width)
    points = np.array([1 * width + 2, 2 * width + 25])
    member = MemberConfig(sigma_xy=sigma_xy, sigma_feature=0.5534)
    classes = segment_classes(segments, points, np.array([0, 1]), source, member, EngineConfig())
    assert classes.tolist() == [0, expected, 1]


def _three_segment_scene():
    """Left (class 0, T = 0), an unlabelled middle (T = 0.6), right (class 1, T = 1)."""
    height, width = 4, 30
    segments = np.zeros((height, width), dtype=np.int32)
    segments[:, 10:13] = 1
    segments[:, 13:] = 2
    t = torch.tensor([0.0, 0.6, 1.0])[torch.from_numpy(segments.ravel()).long()][:, None]
    source = FullResolutionFeatures(t, grid_for(height, width, 100), height, width)
    return segments, source, np.array([1 * width + 2, 2 * width + 25]), np.array([0, 1])


def test_features_rule_is_the_nearest_labelled_segment_in_t_alone():
    segments, source, points, classes = _three_segment_scene()
    engine = EngineConfig(unlabelled_rule="features")
    member = MemberConfig(sigma_xy=0.631, sigma_feature=0.5534)
    assert segment_classes(segments, points, classes, source, member, engine).tolist() == [0, 1, 1]


def test_graph_rule_does_not_cross_a_boundary_to_reach_a_similar_segment():
    """Seven stripes: A (class 0, T = 0) | X (T = 1.8) | a ramp of four stripes in steps of about
    0.5 | B (class 1, T = 3.72). X is nearer A in T and in position, so the similarity and features
    rules name class 0; but A and X differ sharply while every step from X to B is small, so a
    walk over touching segments reaches B first: the graph gives X and the ramp class 1. A
    segment that touches no labelled part keeps the similarity rule's class."""
    height, width = 6, 70
    segments = np.repeat(np.arange(7, dtype=np.int32), 10)[None, :].repeat(height, axis=0)
    values = torch.tensor([0.0, 1.8, 2.28, 2.76, 3.24, 3.72 - 0.24, 3.72])
    t = values[torch.from_numpy(segments.ravel()).long()][:, None]
    source = FullResolutionFeatures(t, grid_for(height, width, 100), height, width)
    points = np.array([2 * width + 3, 3 * width + 66])
    classes = np.array([0, 1])
    member = MemberConfig(sigma_xy=0.631, sigma_feature=0.5534)
    similar = segment_classes(segments, points, classes, source, member, EngineConfig())
    graph = EngineConfig(unlabelled_rule="graph")
    walked = segment_classes(segments, points, classes, source, member, graph)
    assert similar[1] == 0 and walked[1] == 1
    assert walked.tolist() == [0, 1, 1, 1, 1, 1, 1]
    # An island with no edge to any labelled segment (a hole inside A) keeps the kernel's class.
    island = segments.copy()
    island[2:4, 4:6] = 7
    t_island = torch.where(torch.from_numpy(island.ravel() == 7)[:, None], 50.0, t)
    source = FullResolutionFeatures(t_island, grid_for(height, width, 100), height, width)
    walked = segment_classes(island, points, classes, source, member, graph)
    kernel = segment_classes(island, points, classes, source, member, EngineConfig())
    assert walked[7] == kernel[7]


def test_survey_rule_names_a_class_no_point_of_the_image_hit():
    """Other images of the survey labelled T = 0.6 as class 2: the middle becomes class 2, which
    no point of this image has; a weightless classifier leaves the kernel's choice (class 0)."""
    segments, source, points, classes = _three_segment_scene()
    rng = np.random.default_rng(0)
    survey_t = np.concatenate([rng.normal(v, 0.05, 30) for v in (0.0, 1.0, 0.6)])[:, None]
    survey_classes = np.repeat([0, 1, 2], 30)
    classifier = fit_survey_classifier(survey_t.astype(np.float32), survey_classes, 3)
    member = MemberConfig(sigma_xy=0.631, sigma_feature=0.5534)
    engine = EngineConfig(unlabelled_rule="survey", survey_weight=2.0, survey_floor=0.05)
    named = segment_classes(segments, points, classes, source, member, engine, classifier)
    assert named.tolist() == [0, 2, 1]
    silent = engine.model_copy(update={"survey_weight": 0.0})
    assert segment_classes(
        segments, points, classes, source, member, silent, classifier
    ).tolist() == [0, 0, 1]


def test_survey_classifier_round_trips_through_plain_arrays():
    rng = np.random.default_rng(1)
    features = rng.normal(size=(40, 3)).astype(np.float32)
    labels = (features[:, 0] > 0).astype(np.int64) * 3  # classes 0 and 3 of 5
    classifier = fit_survey_classifier(features, labels, 5)
    again = SurveyClassifier.from_arrays(classifier.to_arrays())
    probabilities = again.probabilities(torch.from_numpy(features))
    assert probabilities.shape == (40, 5)
    assert torch.allclose(probabilities, classifier.probabilities(torch.from_numpy(features)))
    assert probabilities[:, [1, 2, 4]].abs().max() == 0
    assert (probabilities.argmax(1).numpy() == labels).mean() > 0.9


def test_survey_classifier_refuses_a_single_class():
    with pytest.raises(ValueError, match="two classes"):
        fit_survey_classifier(np.zeros((5, 2), np.float32), np.zeros(5, np.int64), 3)


# --- connectivity -------------------------------------------------------------------------


def test_connectivity_merges_small_islands_but_never_a_labelled_one():
    labels = np.zeros((20, 20), dtype=np.int64)
    labels[:, 10:] = 1
    labels[4:6, 4:6] = 2  # island of 4 pixels, no point
    labels[14:16, 4:6] = 3  # island of 4 pixels holding a point
    labels[0, 19] = 0  # one stray pixel of label 0 inside label 1: its own component
    protected = np.array([14 * 20 + 4])
    segments = connected_segments(labels, protected, min_size=10)
    assert segments.dtype == np.int32
    assert len(np.unique(segments)) == 3  # left, right, the labelled island
    assert segments[4, 4] == segments[0, 0]
    assert segments[14, 4] != segments[0, 0]
    assert segments[0, 19] == segments[0, 10]
    # Segments are connected components: one label in two pieces gives two ids.
    split = np.zeros((5, 9), dtype=np.int64)
    split[:, 4] = 1
    assert len(np.unique(connected_segments(split, np.array([], dtype=np.int64), 0))) == 3


def test_kept_borders_are_the_rows_of_every_border_that_start_at_a_kept_segment():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 3, (30, 40))
    segments = label_components(labels, background=-1, connectivity=1) - 1  # many, small
    keep = rng.random(int(segments.max()) + 1) < 0.3
    source, target, border = segment_borders(segments)
    chosen = keep[source]
    assert chosen.any() and not chosen.all()
    for got, expected in zip(
        kept_borders(segments, keep), (source[chosen], target[chosen], border[chosen]), strict=True
    ):
        np.testing.assert_array_equal(got, expected)


# --- ensemble -----------------------------------------------------------------------------


def test_vote_majority_unlabelled_and_documented_tie_rules():
    members = np.array(
        [[0, 1, 255, 255, 1, 4], [1, 1, 255, 255, 2, 4], [2, 3, 3, 255, 255, 4]], dtype=np.uint8
    )
    winner, agreement = vote(members, "last_member")
    assert winner.tolist() == [2, 1, 3, 255, 2, 4]
    assert agreement.tolist() == [1, 2, 1, 0, 1, 3]
    winner, agreement = vote(members, "lowest_class")
    assert winner.tolist() == [0, 1, 3, 255, 1, 4]
    assert agreement.tolist() == [1, 2, 1, 0, 1, 3]


# --- density schedule ---------------------------------------------------------------------


def test_density_schedule_is_monotone_documented_and_fixed_means_one():
    from plas.engine import density

    counts = [1, 5, 10, 17, 25, 40, 50, 75, 100, 200, 300, 1000]
    factors = [density.conflict_scale(n) for n in counts]
    assert all(a <= b + 1e-12 for a, b in zip(factors, factors[1:]))
    for points, factor in density.CONFLICT_SCHEDULE:
        assert density.conflict_scale(points) == pytest.approx(factor)
        assert f"{factor:g}" in density.__doc__
    assert {density.conflict_scale(n, "fixed") for n in counts} == {1.0}


@pytest.mark.parametrize("shape", [(37, 53), (33, 65), (64, 40)])
def test_banded_last_stage_equals_the_whole_encoder(shape):
    """The CPU runs conv7 and both upsamplings in bands of rows; every value must be the one the
    whole-image forward gives up to float rounding (oneDNN may sum a thin band in another
    order), whatever the band height (odd sizes pool to ceil(H / 2))."""
    fast = inference_encoder(build_encoder(EngineConfig()), "fp32", torch.device("cpu"))
    xylab = torch.rand(1, 5, *shape).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        whole = fast.module(xylab)
        for band_rows in (1, 3, 8, 1000):
            banded = banded_ssn_forward(fast.module, xylab, band_rows)
            assert banded.is_contiguous(memory_format=torch.channels_last)
            torch.testing.assert_close(banded, whole, rtol=1e-5, atol=1e-6)
        half = banded_ssn_forward(fast.module.to(torch.bfloat16), xylab.to(torch.bfloat16), 8)
    assert half.dtype == torch.float32  # converted band by band, not in one more full copy
