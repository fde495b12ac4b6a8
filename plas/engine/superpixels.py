"""Superpixel centres optimised against the distortion and conflict losses (paper Sec. III).

All ensemble members of all images in a batch are independent problems, optimised together as
one ``[B * M, K, D]`` tensor (D = 2 + C_T: X, Y, then the features T). Adam and
ReduceLROnPlateau are written out per problem, because each member keeps its own learning rate
and stops on its own; a stopped problem drops out of the computation.
"""

from __future__ import annotations

import math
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

    ``xy [B, Q, 2]``, ``features [B, Q, C_T]``, ``class_slots [B, Q]`` (int64: 1 + the rank
    of the point's class among its image's classes, 0 for padding), ``counts [B]`` (real points
    per image) and ``slots`` (1 + the most classes of any image). Two points conflict when both
    are real and of different classes: the conflict loss sums over the pairs through per-class
    sums, without a [Q, Q] matrix (16 MB and a 0.8 GFLOP product per problem and step at 2,000
    points).
    """

    xy: torch.Tensor
    features: torch.Tensor
    class_slots: torch.Tensor
    counts: torch.Tensor
    slots: int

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
        for b, index in enumerate(pixel_index):
            point_xy[b, : len(index)] = xy[index]
            point_features[b, : len(index)] = features[b, index]
        counts = torch.tensor([len(index) for index in pixel_index], device=device)
        class_slots, slots = class_slots_of(classes, most)
        return cls(point_xy, point_features, class_slots, counts, slots)


def class_slots_of(classes: Sequence[torch.Tensor], most: int) -> tuple[torch.Tensor, int]:
    """``PointFeatures.class_slots [B, most]`` and ``slots`` from each image's point classes
    [Q_b]."""
    ranks = [torch.unique(image_classes, return_inverse=True)[1] for image_classes in classes]
    class_slots = torch.zeros(len(classes), most, dtype=torch.int64, device=classes[0].device)
    for b, rank in enumerate(ranks):
        class_slots[b, : len(rank)] = 1 + rank
    return class_slots, 1 + max([int(rank.max()) + 1 for rank in ranks if len(rank)] + [1])


def initial_centres(xy: torch.Tensor, features: torch.Tensor, grid: Grid) -> torch.Tensor:
    """Mean [X, Y, T] of each grid cell: float [B, K, 2 + C_T] from ``xy [N, 2]`` and
    ``features [B, N, C_T]``.

    The cells are a product of row bands and column bands, so the sums run over rows, then
    columns: each step adds whole contiguous slabs (a per-pixel scatter took twice as long).
    """
    batch = features.shape[0]
    device = features.device
    row_band, col_band = grid.row_bands(device), grid.col_bands(device)  # [H], [W]
    count = torch.outer(
        torch.bincount(row_band, minlength=grid.rows), torch.bincount(col_band, minlength=grid.cols)
    ).view(grid.num_cells, 1)

    def cell_sums(values: torch.Tensor) -> torch.Tensor:  # [B, H * W, C] -> [B, K, C]
        per_pixel = values.view(values.shape[0], grid.height, grid.width, values.shape[2])
        by_rows = values.new_zeros(values.shape[0], grid.rows, grid.width, values.shape[2])
        by_rows.index_add_(1, row_band, per_pixel)
        sums = values.new_zeros(values.shape[0], grid.rows, grid.cols, values.shape[2])
        return sums.index_add_(2, col_band, by_rows).view(values.shape[0], grid.num_cells, -1)

    xy_means = (cell_sums(xy[None]) / count).expand(batch, -1, -1)
    return torch.cat((xy_means.to(features.dtype), cell_sums(features) / count), dim=2)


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

    def views(self, problems: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.distance[:problems], self.mu[:problems]


def _memberships(
    rows: torch.Tensor,
    centres: torch.Tensor,
    inv_xy: torch.Tensor,
    inv_t: torch.Tensor,
    distance: torch.Tensor,
    mu: torch.Tensor,
) -> None:
    """st (|F_r - S_k|^2 - |F_r|^2) into ``distance`` and the soft memberships into ``mu`` (both
    [A, R, K]): one GEMM of full depth and one of depth 3.

    The logit is -(st |F - S|^2 + (sx - st) |F_xy - S_xy|^2) / 2; the per-row terms |F_r|^2
    cancel in the softmax and its floor, which leaves -distance / 2 plus a rank-3 product of
    [1, X, Y]. ``rows [A, R, 1 + D]`` (:func:`with_ones`), ``centres [A, K, D]``; ``inv_xy``,
    ``inv_t`` are 1 / sigma^2 as [A, 1, 1].
    """
    to_distance = torch.cat((centres.square().sum(-1, keepdim=True), -2 * centres), dim=-1)
    torch.bmm(rows, to_distance.transpose(1, 2).mul_(inv_t), out=distance)
    xy = centres[..., :2]
    to_xy = torch.cat((-0.5 * xy.square().sum(-1, keepdim=True), xy), dim=-1) * (inv_xy - inv_t)
    torch.baddbmm(distance, rows[..., :3], to_xy.transpose(1, 2), beta=-0.5, out=mu)
    floored_softmax_(mu)


def _pull(coefficients: torch.Tensor, rows: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """sum_r c_rk (F_r - S_k) per centre, [A, K, D]: one GEMM, whose column of ones gives
    sum_r c_rk. ``coefficients [A, R, K]``, ``rows [A, R, 1 + D]``, ``centres [A, K, D]``."""
    pulled = (rows.transpose(1, 2) @ coefficients).transpose(1, 2)  # [A, K, 1 + D]; MKL is
    return pulled[..., 1:].sub_(centres * pulled[..., :1])  # ~25 % faster in this order


def with_ones(rows: torch.Tensor) -> torch.Tensor:
    """``rows [A, R, D]`` after a column of ones: the layout [1, X, Y, T] the loss takes."""
    return torch.cat((torch.ones_like(rows[..., :1]), rows), dim=-1)


def loss_and_gradient(
    rows: torch.Tensor,
    point_rows: torch.Tensor,
    class_slots: torch.Tensor,
    slots: int,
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
    over the pixels and one over the points (:func:`_pull`). The pixels' X, Y part also needs
    mu's own pull, a GEMM three columns wide; the points' comes with their GEMM.
    ``rows [A, P, 1 + D]`` and ``point_rows [A, Q, 1 + D]`` (:func:`with_ones`),
    ``class_slots [A, Q]`` and ``slots`` (:class:`PointFeatures`), ``counts [A]``, ``centres
    [A, K, D]``; sigmas and ``weight`` [A]; scratch for the pixels and for the points
    (:class:`Scratch`; fresh if None).
    Returns ``(loss [A], distortion [A], conflict [A], gradient [A, K, D])``.
    """
    problems, pixels = rows.shape[:2]
    k = centres.shape[1]
    norm = pixels * k
    scratch = scratch or Scratch(problems, pixels, k, rows.device)
    point_scratch = point_scratch or Scratch(problems, point_rows.shape[1], k, rows.device)
    scale = feature_scale(centres, sigma_xy, sigma_t).to(rows.dtype)  # [A, 1, D]
    inv_xy, inv_t = scale[..., :1], scale[..., -1:]  # [A, 1, 1]

    distance, mu = scratch.views(problems)  # distance: st (d - |F_p|^2), d = |F_p - S_k|^2
    _memberships(rows, centres, inv_xy, inv_t, distance, mu)
    weighted = distance.mul_(mu)  # [A, P, K]
    row_totals = weighted.sum(-1, keepdim=True)  # [A, P, 1]: st (E_mu[d] - |F_p|^2)
    square_totals = torch.linalg.vector_norm(rows, dim=(1, 2)).square_() - pixels  # sum |F_p|^2
    distortion = (row_totals.sum(dim=(1, 2)) / inv_t[:, 0, 0] + square_totals) / norm
    # c P K = mu (st (d - E_mu[d]) - 2) (|F_p|^2 cancels); the X, Y part of the logits pulls
    # st mu (d - E_mu[d]) alone: c P K plus 2 mu.
    coefficients = weighted.addcmul_(mu, row_totals + 2, value=-1)
    gradient = _pull(coefficients, rows, centres).mul_(scale / inv_t)  # [A, K, D]
    mu_sums = (rows[..., :3].transpose(1, 2) @ mu).transpose(1, 2)  # [A, K, 3]: 1, X, Y
    mu_xy = mu_sums[..., 1:].sub_(centres[..., :2] * mu_sums[..., :1])
    gradient[..., :2] += mu_xy.mul_(2 * (inv_xy - inv_t) / inv_t)
    gradient.div_(norm)

    point_distance, mu_points = point_scratch.views(problems)
    _memberships(point_rows, centres, inv_xy, inv_t, point_distance, mu_points)
    pairs = counts.to(mu_points.dtype).square().clamp_min(1)[:, None, None]
    # sum_b [a, b conflict] mu_b = (sum over all real points) - (sum over a's class). The sums
    # add the points in order whatever the padding (a GEMM's order depends on its shape), so
    # a problem's result does not depend on the batch it runs in.
    flat_slots = (class_slots + slots * torch.arange(problems, device=rows.device)[:, None]).ravel()
    by_slot = mu_points.new_zeros(problems * slots, k)
    by_slot = by_slot.index_add_(0, flat_slots, mu_points.reshape(-1, k)).view(problems, slots, k)
    own = torch.gather(by_slot, 1, class_slots[..., None].expand(-1, -1, k))  # [A, Q, K]
    real = (class_slots > 0)[..., None]
    conflict_pull = (by_slot[:, 1:].sum(1, keepdim=True) - own).mul_(real).div_(pairs)
    conflict = (conflict_pull * mu_points).sum(dim=(1, 2))
    g_points = 2 * weight[:, None, None] * conflict_pull  # d (lambda conflict) / d mu_points
    d_points = mu_points * (g_points - (g_points * mu_points).sum(-1, keepdim=True))
    gradient += _pull(d_points, point_rows, centres).mul_(scale)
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
    point_rows = with_ones(torch.cat((points.xy, points.features), dim=-1))  # [B, Q, 1 + D]
    k, dims = centres.shape[1:]
    per_step = draws.shape[2]
    rows = torch.ones(problems, per_step, 1 + dims, device=device)  # the first column stays 1
    scratch = Scratch(problems, per_step, k, device)
    point_scratch = Scratch(problems, point_rows.shape[1], k, device)

    # Per-problem state, in slot order. While problems stop, the ones still running are moved
    # to the front (a stable partition, so they meet in the order they had), and every step
    # works on views [:A] instead of ~20 index copies and writes back of the running subset.
    state = {
        "point_rows": point_rows[image_of],  # [BM, Q, 1 + D]
        "class_slots": points.class_slots[image_of],
        "counts": points.counts[image_of],
        # Every step's X, Y in one gather (index_select: advanced indexing was 20x slower).
        "draw_xy": xy.index_select(0, draws.reshape(-1)).view(*draws.shape, 2),  # [BM, S, P, 2]
        "flat_draws": draws + (image_of * num_pixels)[:, None, None],  # into flat_features
        "sigma_xy": sigma_xy,
        "sigma_t": sigma_t,
        "weight": weight,
    }
    problem_of = torch.arange(problems, device=device)  # slot -> problem

    def loss_of(running: int, live: torch.Tensor, draw: int | torch.Tensor):
        if isinstance(draw, int):
            flat_pixels, pixel_xy = (
                state["flat_draws"][:running, draw],
                state["draw_xy"][:running, draw],
            )
        else:
            slots = torch.arange(running, device=device)
            flat_pixels, pixel_xy = state["flat_draws"][slots, draw], state["draw_xy"][slots, draw]
        drawn = _gather_rows(pixel_xy, flat_features, flat_pixels, rows[:running])
        return loss_and_gradient(
            drawn, state["point_rows"][:running], state["class_slots"][:running], points.slots,
            state["counts"][:running], live, state["sigma_xy"][:running],
            state["sigma_t"][:running], state["weight"][:running], scratch, point_scratch,
        )  # fmt: skip

    adam = _Adam(centres)
    plateau = _Plateau(problems, config)
    best = centres.clone()
    best_loss = [math.inf] * problems
    evaluated = [0] * problems  # draws used so far
    running = problems  # the first `running` slots have not stopped
    for step in range(1, config.max_steps + 1):
        if step % config.clamp_every == 0:  # stopped problems too: their last iterate competes
            centres[:, :, 0].clamp_(0, x_max)
            centres[:, :, 1].clamp_(0, y_max)
        live = centres[:running]  # [A, K, D]; read before the update below
        loss, _, _, gradient = loss_of(running, live, step - 1)
        losses = loss.tolist()  # the bookkeeping of a few numbers runs in Python
        improved = [slot for slot in range(running) if losses[slot] < best_loss[slot]]
        if len(improved) == running:
            best[:running] = live
        elif improved:
            best[torch.tensor(improved, device=device)] = live[improved]
        lr = torch.tensor(plateau.lr[:running], dtype=torch.float64)
        centres[:running] = adam.step(slice(0, running), live, gradient, lr.to(device), step)
        for slot, value in enumerate(losses):
            best_loss[slot] = min(best_loss[slot], value)
            evaluated[slot] = step
        plateau.step(list(range(running)), losses)
        still = [slot for slot in range(running) if not plateau.stopped[slot]]
        if len(still) < running:
            order = still + [slot for slot in range(problems) if slot not in still]
            index = torch.tensor(order, device=device)
            for name, value in state.items():
                state[name] = value[index]
            centres, best, problem_of = centres[index], best[index], problem_of[index]
            adam.permute(index)
            plateau.permute(order)
            best_loss = [best_loss[slot] for slot in order]
            evaluated = [evaluated[slot] for slot in order]
            running = len(still)
        if not running:
            break
    final_loss = loss_of(problems, centres, torch.tensor(evaluated, device=device))[0]
    final_is_best = final_loss < torch.tensor(best_loss, device=device, dtype=final_loss.dtype)
    best[final_is_best] = centres[final_is_best]
    by_problem = torch.empty_like(best)
    by_problem[problem_of] = best
    return by_problem.reshape(batch, num_members, *best.shape[1:])


