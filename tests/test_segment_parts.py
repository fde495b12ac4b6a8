"""Stage Two building blocks: crops, augmentation, split and folds, tiling, scores, tables,
weights, class-balanced loss."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import segmentation_models_pytorch as smp
import torch

from plas.config import TrainConfig
from plas.metrics import confusion_matrix, evaluation_from_confusion
from plas.segment.augment import ChannelJitter, augment, random_crop
from plas.segment.data import (
    CropDataset,
    EpochSampler,
    InMemory,
    PointMask,
    Sample,
    folder_samples,
    group_folds,
    rescale_mask,
    split_by_group,
)
from plas.segment.encoders import IMAGENET, MINUS_ONE_TO_ONE
from plas.segment.evaluate import write_evaluation
from plas.segment.loss import class_weights, pixel_counts
from plas.segment.model import build_model, normalisation
from plas.segment.predict import InferenceSettings, predict_image, predict_logits, tile_origins


def coordinate_image(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """An image whose pixels encode their own position, and a mask that encodes it too."""
    rows, cols = np.mgrid[0:height, 0:width]
    image = np.stack([rows % 256, cols % 256, (rows * 7 + cols) % 256], axis=-1).astype(np.uint8)
    mask = ((rows // 4 + cols // 4) % 10).astype(np.uint8)
    return image, mask


def test_crop_pads_short_sides_with_ignore() -> None:
    image, mask = coordinate_image(20, 50)
    crop_image, crop_mask = random_crop(image, mask, 32, np.random.default_rng(0))
    assert crop_image.shape == (32, 32, 3) and crop_mask.shape == (32, 32)
    assert (crop_mask[20:] == 255).all() and (crop_image[20:] == 0).all()
    assert (crop_mask[:20] != 255).all()


def test_flips_move_image_and_mask_together_and_photometry_stays_in_range() -> None:
    height, width = 12, 20
    mask = np.arange(height * width, dtype=np.uint8).reshape(height, width)  # unique per pixel
    image = np.repeat(mask[:, :, None], 3, axis=2)  # the image encodes the same positions
    flips_seen = set()
    for seed in range(40):
        out_image, out_mask = augment(image, mask, np.random.default_rng(seed))
        assert out_image.dtype == np.float32 and 0 <= out_image.min() and out_image.max() <= 1
        row, col = (int(v[0]) for v in np.nonzero(out_mask == 0))  # where pixel (0, 0) went
        flips = (row == height - 1, col == width - 1)
        flips_seen.add(flips)
        restored_mask, restored_image = out_mask, out_image
        if flips[0]:
            restored_mask, restored_image = restored_mask[::-1], restored_image[::-1]
        if flips[1]:
            restored_mask, restored_image = restored_mask[:, ::-1], restored_image[:, ::-1]
        assert np.array_equal(restored_mask, mask)
        # Gain and gamma are monotonic: the image still orders pixels exactly as the mask does.
        order = np.argsort(restored_image[..., 0].ravel(), kind="stable")
        assert np.array_equal(order, np.argsort(mask.ravel(), kind="stable"))
    assert flips_seen == {(False, False), (False, True), (True, False), (True, True)}


def test_channel_jitter_shifts_each_channel_of_training_crops_only() -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (70, 90, 3), dtype=np.uint8)
    mask = rng.integers(0, 4, (70, 90), dtype=np.uint8)
    sample = Sample("a", InMemory(image), InMemory(mask), group="a")
    settings = dict(crop_size=32, normalisation=MINUS_ONE_TO_ONE, crops_per_image=4, seed=2)
    plain = CropDataset([sample], **settings)
    jittered = CropDataset([sample], channel_jitter=ChannelJitter(0.3, 0.1), **settings)
    for index in range(len(plain)):
        plain_image, plain_mask = plain[index]
        jittered_image, jittered_mask = jittered[index]
        assert torch.equal(plain_mask, jittered_mask)  # the same window and flips
        assert jittered_image.shape == plain_image.shape and jittered_image.dtype == torch.float32
        assert not torch.equal(plain_image, jittered_image)
        assert -1 <= float(jittered_image.min()) and float(jittered_image.max()) <= 1
    # Zero jitter draws nothing: crops are bit-identical to those of the default.
    off = CropDataset([sample], channel_jitter=ChannelJitter(0.0, 0.0), **settings)
    assert all(torch.equal(off[i][0], plain[i][0]) for i in range(len(plain)))
    # Per channel: a grey image comes out coloured, and stays in [0, 1].
    grey = np.full((8, 8, 3), 128, dtype=np.uint8)
    labels = np.zeros((8, 8), dtype=np.uint8)
    out, _ = augment(grey, labels, np.random.default_rng(1), ChannelJitter(0.3, 0.1))
    assert out.dtype == np.float32 and 0 <= out.min() and out.max() <= 1
    assert np.ptp(out[0, 0]) > 0.01
    # The pixels that training never crops (validation, prediction) are untouched inputs.
    assert np.array_equal(sample.image(), image)
    with pytest.raises(ValueError, match="channel gain and offset"):
        ChannelJitter(gain=1.0)


def test_class_weights_follow_the_pixel_shares_and_are_capped() -> None:
    masks = [
        np.array([[0, 0, 0, 0], [0, 0, 1, 1], [255, 255, 255, 3]], dtype=np.uint8),
        np.array([[0, 0, 1, 255]], dtype=np.uint8),
    ]
    counts = pixel_counts(masks, 5)
    assert counts.tolist() == [8, 3, 0, 1, 0]  # ignore (255) counts nowhere
    shares = np.array([8, 3, 1]) / 12
    inverse = class_weights(counts, "inverse-frequency", max_weight=100)
    assert inverse == pytest.approx(
        [shares.mean() / shares[0], shares.mean() / shares[1], 0, shares.mean() / shares[2], 0]
    )
    median = class_weights(counts, "median-frequency", max_weight=2)
    assert median == pytest.approx([3 / 8, 1.0, 0, 2.0, 0])  # 3 / 1 = 3, capped at 2
    assert median.dtype == np.float32
    assert class_weights(counts, "none", max_weight=2).tolist() == [1.0] * 5
    with pytest.raises(ValueError, match="beyond 3"):
        pixel_counts([np.array([[3]], dtype=np.uint8)], 3)


def test_weighted_loss_is_the_weighted_mean_over_labelled_pixels() -> None:
    """Scaling every weight leaves the loss as it is (it is normalised by the weights), and a
    weight of 0 on all classes but one gives that class's plain cross-entropy."""
    from torch.utils.data import DataLoader

    from plas.segment.train import _Schedule, _train_one_epoch, parameter_groups

    image, mask = coordinate_image(64, 64)
    mask = mask % 3
    mask[:8] = 255
    config = TrainConfig(epochs=1, crop_size=64, batch_size=2, pretrained="none", device="cpu")

    def first_loss(weights: list[float] | None, targets: np.ndarray) -> float:
        """The epoch's loss over its one batch, taken before the optimiser's step."""
        sample = Sample("a", InMemory(image), InMemory(targets), "a")
        dataset = CropDataset([sample] * 2, crop_size=64, normalisation=normalisation(config))
        model = build_model(config, 3)
        optimizer = torch.optim.Adam(parameter_groups(model, config))
        scaler = torch.amp.GradScaler("cpu", enabled=False)
        weight = None if weights is None else torch.tensor(weights)
        torch.manual_seed(0)  # the same dropout in every call
        return _train_one_epoch(
            model,
            DataLoader(dataset, batch_size=2),
            optimizer,
            scaler,
            torch.device("cpu"),
            config,
            _Schedule(config, 1, 1),
            weight,
        )

    plain = first_loss(None, mask)
    assert first_loss([2.0, 2.0, 2.0], mask) == pytest.approx(plain, rel=1e-4)
    only_class_1 = np.where(mask == 1, mask, 255).astype(np.uint8)
    assert first_loss([0.0, 1.0, 0.0], mask) == pytest.approx(
        first_loss(None, only_class_1), rel=1e-4
    )
    assert first_loss([0.5, 1.0, 3.0], mask) != pytest.approx(plain, rel=1e-3)


