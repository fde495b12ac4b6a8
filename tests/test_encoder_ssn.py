"""The SSN iterations and losses against a loop-by-loop reference and finite differences, the
crops and point splits they train on, and the SSN baseline on a synthetic image."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from PIL import Image

from plas.baselines.registry import MethodRegistry
from plas.baselines.ssn import nearest_labelled
from plas.cli import main
from plas.config import EngineConfig, MemberConfig, PropagationConfig
from plas.encoder.data import EncoderSample, draw_batch
from plas.encoder.ssn import compactness_loss, label_loss, soft_superpixels
from plas.engine.features import build_encoder, pixel_xy
from plas.engine.grid import grid_for
from plas.labels import IGNORE
from plas.labels.points import Points

pytestmark = pytest.mark.usefixtures("one_torch_thread")

GRID = grid_for(4, 6, 6)  # 2 x 3 cells over 24 pixels


def tiny_features(seed: int = 0, batch: int = 2) -> torch.Tensor:
    """X, Y of the tiny grid and 3 random feature channels: float64 [B, 24, 5]."""
    generator = torch.Generator().manual_seed(seed)
    xy = pixel_xy(GRID, "cpu").double()
    features = torch.rand(
        batch, GRID.height * GRID.width, 3, generator=generator, dtype=torch.float64
    )
    return torch.cat((xy.expand(batch, -1, -1), features), dim=2)


def tiny_labels() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Classes (with unlabelled pixels and a class only in the targets), input and held-out
    pixels: [2, 24] each."""
    generator = np.random.default_rng(1)
    classes = generator.integers(0, 3, size=(2, 24))
    classes[:, ::5] = IGNORE
    classes[1, 3] = 4  # a class no source pixel has: not scored
    source = generator.random((2, 24)) < 0.5
    source[1, 3] = False
    target = ~source
    return torch.as_tensor(classes), torch.as_tensor(source), torch.as_tensor(target)


