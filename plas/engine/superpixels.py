"""Superpixel centres optimised against the distortion and conflict losses (paper Sec. III).

All ensemble members of all images in a batch are independent problems, optimised together as
one ``[B * M, K, D]`` tensor (D = 2 + C_T: X, Y, then the features T). Adam and
ReduceLROnPlateau are written out per problem, because each member keeps its own learning rate
and stops on its own; a stopped problem drops out of the computation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from plas.config import EngineConfig, MemberConfig
from plas.engine.grid import Grid

ADAM_BETAS = (0.9, 0.999)  # torch.optim.Adam defaults, as the authors use
ADAM_EPS = 1e-8
PLATEAU_THRESHOLD = 1e-4  # ReduceLROnPlateau defaults: relative threshold, mode "min"
PLATEAU_EPS = 1e-8
LOGIT_RANGE = 30.0  # see floored_softmax_


@dataclass(frozen=True)
class PointFeatures:
    """The labelled pixels of every image of a batch, padded to the most points of any image.

    ``xy [B, Q, 2]``, ``features [B, Q, C_T]``, ``conflicts [B, Q, Q]`` (1 where both are real
    points of different classes), ``counts [B]`` (real points per image).
    """

    xy: torch.Tensor
    features: torch.Tensor
    conflicts: torch.Tensor
    counts: torch.Tensor

    @classmethod
    def gather(
        cls,
        xy: torch.Tensor,
        features: torch.Tensor,
        pixel_index: list[torch.Tensor],
        classes: list[torch.Tensor],
    ) -> PointFeatures:
        """From pixel-major ``xy [N, 2]``, ``features [B, N, C_T]`` and per image the flat pixel
        index and class of each point (same device)."""
        batch, _, channels = features.shape
        most = max([len(index) for index in pixel_index] + [1])
        device = features.device
        point_xy = torch.zeros(batch, most, 2, device=device)
        point_features = torch.zeros(batch, most, channels, device=device)
        conflicts = torch.zeros(batch, most, most, device=device)
        for b, (index, cls_b) in enumerate(zip(pixel_index, classes, strict=True)):
            q = len(index)
            point_xy[b, :q] = xy[index]
            point_features[b, :q] = features[b, index]
            conflicts[b, :q, :q] = (cls_b[:, None] != cls_b[None, :]).float()
        counts = torch.tensor([len(index) for index in pixel_index], device=device)
        return cls(point_xy, point_features, conflicts, counts)


def initial_centres(xy: torch.Tensor, features: torch.Tensor, grid: Grid) -> torch.Tensor:
    """Mean [X, Y, T] of each grid cell: float [B, K, 2 + C_T] from ``xy [N, 2]`` and
    ``features [B, N, C_T]``."""
    batch = features.shape[0]
    cells = grid.cell_of_pixels(features.device)  # [N]
    count = torch.bincount(cells, minlength=grid.num_cells).float()[:, None]  # [K, 1]
    xy_sum = torch.zeros(grid.num_cells, 2, device=xy.device, dtype=xy.dtype).index_add_(
        0, cells, xy
    )
    feature_sum = torch.zeros(
        batch, grid.num_cells, features.shape[2], device=features.device, dtype=features.dtype
    ).index_add_(1, cells, features)
    return torch.cat((xy_sum.expand(batch, -1, -1), feature_sum), dim=2) / count


def feature_scale(
    centres: torch.Tensor, sigma_xy: torch.Tensor, sigma_t: torch.Tensor
) -> torch.Tensor:
    """1 / sigma^2 per feature column, [A, 1, D]: sx for X, Y and st for T."""
    inv_xy = (1 / sigma_xy.square())[:, None, None]
    inv_t = (1 / sigma_t.square())[:, None, None]
    columns = torch.arange(centres.shape[2], device=centres.device)
    return torch.where(columns < 2, inv_xy, inv_t)


def floored_softmax_(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis, in place, with logits more than ``LOGIT_RANGE`` below a
    row's best raised to that floor: mu changes by < 1e-11, but no subnormal floats (also of
    products mu_a mu_b) reach the GEMMs, where the CPU runs them ~20x slower."""
    floor = logits.amax(dim=-1, keepdim=True).sub_(LOGIT_RANGE)
    torch.maximum(logits, floor, out=logits)
    return torch._softmax(logits, -1, False, out=logits)