def _gather_rows(
    pixel_xy: torch.Tensor,
    flat_features: torch.Tensor,
    flat_pixels: torch.Tensor,
    out: torch.Tensor,
) -> torch.Tensor:
    """[X, Y, T] of the drawn pixels into ``out [A, P, 1 + D]`` (its first column is left as
    it is): ``pixel_xy [A, P, 2]`` already gathered, T from ``flat_features [B * N, C_T]`` at
    ``flat_pixels [A, P]`` (offset by their image), gathered straight into ``out``'s T columns:
    an index_select into a fresh tensor faults its pages in again at every step (4x slower at
    9,000 rows), and one through a buffer costs a copy."""
    torch.index_select(
        flat_features, 0, flat_pixels.reshape(-1), out=out.view(-1, out.shape[-1])[:, 3:]
    )
    out[..., 1:3] = pixel_xy
    return out


def _pixel_draws(
    seeds: list[int], num_members: int, config: EngineConfig, num_pixels: int
) -> torch.Tensor:
    """Pixel indices for every member and step, int64 [B * M, steps + 1, P] (one more draw
    scores the final iterate), drawn uniformly (with replacement, which at 1000 of ~300k pixels
    differs from the authors' randperm by ~0.2 % repeats and lets a tiny image use the same
    code) from a CPU generator per image."""
    per_step = min(config.pixels_per_step, num_pixels)
    draws = []
    for seed in seeds:
        generator = torch.Generator().manual_seed(seed)
        shape = (num_members, config.max_steps + 1, per_step)
        draws.append(torch.randint(num_pixels, shape, generator=generator))
    return torch.cat(draws)