def reference_superpixels(features: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Soft k-means written out per pixel and centre: Q [N, K], S [K, D] of one image."""
    cells = GRID.cell_of_pixels().numpy()
    centres = np.stack([features[cells == k].mean(axis=0) for k in range(GRID.num_cells)])
    for _ in range(iterations):
        distance = ((features[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
        weights = np.exp(-(distance - distance.min(axis=1, keepdims=True)))
        assignment = weights / weights.sum(axis=1, keepdims=True)
        centres = np.stack(
            [
                (assignment[:, k, None] * features).sum(axis=0) / assignment[:, k].sum()
                for k in range(GRID.num_cells)
            ]
        )
    return assignment, centres


def reference_label_loss(assignment, classes, source, target) -> float:
    """Cross-entropy of each scored target pixel, reconstructed superpixel by superpixel."""
    losses = []
    for image in range(classes.shape[0]):
        q, c = assignment[image], classes[image]
        inputs = [p for p in range(len(c)) if source[image, p] and c[p] != IGNORE]
        present = {int(c[p]) for p in inputs}
        for p in range(len(c)):
            if not target[image, p] or c[p] == IGNORE or int(c[p]) not in present:
                continue
            scores = {}
            for k in range(q.shape[1]):
                mass = sum(q[s, k] for s in inputs)
                for cls in present:
                    share = sum(q[s, k] for s in inputs if c[s] == cls) / mass
                    scores[cls] = scores.get(cls, 0.0) + q[p, k] * share
            losses.append(-np.log(scores[int(c[p])] / sum(scores.values())))
    return float(np.mean(losses))


def test_iterations_and_losses_match_a_written_out_reference() -> None:
    features = tiny_features()
    classes, source, target = tiny_labels()
    superpixels = soft_superpixels(features, GRID, iterations=3)
    assignments = []
    for image in range(2):
        assignment, centres = reference_superpixels(features[image].numpy(), iterations=3)
        np.testing.assert_allclose(superpixels.assignment[image].numpy(), assignment, rtol=1e-6)
        np.testing.assert_allclose(superpixels.centres[image].numpy(), centres, rtol=1e-6)
        assignments.append(assignment)
    q = np.stack(assignments)
    points = label_loss(superpixels.assignment, classes, source, target)
    expected = reference_label_loss(q, classes.numpy(), source.numpy(), target.numpy())
    assert points.item() == pytest.approx(expected, rel=1e-6)
    labelled = classes != IGNORE
    dense = label_loss(superpixels.assignment, classes, labelled, labelled)
    assert dense.item() == pytest.approx(
        reference_label_loss(q, classes.numpy(), labelled.numpy(), labelled.numpy()), rel=1e-6
    )
    centres_xy = superpixels.centres[:, :, :2].numpy()
    compact = np.mean(((features[:, :, :2].numpy() - q @ centres_xy) ** 2).sum(axis=2))
    assert compactness_loss(features, superpixels).item() == pytest.approx(compact, rel=1e-6)


@pytest.mark.parametrize("labels", ["points", "dense"])
def test_gradient_of_the_ssn_loss_matches_finite_differences(labels: str) -> None:
    classes, source, target = tiny_labels()
    if labels == "dense":
        source = target = classes != IGNORE
    xy = tiny_features()[:, :, :2]

    def loss(pixel_features: torch.Tensor) -> torch.Tensor:
        features = torch.cat((xy, pixel_features), dim=2)
        superpixels = soft_superpixels(features, GRID, iterations=2)
        return label_loss(superpixels.assignment, classes, source, target) + 0.5 * compactness_loss(
            features, superpixels
        )

    pixel_features = tiny_features(seed=2)[:, :, 2:].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(loss, (pixel_features,), eps=1e-6, atol=1e-6)
    (gradient,) = torch.autograd.grad(loss(pixel_features), pixel_features)
    assert gradient.abs().sum() > 0


def test_label_loss_is_zero_without_anything_to_score() -> None:
    superpixels = soft_superpixels(tiny_features(), GRID, iterations=1)
    classes, source, _ = tiny_labels()
    nothing = torch.zeros_like(source)
    assert label_loss(superpixels.assignment, classes, source, nothing).item() == 0.0


def test_point_crops_split_input_from_held_out_afresh_each_iteration() -> None:
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, 40, 200), rng.integers(0, 60, 200)
    sample = EncoderSample(np.zeros((40, 60, 3), np.uint8), Points(rows, cols, rows % 3))
    first = draw_batch([sample], 32, 3, 0.25, seed=5, iteration=1)
    assert first.images.shape == (3, 32, 32, 3)
    assert first.source.shape == first.target.shape == (4, 3, 32 * 32)  # 4 parts of a quarter
    labelled = first.classes != IGNORE
    for source, target in zip(first.source, first.target):
        assert not (source & target).any()
        assert ((source | target) == labelled).all()  # each part: every other point goes in
        held = target.sum(dim=1).double() / labelled.sum(dim=1)
        assert ((held - 0.25).abs() < 0.05).all()
    assert (first.target.sum(dim=0) <= 1).all()  # no point is held out twice
    again = draw_batch([sample], 32, 3, 0.25, seed=5, iteration=1)
    assert torch.equal(again.target, first.target) and torch.equal(again.images, first.images)
    later = draw_batch([sample], 32, 3, 0.25, seed=5, iteration=2)
    assert not torch.equal(later.target, first.target)
    dense = EncoderSample(
        np.zeros((40, 60, 3), np.uint8),
        np.where(rng.random((40, 60)) < 0.1, IGNORE, 1).astype(np.uint8),
    )
    whole = draw_batch([dense], 32, 2, 0.25, seed=5, iteration=1)
    assert whole.source.shape == (1, 2, 32 * 32)
    assert torch.equal(whole.source[0], whole.classes != IGNORE)
    assert torch.equal(whole.target, whole.source)


def test_nearest_labelled_superpixel_gives_unlabelled_ones_a_class() -> None:
    labels = np.array([0, IGNORE, 1, IGNORE], np.uint8)
    centres = np.array([[0.0, 0.0], [0.2, 0.0], [5.0, 0.0], [4.0, 0.5]])
    assert nearest_labelled(labels, centres).tolist() == [0, 0, 1, 1]
    none = np.full(3, IGNORE, np.uint8)
    assert (nearest_labelled(none, centres[:3]) == IGNORE).all()


def test_ssn_baseline_follows_a_colour_edge_off_the_grid() -> None:
    """Two flat colours split at column 50 (not a cell boundary of the 12 x 8 grid), one point
    on each side: every pixel away from the edge gets its side's class, superpixels without a
    point included. A narrow feature bandwidth lets colour outweigh position, as a trained
    encoder does (at the paper's 0.55 the random encoder's superpixels stay near the grid)."""
    rng = np.random.default_rng(0)
    image = np.empty((60, 90, 3), np.float64)
    image[:, :50] = (190, 70, 40)
    image[:, 50:] = (40, 100, 200)
    image = np.clip(image + rng.normal(0, 3, image.shape), 0, 255).astype(np.uint8)
    truth = np.zeros((60, 90), np.uint8)
    truth[:, 50:] = 1
    points = Points(np.array([30, 30]), np.array([10, 80]), np.array([0, 1]))
    narrow = PropagationConfig(single=MemberConfig(sigma_feature=0.2))
    result = MethodRegistry(propagation=narrow).method("ssn")([image], [points])[0]
    assert result.mask.shape == truth.shape and result.segments.shape == (1, 60, 90)
    assert len(np.unique(result.segments)) > 50  # most superpixels hold no point
    away = np.abs(np.arange(90) - 49.5) > 3
    assert (result.mask == truth)[:, away].all()
    assert (result.mask == truth).mean() > 0.98
    wide = MethodRegistry().method("ssn")([image], [points])[0]
    assert (wide.mask == truth).mean() < (result.mask == truth).mean()


def test_benchmark_weights_reach_the_ssn_and_plas_rows(eilat_dir: Path, tmp_path: Path) -> None:
    """`plas benchmark --weights` changes the rows that use the encoder and no other."""
    for sub in ("images", "masks"):
        (tmp_path / sub).mkdir()
    for name in ("1v6kubz3rj00.png", "LFT_0178.JPG01.png"):
        image = Image.open(eilat_dir / "images" / name).convert("RGB")
        image.resize((138, 92), Image.Resampling.BOX).save(tmp_path / "images" / name)
        mask = Image.open(eilat_dir / "labels" / name)
        mask.resize((138, 92), Image.Resampling.NEAREST).save(tmp_path / "masks" / name)
    weights = tmp_path / "other-seed.pt"
    torch.save(build_encoder(EngineConfig(seed=7)).state_dict(), weights)
    args = [
        "benchmark",
        "--images",
        str(tmp_path / "images"),
        "--masks",
        str(tmp_path / "masks"),
        "--labelset",
        str(eilat_dir / "legend.txt"),
        "--methods",
        "ssn,plas-single,nearest",
        "--points",
        "25",
        "--grid-images",
        "0",
    ]
    assert main([*args, "--out", str(tmp_path / "random")]) == 0
    assert main([*args, "--out", str(tmp_path / "weights"), "--weights", str(weights)]) == 0
    random, loaded = (
        pd.read_parquet(tmp_path / run / "benchmark.parquet").set_index("method")["miou"]
        for run in ("random", "weights")
    )
    assert random["nearest"] == loaded["nearest"]
    assert random["ssn"] != loaded["ssn"] and random["plas-single"] != loaded["plas-single"]