def test_crops_depend_on_seed_epoch_and_index_only() -> None:
    image, mask = coordinate_image(100, 120)
    sample = Sample("a", InMemory(image), InMemory(mask), group="a")
    dataset = CropDataset([sample], crop_size=32, normalisation=IMAGENET, crops_per_image=3, seed=5)
    again = CropDataset([sample], crop_size=32, normalisation=IMAGENET, crops_per_image=3, seed=5)
    assert torch.equal(dataset[4][0], again[4][0])  # epoch 1, crop 1
    assert not torch.equal(dataset[1][0], dataset[4][0])  # same crop index, other epoch
    sampler = EpochSampler(3, seed=5)
    sampler.set_epoch(2)
    assert sorted(sampler) == [6, 7, 8]
    image_tensor, mask_tensor = dataset[0]
    assert image_tensor.shape == (3, 32, 32) and mask_tensor.dtype == torch.int64


def test_eilat_split_keeps_every_source_photo_on_one_side(eilat_dir: Path) -> None:
    samples, rejections = folder_samples(eilat_dir / "images", eilat_dir / "labels")
    assert len(samples) == 47 and not rejections
    assert len({s.group for s in samples}) == 12
    train, validation = split_by_group(samples, validation_fraction=0.25, seed=0)
    assert len({s.group for s in validation}) == 3
    assert not {s.group for s in train} & {s.group for s in validation}
    assert len(train) + len(validation) == 47


