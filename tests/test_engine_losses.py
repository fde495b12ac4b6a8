"""Loss terms, their hand-written gradient, and the optimiser pieces against direct formulas."""

from __future__ import annotations

import math

import pytest
import torch

from plas.config import EngineConfig
from plas.engine.superpixels import _Adam, _Plateau, class_slots_of, loss_and_gradient, with_ones

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(autouse=True)
def float64():
    """Compare formulas in double precision, so only a real difference shows."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def _direct(features, point_features, classes, centres, sx, st, lam):
    """The paper's formulas, term by term, with explicit distances (one problem)."""
    d_xy = ((features[:, None, :2] - centres[None, :, :2]) ** 2).sum(-1)  # [P, K]
    d_t = ((features[:, None, 2:] - centres[None, :, 2:]) ** 2).sum(-1)
    mu = torch.softmax(-d_xy / (2 * sx**2) - d_t / (2 * st**2), dim=1)
    distortion = (mu * (d_xy + d_t)).mean()
    q_xy = ((point_features[:, None, :2] - centres[None, :, :2]) ** 2).sum(-1)
    q_t = ((point_features[:, None, 2:] - centres[None, :, 2:]) ** 2).sum(-1)
    mu_q = torch.softmax(-q_xy / (2 * sx**2) - q_t / (2 * st**2), dim=1)
    q = len(classes)
    conflict = (
        sum(
            float(classes[a] != classes[b]) * (mu_q[a] @ mu_q[b])
            for a in range(q)
            for b in range(q)
        )
        / q**2
    )
    return distortion + lam * conflict, distortion, conflict


def _problem(seed: int, p=40, q=7, k=5, c=4):
    g = torch.Generator().manual_seed(seed)
    features = torch.rand(p, 2 + c, generator=g) * torch.tensor([3.0, 2.0] + [1.0] * c)
    point_features = torch.rand(q, 2 + c, generator=g) * torch.tensor([3.0, 2.0] + [1.0] * c)
    classes = torch.randint(0, 3, (q,), generator=g)
    centres = torch.rand(k, 2 + c, generator=g) * torch.tensor([3.0, 2.0] + [1.0] * c)
    return features, point_features, classes, centres


def test_each_loss_term_and_gradient_match_the_direct_formula():
    members = [(0.5539, 0.5597, 1500.0), (0.846, 0.5309, 1590.0), (0.553, 0.631, 1140.0)]
    problems = [_problem(seed) for seed in range(3)]
    features = torch.stack([p[0] for p in problems])
    points = torch.stack([p[1] for p in problems])
    classes = torch.stack([p[2] for p in problems])
    centres = torch.stack([p[3] for p in problems])
    class_slots, slots = class_slots_of(list(classes), classes.shape[1])
    st = torch.tensor([m[0] for m in members])
    sx = torch.tensor([m[1] for m in members])
    lam = torch.tensor([m[2] for m in members])
    counts = torch.full((3,), classes.shape[1])
    loss, distortion, conflict, gradient = loss_and_gradient(
        with_ones(features), with_ones(points), class_slots, slots, counts, centres, sx, st, lam
    )
    for a in range(3):
        live = centres[a].clone().requires_grad_()
        want, want_d, want_c = _direct(
            features[a], points[a], classes[a], live, sx[a], st[a], lam[a]
        )
        (want_grad,) = torch.autograd.grad(want, live)
        assert distortion[a].item() == pytest.approx(want_d.item(), rel=1e-9)
        assert conflict[a].item() == pytest.approx(want_c.item(), rel=1e-9)
        assert loss[a].item() == pytest.approx(want.item(), rel=1e-9)
        torch.testing.assert_close(gradient[a], want_grad, rtol=1e-7, atol=1e-10)


def test_conflict_ignores_padding_and_same_class_pairs():
    features, points, classes, centres = _problem(0, q=4)
    same = class_slots_of([torch.zeros(4, dtype=torch.long)], 6)  # two padding rows
    padded = torch.cat((points, torch.rand(2, points.shape[1])))[None]
    _, _, conflict, _ = loss_and_gradient(
        with_ones(features[None]),
        with_ones(padded),
        *same,
        torch.tensor([4]),
        centres[None],
        torch.tensor([0.6]),
        torch.tensor([0.5]),
        torch.tensor([1000.0]),
    )
    assert conflict.item() == 0.0
    # The padded problem's conflict equals the unpadded one's.
    mixed = class_slots_of([classes[:4]], 6)
    _, _, padded_conflict, _ = loss_and_gradient(
        with_ones(features[None]),
        with_ones(padded),
        *mixed,
        torch.tensor([4]),
        centres[None],
        torch.tensor([0.6]),
        torch.tensor([0.5]),
        torch.tensor([1000.0]),
    )
    _, _, want, _ = loss_and_gradient(
        with_ones(features[None]),
        with_ones(points[None, :4]),
        mixed[0][:, :4],
        mixed[1],
        torch.tensor([4]),
        centres[None],
        torch.tensor([0.6]),
        torch.tensor([0.5]),
        torch.tensor([1000.0]),
    )
    assert padded_conflict.item() == pytest.approx(want.item(), rel=1e-12)


def test_adam_matches_torch_adam_per_row_with_its_own_lr():
    g = torch.Generator().manual_seed(1)
    start = torch.randn(2, 3, 4, generator=g)
    grads = [torch.randn(2, 3, 4, generator=g) for _ in range(5)]
    lrs = torch.tensor([0.1, 0.01], dtype=torch.float64)
    ours = _Adam(start)
    params = start.clone()
    for count, grad in enumerate(grads, start=1):
        params = ours.step(torch.arange(2), params, grad, lrs, count)
    for row in range(2):
        reference = start[row].clone().requires_grad_()
        optimiser = torch.optim.Adam([reference], lr=float(lrs[row]))
        for grad in grads:
            reference.grad = grad[row].clone()
            optimiser.step()
        torch.testing.assert_close(params[row], reference.detach(), rtol=1e-12, atol=1e-12)


def test_plateau_matches_torch_scheduler_and_stops_below_threshold():
    config = EngineConfig()
    losses = [5.0, 4.0, 4.2, 4.1, 3.0, 3.5, 3.6, 3.7, 2.0, 2.5, 2.6, 2.7, 2.8, 2.9]
    ours = _Plateau(1, config)
    param = torch.zeros(1, requires_grad=True)
    optimiser = torch.optim.Adam([param], lr=config.learning_rate)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimiser,
        factor=config.plateau_factor,
        patience=config.plateau_patience,
        min_lr=config.min_learning_rate,
    )
    for value in losses:
        ours.step([0], [value])
        scheduler.step(value)
        lr = optimiser.param_groups[0]["lr"]
        assert ours.lr[0] == lr
        assert bool(ours.stopped[0]) == (lr < config.stop_learning_rate)
    assert bool(ours.stopped[0]) and math.isclose(lr, 1e-4)
