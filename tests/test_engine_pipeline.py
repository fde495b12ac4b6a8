"""plas.propagate end to end on small synthetic images whose right answer is known."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import plas
from plas.config import EngineConfig, PropagationConfig
from plas.engine.features import build_encoder
from plas.engine.result import PropagationResult
from plas.labels.points import Points

# Fewer steps where the test is about plumbing, not accuracy: the suite shares 2 cores.
QUICK = EngineConfig(max_steps=8)
COLOURS = np.array([[200, 60, 40], [40, 160, 70], [60, 70, 200]], dtype=np.float64)


def regions(height: int = 60, width: int = 90) -> np.ndarray:
    """Three classes: left third, a disc on the right, the rest."""
    truth = np.full((height, width), 2, dtype=np.uint8)
    truth[:, : width // 3] = 0
    rows, cols = np.mgrid[:height, :width]
    truth[(rows - height / 2) ** 2 + (cols - 0.7 * width) ** 2 < (height / 4) ** 2] = 1
    return truth


def synthetic(truth: np.ndarray, seed: int = 0) -> np.ndarray:
    noise = np.random.default_rng(seed).normal(0, 12, truth.shape + (3,))
    return np.clip(COLOURS[truth] + noise, 0, 255).astype(np.uint8)


def sampled(truth: np.ndarray, n: int, seed: int = 0) -> Points:
    flat = np.random.default_rng(seed).choice(truth.size, n, replace=False)
    rows, cols = np.divmod(flat, truth.shape[1])
    return Points(rows, cols, truth[rows, cols])


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def encoder():
    return build_encoder(EngineConfig())


def test_recovers_known_regions_with_ensemble_and_single(encoder):
    truth = regions()
    image = synthetic(truth)
    points = sampled(truth, 40)
    for config in (PropagationConfig(), PropagationConfig(ensemble=False)):
        result = plas.propagate(image, points, config, encoder=encoder)
        assert isinstance(result, PropagationResult)
        members = len(config.active_members)
        assert result.mask.dtype == np.uint8 and result.mask.shape == truth.shape
        assert result.agreement.dtype == np.uint8 and result.agreement.max() <= members
        assert result.segments.dtype == np.int32 and result.segments.shape == (members, 60, 90)
        assert (result.mask == truth).mean() > 0.9
        assert {"features", "superpixels", "assign", "propagate", "total"} <= set(result.timings)


def test_same_seed_same_output_and_batch_equals_sequential(encoder):
    config = PropagationConfig(engine=EngineConfig(max_steps=20))
    truth_a, truth_b = regions(40, 60), regions(40, 60)[:, ::-1].copy()
    # Same-size images with different point counts share a batch; one has its own size.
    images = [synthetic(truth_a, 1), synthetic(truth_b, 2), synthetic(regions(30, 40), 3),
              synthetic(truth_a, 4)]  # fmt: skip
    points = [sampled(truth_a, 30, 1), sampled(truth_b, 30, 2), sampled(regions(30, 40), 20, 3),
              sampled(truth_a, 11, 4)]  # fmt: skip
    together = plas.propagate(images, points, config, encoder=encoder, batch_size=4)
    alone = [
        plas.propagate(i, p, config, encoder=encoder) for i, p in zip(images, points, strict=True)
    ]
    again = plas.propagate(images, points, config, encoder=encoder, batch_size=1)
    for a, b, c in zip(together, alone, again, strict=True):
        np.testing.assert_array_equal(b.mask, c.mask)
        np.testing.assert_array_equal(b.segments, c.segments)
        np.testing.assert_array_equal(b.agreement, c.agreement)
        # The encoder's convolutions round by batch size (oneDNN blocks by it: ~1e-7 of a
        # feature), which can move a pixel or two; the draws and the optimisation do not.
        assert (a.mask == b.mask).mean() > 0.999
        assert (a.segments == b.segments).mean() > 0.999


def test_two_torch_threads_run_two_images_at_once_with_the_masks_of_one_at_a_time(
    encoder, monkeypatch
):
    """On a CPU with two torch threads the engine runs two images at once, each on one thread
    of its own: same masks as one image at a time, and the caller's thread count is kept, also
    for threads started afterwards (a new thread starts with the last count set anywhere)."""
    import threading

    from plas.engine import pipeline

    config = PropagationConfig(engine=QUICK)
    truths = [regions(40, 60), regions(40, 60)[:, ::-1].copy(), regions(30, 40), regions(40, 60)]
    images = [synthetic(truth, seed) for seed, truth in enumerate(truths)]
    points = [sampled(truth, 20, seed) for seed, truth in enumerate(truths)]
    alone = [
        plas.propagate(i, p, config, encoder=encoder) for i, p in zip(images, points, strict=True)
    ]
    ran_on: list[tuple[int, int]] = []
    one_batch = pipeline._propagate_batch

    def watched(*args, **kwargs):
        ran_on.append((threading.get_ident(), torch.get_num_threads()))
        return one_batch(*args, **kwargs)

    monkeypatch.setattr(pipeline, "_propagate_batch", watched)
    torch.set_num_threads(2)
    try:
        together = plas.propagate(images, points, config, encoder=encoder)
        assert torch.get_num_threads() == 2
        started_later: list[int] = []
        later = threading.Thread(target=lambda: started_later.append(torch.get_num_threads()))
        later.start()
        later.join()
        assert started_later == [2]
    finally:
        torch.set_num_threads(1)
    assert len(ran_on) == 4 and {threads for _, threads in ran_on} == {1}
    assert len({thread for thread, _ in ran_on}) == 2
    assert threading.get_ident() not in {thread for thread, _ in ran_on}
    for a, b in zip(together, alone, strict=True):
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_array_equal(a.segments, b.segments)


def test_images_of_one_batch_draw_their_own_pixels(encoder):
    """Two identical images with the same points give identical superpixels; a different image
    of the same size draws another pixel sequence (its seed comes from its pixels)."""
    from plas.seeds import derive_seed

    truth = regions(40, 60)
    image, other = synthetic(truth, 1), synthetic(truth, 2)
    assert derive_seed(0, image) == derive_seed(0, image.copy())
    assert derive_seed(0, image) != derive_seed(0, other)
    assert derive_seed(0, image) != derive_seed(1, image)
    config = PropagationConfig(ensemble=False, engine=QUICK)
    twins = plas.propagate([image, image.copy()], [sampled(truth, 30)] * 2, config, encoder=encoder)
    np.testing.assert_array_equal(twins[0].segments, twins[1].segments)


def test_seed_changes_the_superpixels(encoder):
    truth = regions(40, 60)
    image, points = synthetic(truth), sampled(truth, 30)
    first = plas.propagate(
        image,
        points,
        PropagationConfig(engine=QUICK.model_copy(update={"seed": 1})),
        encoder=encoder,
    )
    second = plas.propagate(
        image,
        points,
        PropagationConfig(engine=QUICK.model_copy(update={"seed": 2})),
        encoder=encoder,
    )
    assert not np.array_equal(first.segments, second.segments)


@pytest.mark.parametrize("shape", [(8, 12), (12, 8), (5, 5), (1, 7), (37, 90)])
def test_tiny_and_non_square_images(encoder, shape):
    truth = regions(*shape)
    image = synthetic(truth)
    points = Points(np.array([0, shape[0] - 1]), np.array([0, shape[1] - 1]), np.array([0, 2]))
    result = plas.propagate(image, points, PropagationConfig(engine=QUICK), encoder=encoder)
    assert result.mask.shape == shape
    assert result.mask[0, 0] == 0 and result.mask[-1, -1] == 2
    assert set(np.unique(result.mask)) <= {0, 2}


def test_border_points_are_kept_including_the_origin(encoder):
    truth = np.full((60, 90), 1, dtype=np.uint8)
    truth[:6, :6] = 0  # a small corner region labelled only by the point at (0, 0)
    truth[-6:, -6:] = 2  # and one labelled only by the point at (H-1, W-1)
    image = synthetic(truth)
    inner = sampled(np.where(truth == 1, 1, 255).astype(np.uint8)[6:-6, 6:-6], 20)
    points = Points(
        np.r_[0, 59, inner.rows + 6], np.r_[0, 89, inner.cols + 6], np.r_[0, 2, np.ones(20, int)]
    )
    result = plas.propagate(image, points, encoder=encoder)
    assert result.mask[0, 0] == 0 and result.mask[59, 89] == 2
    assert result.agreement[0, 0] == 3


def test_one_class_image_is_that_class_everywhere(encoder):
    truth = regions()
    points = Points(np.array([3, 30, 50]), np.array([4, 60, 10]), np.array([7, 7, 7]))
    result = plas.propagate(
        synthetic(truth), points, PropagationConfig(engine=QUICK), encoder=encoder
    )
    assert (result.mask == 7).all() and (result.agreement == 3).all()


def test_no_points_gives_unlabelled_or_the_fallback(encoder):
    image = synthetic(regions(30, 45))
    result = plas.propagate(image, Points.empty(), PropagationConfig(engine=QUICK), encoder=encoder)
    assert (result.mask == 255).all() and (result.agreement == 0).all()
    config = PropagationConfig(engine=QUICK.model_copy(update={"fallback_class": 4}))
    result = plas.propagate(image, Points.empty(), config, encoder=encoder)
    assert (result.mask == 4).all() and (result.agreement == 0).all()


def test_fallback_class_fills_segments_without_points(encoder):
    truth = regions()
    points = Points(np.array([30]), np.array([5]), np.array([0]))  # only the left region
    config = PropagationConfig(engine=QUICK.model_copy(update={"fallback_class": 9}))
    result = plas.propagate(synthetic(truth), points, config, encoder=encoder)
    assert result.mask[30, 5] == 0
    assert (result.mask == 9).mean() > 0.5  # most superpixels hold no point


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (Points(np.array([0, 60]), np.array([0, 1]), np.array([0, 1])), "point 1: row 60"),
        (Points(np.array([0]), np.array([-1]), np.array([0])), "point 0: column -1"),
        (Points(np.array([0]), np.array([90]), np.array([0])), "point 0: column 90"),
        (Points(np.array([0, 1]), np.array([0, 1]), np.array([0, 255])), "point 1: class 255"),
        (Points(np.array([0]), np.array([0]), np.array([-3])), "point 0: class -3"),
    ],
)
def test_bad_points_name_the_point(encoder, points, message):
    with pytest.raises(ValueError, match=message):
        plas.propagate(synthetic(regions()), points, encoder=encoder)  # fails before any work


def test_bad_images_and_lengths_are_rejected(encoder):
    image = synthetic(regions())
    points = sampled(regions(), 5)
    with pytest.raises(ValueError, match="uint8 array of shape"):
        plas.propagate(image.astype(np.float32), points, encoder=encoder)
    with pytest.raises(ValueError, match="image 1: expected a uint8 array"):
        plas.propagate([image, image[..., :2]], [points, points], encoder=encoder)
    with pytest.raises(ValueError, match="2 images but 1 point sets"):
        plas.propagate([image, image], [points], encoder=encoder)


def test_max_side_optimises_small_and_assigns_full_resolution(encoder):
    truth = regions(90, 135)
    image, points = synthetic(truth), sampled(truth, 40)
    config = PropagationConfig(engine=EngineConfig(max_side=64))
    result = plas.propagate(image, points, config, encoder=encoder)
    assert result.mask.shape == truth.shape and result.segments.shape == (3, 90, 135)
    assert (result.mask == truth).mean() > 0.85


def test_fp32_and_bf16_agree(encoder):
    truth = regions()
    image, points = synthetic(truth), sampled(truth, 40)
    fp32 = plas.propagate(
        image, points, PropagationConfig(engine=EngineConfig(precision="fp32")), encoder=encoder
    )
    bf16 = plas.propagate(image, points, encoder=encoder)
    assert (fp32.mask == truth).mean() > 0.9
    assert abs((fp32.mask == truth).mean() - (bf16.mask == truth).mean()) < 0.02


def test_lab_feature_mode_and_plain_lab_run(encoder):
    truth = regions()
    image, points = synthetic(truth), sampled(truth, 40)
    for engine in (
        QUICK.model_copy(update={"feature_mode": "lab"}),
        QUICK.model_copy(update={"lab_input": "plain"}),
    ):
        result = plas.propagate(image, points, PropagationConfig(engine=engine), encoder=encoder)
        assert (result.mask == truth).mean() > 0.8


def test_default_encoder_is_built_when_none_is_given():
    truth = regions(30, 45)
    image, points = synthetic(truth), sampled(truth, 10)
    config = PropagationConfig(engine=QUICK)
    built = plas.propagate(image, points, config)
    given = plas.propagate(image, points, config, encoder=build_encoder(QUICK))
    np.testing.assert_array_equal(built.mask, given.mask)


def test_global_rng_is_left_alone(encoder):
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    truth = regions(30, 45)
    config = PropagationConfig(engine=QUICK)
    plas.propagate(synthetic(truth), sampled(truth, 10), config, encoder=build_encoder(QUICK))
    torch.testing.assert_close(torch.rand(3), expected)