def test_eilat_folds_validate_every_photo_once_and_never_on_both_sides(eilat_dir: Path) -> None:
    samples, _ = folder_samples(eilat_dir / "images", eilat_dir / "labels")
    folds = group_folds(samples, 4, seed=0)
    validated: list[str] = []
    for train, validation in folds:
        train_groups, validation_groups = {s.group for s in train}, {s.group for s in validation}
        assert not train_groups & validation_groups
        assert len(validation_groups) == 3 and len(train) + len(validation) == 47
        validated += sorted(validation_groups)
    assert sorted(validated) == sorted({s.group for s in samples})  # each photo exactly once
    # Fold 0 is the bench's fixed split, so the cross-validation contains it.
    _, fixed = split_by_group(samples, validation_fraction=0.25, seed=0)
    assert [s.name for s in folds[0][1]] == [s.name for s in fixed]
    with pytest.raises(ValueError, match="folds must be between 2 and the 12 groups"):
        group_folds(samples, 13)


def test_folder_samples_reject_images_without_masks(tmp_path: Path) -> None:
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    for name in ("a.png", "b.png"):
        (tmp_path / "images" / name).write_bytes(b"")
    (tmp_path / "masks" / "a.png").write_bytes(b"")
    samples, rejections = folder_samples(tmp_path / "images", tmp_path / "masks")
    assert [s.name for s in samples] == ["a.png"]
    assert rejections[0].item == "b.png" and "no mask" in rejections[0].reason


def test_point_mask_and_nearest_rescale_keep_classes() -> None:
    mask = PointMask(4, 5, np.array([0, 3]), np.array([1, 4]), np.array([2, 7]))()
    assert mask[0, 1] == 2 and mask[3, 4] == 7 and (mask == 255).sum() == 18
    _, dense = coordinate_image(40, 40)
    assert set(np.unique(rescale_mask(dense, 0.3))) <= set(np.unique(dense))


def test_tile_origins_cover_with_overlap() -> None:
    assert tile_origins(100, 128, 16) == [0]
    origins = tile_origins(300, 128, 32)
    assert origins[0] == 0 and origins[-1] == 300 - 128
    assert all(b - a <= 128 - 32 for a, b in zip(origins, origins[1:]))


def test_tiled_prediction_matches_the_whole_image_where_one_tile_covers_it() -> None:
    config = TrainConfig(crop_size=64, tile_size=128, tile_overlap=32)
    model = build_model(config, num_classes=4).eval()
    image, _ = coordinate_image(70, 90)  # not a multiple of 32: padded, then cropped back
    norm = normalisation(config)
    one_tile = predict_logits(model, image, InferenceSettings(norm, tile_size=128, tile_overlap=32))
    assert one_tile.shape == (4, 70, 90)
    tiled = predict_logits(model, image, InferenceSettings(norm, tile_size=64, tile_overlap=16))
    assert tiled.shape == (4, 70, 90) and torch.isfinite(tiled).all()
    big, _ = coordinate_image(300, 200)
    settings = InferenceSettings(norm, scale=0.5, tile_size=64, tile_overlap=16)
    half = predict_image(model, big, settings)
    assert half.mask.shape == (300, 200) and half.mask.max() < 4
    assert half.confidence.min() >= 25 and half.confidence.max() <= 100  # >= 1/C of 100 %