class _Adam:
    """torch.optim.Adam's update, per problem: each row has its own lr. Rows that step together
    have taken equally many steps (a problem stops for good), so the bias corrections are
    shared."""

    def __init__(self, params: torch.Tensor) -> None:
        self.mean = torch.zeros_like(params)
        self.square = torch.zeros_like(params)

    def permute(self, order: torch.Tensor) -> None:
        """Reorder the rows, as the caller reorders its problems."""
        self.mean, self.square = self.mean[order], self.square[order]

    def step(
        self,
        rows: slice | torch.Tensor,
        params: torch.Tensor,
        gradient: torch.Tensor,
        lr: torch.Tensor,
        count: int,
    ) -> torch.Tensor:
        """Updated ``params`` of ``rows`` at their ``count``-th step, with ``lr [A]``."""
        beta1, beta2 = ADAM_BETAS
        mean = self.mean[rows].mul_(beta1).add_(gradient, alpha=1 - beta1)
        square = self.square[rows].mul_(beta2).addcmul_(gradient, gradient, value=1 - beta2)
        if not isinstance(rows, slice):  # a slice updated the state in place
            self.mean[rows], self.square[rows] = mean, square
        denominator = square.sqrt().div_(math.sqrt(1 - beta2**count)).add_(ADAM_EPS)
        step_size = (lr / (1 - beta1**count)).to(params.dtype)[:, None, None]
        return params - step_size * mean / denominator