class Scratch:
    """The [A, R, K] tensors of one loss evaluation, allocated once per optimisation and viewed
    ``[:A]`` at every step: a step then allocates nothing of that size (freed large tensors go
    back to the OS and fault in again, which cost a quarter of the time in system calls)."""

    def __init__(self, problems: int, rows: int, k: int, device: torch.device) -> None:
        self.distance = torch.empty(problems, rows, k, device=device)
        self.mu = torch.empty(problems, rows, k, device=device)
        self.work = torch.empty(problems, rows, k, device=device)

    def views(self, problems: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.distance[:problems], self.mu[:problems], self.work[:problems]


def _memberships(
    rows: torch.Tensor,
    centres: torch.Tensor,
    inv_xy: torch.Tensor,
    inv_t: torch.Tensor,
    distance: torch.Tensor,
    mu: torch.Tensor,
) -> None:
    """|F_r - S_k|^2 into ``distance`` and the soft memberships into ``mu`` (both [A, R, K]).

    The logits are -(st |F - S|^2 + (sx - st) |F_xy - S_xy|^2) / 2; dropping what is constant
    per row (it cancels in the softmax and its floor) leaves st-scaled ``distance``, a constant
    per centre and a rank-2 product in X, Y: one GEMM of full depth per call.
    ``rows [A, R, D + 1]`` (X, Y, T, then a column of ones), ``centres [A, K, D]``;
    ``inv_xy``, ``inv_t`` are 1 / sigma^2 as [A, 1, 1].
    """
    dims = centres.shape[2]
    features = rows[..., :dims]
    torch.add(
        torch.linalg.vector_norm(features, dim=-1, keepdim=True).square_(),
        centres.square().sum(-1)[:, None, :],
        out=distance,
    )
    distance.baddbmm_(features, centres.transpose(1, 2), alpha=-2)  # |F - S|^2
    xy_factor = -0.5 * (inv_xy - inv_t)  # [A, 1, 1]
    per_centre = xy_factor * centres[:, None, :, :2].square().sum(-1)  # [A, 1, K]
    torch.addcmul(per_centre, distance, -0.5 * inv_t, out=mu)
    mu.baddbmm_(rows[..., :2] * (-2 * xy_factor), centres[..., :2].transpose(1, 2))
    floored_softmax_(mu)


def _pull(coefficients: torch.Tensor, rows: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """sum_r c_rk (F_r - S_k) per centre, [A, K, D]: one GEMM, whose column of ones gives
    sum_r c_rk. ``coefficients [A, R, K]``, ``rows [A, R, D + 1]``, ``centres [A, K, D]``."""
    pulled = coefficients.transpose(1, 2) @ rows  # [A, K, D + 1]
    return pulled[..., :-1].sub_(centres * pulled[..., -1:])


def _pull_xy(coefficients: torch.Tensor, rows: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """:func:`_pull` of the X, Y columns only, [A, K, 2]."""
    pulled = coefficients.transpose(1, 2) @ rows[..., :2]  # [A, K, 2]
    return pulled.sub_(centres[..., :2] * coefficients.sum(1)[..., None])


def with_ones(rows: torch.Tensor) -> torch.Tensor:
    """``rows [A, R, D]`` with a column of ones appended: the layout the loss takes."""
    return torch.cat((rows, torch.ones_like(rows[..., :1])), dim=-1)


def loss_and_gradient(
    rows: torch.Tensor,
    point_rows: torch.Tensor,
    conflicts: torch.Tensor,
    counts: torch.Tensor,
    centres: torch.Tensor,
    sigma_xy: torch.Tensor,
    sigma_t: torch.Tensor,
    weight: torch.Tensor,
    scratch: Scratch | None = None,
    point_scratch: Scratch | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Distortion + lambda * conflict per problem, and its gradient with respect to the centres.

    Distortion: mean over the P drawn pixels and K centres of |F_p - S_i|^2 mu_pi (the authors'
    mean over the [N, K] tensor, to which lambda is calibrated). Conflict: mean over all Q x Q
    point pairs of mu_a . mu_b [class_a != class_b] (0 without points).

    The gradient is written out (softmax backward included) rather than taped. With g the loss's
    derivative by the logits, d logit_pk / d S_k = s (F_p - S_k) and d |F_p - S_k|^2 / d S_k =
    2 (S_k - F_p), so every term is sum_p c_pk (F_p - S_k) with c = s g - 2 mu / (P K): one GEMM
    over the pixels and one over the points (:func:`_pull`), plus their rank-2 X, Y parts.
    ``rows [A, P, D + 1]`` and ``point_rows [A, Q, D + 1]`` (:func:`with_ones`), ``conflicts
    [A, Q, Q]`` (symmetric, 0 for padding), ``counts [A]``, ``centres [A, K, D]``; sigmas and
    ``weight`` [A]; scratch for the pixels and for the points (:class:`Scratch`; fresh if None).
    Returns ``(loss [A], distortion [A], conflict [A], gradient [A, K, D])``.
    """
    problems, pixels = rows.shape[:2]
    k = centres.shape[1]
    norm = pixels * k
    scratch = scratch or Scratch(problems, pixels, k, rows.device)
    point_scratch = point_scratch or Scratch(problems, point_rows.shape[1], k, rows.device)
    inv_xy = (1 / sigma_xy.square()).to(rows.dtype)[:, None, None]
    inv_t = (1 / sigma_t.square()).to(rows.dtype)[:, None, None]
    distance, mu, work = scratch.views(problems)
    _memberships(rows, centres, inv_xy, inv_t, distance, mu)
    weighted = torch.mul(mu, distance, out=work)  # [A, P, K]
    row_totals = weighted.sum(-1, keepdim=True)  # [A, P, 1]
    distortion = row_totals.sum(dim=(1, 2)) / norm
    # The softmax backward of the distortion, times P K: mu (d - E_mu[d]).
    d_logits = weighted.addcmul_(mu, row_totals, value=-1)
    xy_part = _pull_xy(d_logits, rows, centres).mul_((inv_xy - inv_t) / norm)
    # c = (st d_logits - 2 mu) / (P K), as st / (P K) (d_logits - 2 mu / st).
    gradient = _pull(d_logits.addcmul_(mu, -2 / inv_t), rows, centres).mul_(inv_t / norm)
    gradient[..., :2] += xy_part

    point_distance, mu_points, _ = point_scratch.views(problems)
    _memberships(point_rows, centres, inv_xy, inv_t, point_distance, mu_points)
    pairs = counts.to(mu_points.dtype).square().clamp_min(1)[:, None, None]
    conflict_pull = conflicts @ mu_points / pairs  # [A, Q, K]
    conflict = (conflict_pull * mu_points).sum(dim=(1, 2))
    g_points = 2 * weight[:, None, None] * conflict_pull  # d (lambda conflict) / d mu_points
    d_points = mu_points * (g_points - (g_points * mu_points).sum(-1, keepdim=True))
    gradient += _pull(d_points, point_rows, centres).mul_(inv_t)
    gradient[..., :2] += _pull_xy(d_points, point_rows, centres).mul_(inv_xy - inv_t)
    return distortion + weight * conflict, distortion, conflict, gradient


def optimise_centres(
    xy: torch.Tensor,
    features: torch.Tensor,
    points: PointFeatures,
    grid: Grid,
    members: tuple[MemberConfig, ...],
    config: EngineConfig,
    seeds: list[int],
    conflict_scales: Sequence[float] | None = None,
) -> torch.Tensor:
    """Lowest-loss centres of every member of every image: float [B, M, K, 2 + C_T].

    ``conflict_scales`` (one per image, default 1) multiply every member's conflict weight: the
    density schedule (:mod:`plas.engine.density`) sets it from the image's number of points.

    Each member starts from its own copy of the grid initialisation and draws its own pixels
    each step from a generator seeded by the image's seed, so a result depends on neither the
    batch it ran in nor the other members. The best iterate is a copy, taken before the update;
    the final iterate (after the last update, which no step evaluated) is scored on one more
    draw and competes too, so the lowest-loss iterate is chosen among all of them.
    """
    batch, num_pixels, _ = features.shape
    num_members = len(members)
    device = features.device
    problems = batch * num_members
    image_of = torch.arange(batch, device=device).repeat_interleave(num_members)  # [BM]
    sigma_xy = torch.tensor([m.sigma_xy for m in members], device=device).repeat(batch)
    sigma_t = torch.tensor([m.sigma_feature for m in members], device=device).repeat(batch)
    weight = torch.tensor([m.conflict_weight for m in members], device=device).repeat(batch)
    if conflict_scales is not None:
        per_image = torch.tensor(list(conflict_scales), device=device, dtype=weight.dtype)
        weight = weight * per_image.repeat_interleave(num_members)

    centres = initial_centres(xy, features, grid).repeat_interleave(num_members, dim=0)
    draws = _pixel_draws(seeds, num_members, config, num_pixels).to(device)  # [BM, S, P]
    x_max, y_max = (grid.width - 1) * grid.x_scale, (grid.height - 1) * grid.y_scale

    flat_features = features.reshape(-1, features.shape[2])  # [B N, C_T]
    point_rows = with_ones(torch.cat((points.xy, points.features), dim=-1))  # [B, Q, D + 1]
    k, dims = centres.shape[1:]
    per_step = draws.shape[2]
    rows = torch.ones(problems, per_step, dims + 1, device=device)  # the last column stays 1
    scratch = Scratch(problems, per_step, k, device)
    point_scratch = Scratch(problems, point_rows.shape[1], k, device)

    def loss_of(active: torch.Tensor, live: torch.Tensor, pixels: torch.Tensor):
        images = image_of[active]
        drawn = _gather_rows(xy, flat_features, images, pixels, num_pixels, rows[: len(active)])
        return loss_and_gradient(
            drawn, point_rows[images], points.conflicts[images], points.counts[images], live,
            sigma_xy[active], sigma_t[active], weight[active], scratch, point_scratch,
        )  # fmt: skip

    adam = _Adam(centres)
    plateau = _Plateau(problems, config, device)
    best = centres.clone()
    best_loss = torch.full((problems,), float("inf"), device=device)
    evaluated = torch.zeros(problems, dtype=torch.long, device=device)  # draws used so far
    for step in range(1, config.max_steps + 1):
        active = torch.nonzero(~plateau.stopped).squeeze(1)  # [A]
        if active.numel() == 0:
            break
        if step % config.clamp_every == 0:
            centres[:, :, 0].clamp_(0, x_max)
            centres[:, :, 1].clamp_(0, y_max)
        live = centres[active]  # [A, K, D], a copy
        loss, _, _, gradient = loss_of(active, live, draws[active, step - 1])
        improved = loss < best_loss[active]
        best[active[improved]] = live[improved]
        best_loss[active] = torch.minimum(best_loss[active], loss)
        centres[active] = adam.step(active, live, gradient, plateau.lr[active])
        plateau.step(active, loss)
        evaluated[active] = step
    all_problems = torch.arange(problems, device=device)
    final_loss = loss_of(all_problems, centres, draws[all_problems, evaluated])[0]
    final_is_best = final_loss < best_loss
    best[final_is_best] = centres[final_is_best]
    return best.reshape(batch, num_members, *best.shape[1:])


def _gather_rows(
    xy: torch.Tensor,
    flat_features: torch.Tensor,
    images: torch.Tensor,
    pixels: torch.Tensor,
    num_pixels: int,
    out: torch.Tensor,
) -> torch.Tensor:
    """[X, Y, T] of the drawn ``pixels [A, P]`` of each problem's image ``images [A]`` into
    ``out [A, P, D + 1]`` (its last column is left as it is), from ``xy [N, 2]`` and
    ``flat_features [B * N, C_T]``."""
    flat = (images[:, None] * num_pixels + pixels).reshape(-1)
    out[..., :2] = xy[pixels]
    out[..., 2:-1] = flat_features.index_select(0, flat).view(*pixels.shape, -1)
    return out


def _pixel_draws(
    seeds: list[int], num_members: int, config: EngineConfig, num_pixels: int
) -> torch.Tensor:
    """Pixel indices for every member and step, int64 [B * M, steps + 1, P] (one more draw
    scores the final iterate), drawn uniformly (with replacement, which at 3000 of ~300k pixels
    differs from the authors' randperm by ~0.5 % repeats and lets a tiny image use the same
    code) from a CPU generator per image."""
    per_step = min(config.pixels_per_step, num_pixels)
    draws = []
    for seed in seeds:
        generator = torch.Generator().manual_seed(seed)
        shape = (num_members, config.max_steps + 1, per_step)
        draws.append(torch.randint(num_pixels, shape, generator=generator))
    return torch.cat(draws)


class _Adam:
    """torch.optim.Adam's update, per problem: each row has its own step count and lr."""

    def __init__(self, params: torch.Tensor) -> None:
        self.mean = torch.zeros_like(params)
        self.square = torch.zeros_like(params)
        self.steps = torch.zeros(params.shape[0], dtype=torch.float64, device=params.device)

    def step(
        self, rows: torch.Tensor, params: torch.Tensor, gradient: torch.Tensor, lr: torch.Tensor
    ) -> torch.Tensor:
        beta1, beta2 = ADAM_BETAS
        self.steps[rows] += 1
        mean = self.mean[rows].mul_(beta1).add_(gradient, alpha=1 - beta1)
        square = self.square[rows].mul_(beta2).addcmul_(gradient, gradient, value=1 - beta2)
        self.mean[rows], self.square[rows] = mean, square
        steps = self.steps[rows]
        correction1 = (1 - beta1**steps)[:, None, None]
        correction2 = (1 - beta2**steps)[:, None, None]
        denominator = (square.sqrt() / correction2.sqrt().to(square.dtype)).add_(ADAM_EPS)
        step_size = (lr[:, None, None] / correction1).to(params.dtype)
        return params - step_size * mean / denominator


class _Plateau:
    """ReduceLROnPlateau (mode min, relative threshold 1e-4, no cooldown) per problem, plus the
    authors' stop once the lr falls below ``stop_learning_rate``. Learning rates stay float64 so
    the decay hits the same values as Python floats do in torch's scheduler."""

    def __init__(self, problems: int, config: EngineConfig, device: torch.device) -> None:
        self.config = config
        self.lr = torch.full((problems,), config.learning_rate, dtype=torch.float64, device=device)
        self.best = torch.full((problems,), float("inf"), dtype=torch.float64, device=device)
        self.bad_steps = torch.zeros(problems, dtype=torch.long, device=device)
        self.stopped = torch.zeros(problems, dtype=torch.bool, device=device)

    def step(self, rows: torch.Tensor, loss: torch.Tensor) -> None:
        loss = loss.double()
        better = loss < self.best[rows] * (1 - PLATEAU_THRESHOLD)
        self.best[rows] = torch.where(better, loss, self.best[rows])
        bad = torch.where(better, 0, self.bad_steps[rows] + 1)
        reduce = bad > self.config.plateau_patience
        lr = self.lr[rows]
        reduced = torch.clamp_min(lr * self.config.plateau_factor, self.config.min_learning_rate)
        lr = torch.where(reduce & (lr - reduced > PLATEAU_EPS), reduced, lr)
        self.lr[rows] = lr
        self.bad_steps[rows] = torch.where(reduce, 0, bad)
        self.stopped[rows] = lr < self.config.stop_learning_rate