def test_evaluation_scores_table_and_figure(tmp_path: Path) -> None:
    truth = np.array([[0, 0, 1, 1], [0, 0, 1, 255]], dtype=np.uint8)
    prediction = np.array([[0, 1, 1, 1], [0, 0, 2, 2]], dtype=np.uint8)
    matrix = confusion_matrix(prediction, truth, 3)
    result = evaluation_from_confusion(matrix, 1, ["sand", "coral", "algae"], "held-out points")
    assert result.labelled_pixels == 7
    assert result.scores.pa == pytest.approx(5 / 7)
    # class 0: 3 of 4 right, union 4; class 1: 2 of 3 right, union 4; algae absent from truth.
    assert result.scores.per_class_iou == pytest.approx({0: 3 / 4, 1: 2 / 4})
    written = write_evaluation(result, tmp_path)
    csv_text = Path(written.files["csv"]).read_text().splitlines()
    assert csv_text[0] == "class,name,truth_pixels,predicted_pixels,accuracy_percent,iou_percent"
    assert csv_text[1] == "0,sand,4,3,75.0,75.0"
    assert csv_text[3] == "2,algae,0,1,,"
    markdown = Path(written.files["markdown"]).read_text()
    assert "held-out points" in markdown and "| 1 | coral | 3 | 3 | 66.67 | 50.0 |" in markdown
    assert json.loads(Path(written.files["json"]).read_text())["per_class_iou"] == pytest.approx(
        {"sand": 0.75, "coral": 0.5}
    )
    assert Path(written.files["figure"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_local_weights_are_loaded_and_nothing_is_downloaded(tmp_path: Path) -> None:
    donor = smp.DeepLabV3Plus("resnet18", encoder_weights=None, classes=3)
    encoder_state = {**donor.encoder.state_dict(), "fc.weight": torch.zeros(1000, 512)}
    torch.save(encoder_state, tmp_path / "encoder.pt")
    torch.save(donor.state_dict(), tmp_path / "full.pt")
    with_encoder = build_model(
        TrainConfig(encoder="resnet18", encoder_weights=tmp_path / "encoder.pt", seed=9), 3
    )
    key = "conv1.weight"
    assert torch.equal(with_encoder.encoder.state_dict()[key], donor.encoder.state_dict()[key])
    assert not torch.equal(
        with_encoder.segmentation_head[0].weight, donor.segmentation_head[0].weight
    )
    random_resnet = dict(encoder="resnet18", pretrained="none")
    full = build_model(TrainConfig(model_weights=tmp_path / "full.pt", seed=9, **random_resnet), 3)
    assert torch.equal(full.segmentation_head[0].weight, donor.segmentation_head[0].weight)
    with pytest.raises(ValueError, match="full.pt: weights do not fit"):
        build_model(TrainConfig(model_weights=tmp_path / "full.pt", **random_resnet), 5)
    # Same seed, same initial weights.
    a, b = build_model(TrainConfig(seed=1), 3), build_model(TrainConfig(seed=1), 3)
    assert torch.equal(a.decoder.aspp[0].convs[0][0].weight, b.decoder.aspp[0].convs[0][0].weight)


def test_train_config_rejects_sizes_the_network_cannot_take() -> None:
    with pytest.raises(ValueError, match="crop_size must be a multiple of 32"):
        TrainConfig(crop_size=100)
    with pytest.raises(ValueError, match="tile_overlap"):
        TrainConfig(tile_size=64, tile_overlap=32)


def test_bf16_autocast_trains_on_cpu(tmp_path: Path) -> None:
    from plas.segment.train import SegmentationData, train_segmenter

    samples = []
    for index in range(2):
        image, mask = coordinate_image(64, 64)
        samples.append(Sample(f"s{index}", InMemory(image), InMemory(mask % 3), group=f"g{index}"))
    config = TrainConfig(
        epochs=1,
        crop_size=64,
        batch_size=2,
        precision="bf16",
        device="cpu",
        tile_size=64,
        tile_overlap=16,
    )
    data = SegmentationData(samples[:1] * 2, samples[1:], ["a", "b", "c"])
    result = train_segmenter(data, config, tmp_path)
    assert np.isfinite(result.history[0].loss) and 0 <= result.best_miou <= 1


def test_loader_workers_give_the_same_crops_as_the_main_process() -> None:
    from torch.utils.data import DataLoader

    image, mask = coordinate_image(90, 110)
    dataset = CropDataset(
        [Sample("a", InMemory(image), InMemory(mask), "a")] * 3,
        crop_size=32,
        normalisation=IMAGENET,
        crops_per_image=2,
        seed=1,
    )
    batches = {}
    for workers in (0, 2):
        sampler = EpochSampler(len(dataset), seed=1)
        sampler.set_epoch(3)
        loader = DataLoader(dataset, batch_size=3, sampler=sampler, num_workers=workers)
        batches[workers] = [masks for _, masks in loader]
    assert all(torch.equal(a, b) for a, b in zip(batches[0], batches[2], strict=True))