class _Plateau:
    """ReduceLROnPlateau (mode min, relative threshold 1e-4, no cooldown) per problem, plus the
    authors' stop once the lr falls below ``stop_learning_rate``. A handful of numbers per
    step, kept as Python floats: the same values torch's scheduler computes."""

    def __init__(self, problems: int, config: EngineConfig) -> None:
        self.config = config
        self.lr = [config.learning_rate] * problems
        self.best = [math.inf] * problems
        self.bad_steps = [0] * problems
        self.stopped = [False] * problems

    def permute(self, order: list[int]) -> None:
        """Reorder the rows, as the caller reorders its problems."""
        for name in ("lr", "best", "bad_steps", "stopped"):
            values = getattr(self, name)
            setattr(self, name, [values[row] for row in order])

    def step(self, rows: list[int], losses: list[float]) -> None:
        config = self.config
        for row, loss in zip(rows, losses, strict=True):
            if loss < self.best[row] * (1 - PLATEAU_THRESHOLD):
                self.best[row], self.bad_steps[row] = loss, 0
            else:
                self.bad_steps[row] += 1
            if self.bad_steps[row] > config.plateau_patience:
                reduced = max(self.lr[row] * config.plateau_factor, config.min_learning_rate)
                if self.lr[row] - reduced > PLATEAU_EPS:
                    self.lr[row] = reduced
                self.bad_steps[row] = 0
            self.stopped[row] = self.lr[row] < config.stop_learning_rate
