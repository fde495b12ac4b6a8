"""``plas.propagate``: sparse point labels -> dense masks, for one image or many.

Images of equal size are batched (encoder, losses and assignment carry a batch dimension);
different sizes form separate batches. Each image's random draws come from its own generator
seeded from ``config.engine.seed`` and the image's pixels, so a result is the same alone or in any
batch, and two images of one batch never share a pixel sequence.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np
import torch
from torch import nn

from plas.config import EngineConfig, MemberConfig, PropagationConfig
from plas.engine.assign import assign_pixels, connected_segments
from plas.engine.classifier import SurveyClassifier
from plas.engine.density import conflict_scale
from plas.engine.ensemble import vote
from plas.engine.features import (
    FullResolutionFeatures,
    InferenceEncoder,
    build_encoder,
    encode,
    inference_encoder,
    pixel_xy,
    processing_size,
    resize_to_processing,
    scaled_point_index,
)
from plas.engine.grid import grid_for
from plas.engine.propagate import member_segment_means, segment_classes
from plas.engine.result import PropagationResult
from plas.engine.superpixels import PointFeatures, optimise_centres
from plas.engine.survey import survey_channels, survey_source
from plas.labels import IGNORE
from plas.labels.points import Points
from plas.seeds import derive_seed

MAX_CLASS = IGNORE - 1
CUDA_BATCH_SIZE = 8


def default_batch_size(device: str | torch.device) -> int:
    """Images per engine pass when the caller does not say: one on a CPU, where a batch only
    adds memory traffic (EilatMixx 690x460, ensemble, one thread on a Skylake Xeon: 4.84 s/image
    at batch 1, 5.76 at batch 4, same masks), and ``CUDA_BATCH_SIZE`` on a GPU."""
    return CUDA_BATCH_SIZE if torch.device(device).type == "cuda" else 1


def propagate(
    images: np.ndarray | Sequence[np.ndarray],
    points: Points | Sequence[Points],
    config: PropagationConfig = PropagationConfig(),
    *,
    device: str | torch.device = "cpu",
    encoder: nn.Module | None = None,
    batch_size: int | None = None,
    survey_classifier: SurveyClassifier | None = None,
) -> PropagationResult | list[PropagationResult]:
    """Dense masks from point labels: one uint8 [H, W, 3] image and its ``Points`` give one
    result; sequences (sizes may differ) give a list in the same order.

    ``encoder`` lets a worker build the encoder once (:func:`build_encoder`) for many calls.
    ``batch_size``: images of one size per engine pass (default :func:`default_batch_size`).
    ``survey_classifier`` is required by ``engine.unlabelled_rule: survey``
    (:func:`plas.engine.survey.fit_survey_classifier`, fitted once per survey).
    Raises ValueError naming the image and point for malformed input.
    """
    single = isinstance(images, np.ndarray)
    image_list = [images] if single else list(images)
    point_list = [points] if single else list(points)
    if len(image_list) != len(point_list):
        raise ValueError(
            f"got {len(image_list)} images but {len(point_list)} point sets: one per image expected"
        )
    for index, (image, image_points) in enumerate(zip(image_list, point_list, strict=True)):
        _validate(index, image, image_points)
    batch_size = default_batch_size(device) if batch_size is None else batch_size
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if config.engine.unlabelled_rule == "auto":
        raise ValueError(
            "unlabelled_rule 'auto' is a survey's choice, not a rule: resolve it first with "
            "plas.engine.auto.choice.choose_settings (the flows and plas.stage_one do)"
        )
    if config.engine.unlabelled_rule == "survey" and survey_classifier is None:
        raise ValueError(
            "unlabelled_rule 'survey' needs a survey_classifier: fit one on the survey's points "
            "with plas.engine.survey.fit_survey_classifier"
        )
    if config.engine.unlabelled_rule == "survey":
        _check_classifier(survey_classifier, config.engine)
    device = torch.device(device)
    if encoder is None:
        encoder = build_encoder(config.engine, device)
    fast = inference_encoder(encoder, config.engine.precision, device)

    by_size: dict[tuple[int, int], list[int]] = defaultdict(list)
    for index, image in enumerate(image_list):
        by_size[image.shape[:2]].append(index)
    batches = [
        indices[start : start + batch_size]
        for indices in by_size.values()
        for start in range(0, len(indices), batch_size)
    ]

    def run(batch: list[int]) -> list[PropagationResult]:
        return _propagate_batch(
            [image_list[i] for i in batch],
            [point_list[i] for i in batch],
            config,
            fast,
            device,
            survey_classifier,
        )

    results: list[PropagationResult | None] = [None] * len(image_list)
    with cuda_precision(device):
        for batch, outputs in zip(batches, _map_batches(run, batches, device), strict=True):
            for i, output in zip(batch, outputs, strict=True):
                results[i] = output
    return results[0] if single else results  # type: ignore[return-value]


def _check_classifier(classifier: SurveyClassifier, engine: EngineConfig) -> None:
    """A classifier fitted on other features than ``engine.survey_features`` is an error here,
    not a shape mismatch deep in a worker."""
    expected = survey_channels(engine)
    if classifier.mean.shape[0] != expected:
        raise ValueError(
            f"the survey classifier reads {classifier.mean.shape[0]} features, but "
            f"survey_features {engine.survey_features!r} gives {expected}: fit it with "
            "plas.engine.survey.point_features under the same engine settings"
        )


def images_in_flight(device: str | torch.device) -> int:
    """Batches the engine runs at once: on a CPU one per torch thread, each on one thread of
    its own, because the engine's many small operations do not scale across threads (EilatMixx
    690x460, ensemble, 2 threads on an AMD EPYC: 2.03 s/image on one image at a time against
    1.69 at one thread, while two images at once on one thread each take 1.14); on a GPU one."""
    return torch.get_num_threads() if torch.device(device).type == "cpu" else 1


def _map_batches(
    run: Callable[[list[int]], list[PropagationResult]],
    batches: list[list[int]],
    device: torch.device,
) -> list[list[PropagationResult]]:
    """``run`` over the batches, :func:`images_in_flight` at a time. torch's thread count is
    per OS thread, and a new thread starts with the last count set anywhere, so the count this
    thread had is set again afterwards."""
    threads = min(images_in_flight(device), len(batches))
    if threads <= 1:
        return [run(batch) for batch in batches]
    own_threads = torch.get_num_threads()
    try:
        with ThreadPoolExecutor(threads, initializer=torch.set_num_threads, initargs=(1,)) as pool:
            return list(pool.map(run, batches))
    finally:
        torch.set_num_threads(own_threads)


def _validate(index: int, image: object, points: object) -> None:
    where = f"image {index}"
    if not (
        isinstance(image, np.ndarray)
        and image.dtype == np.uint8
        and image.ndim == 3
        and image.shape[2] == 3
    ):
        described = (
            f"{image.dtype} array of shape {image.shape}"
            if isinstance(image, np.ndarray)
            else type(image).__name__
        )
        raise ValueError(f"{where}: expected a uint8 array of shape [H, W, 3], got {described}")
    if not isinstance(points, Points):
        kind = type(points).__name__
        raise ValueError(f"{where}: expected plas.labels.points.Points, got {kind}")
    height, width = image.shape[:2]
    for name, values, limit in (
        ("row", points.rows, height - 1),
        ("column", points.cols, width - 1),
        ("class", points.classes, MAX_CLASS),
    ):
        bad = np.flatnonzero((values < 0) | (values > limit))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"{where}, point {i}: {name} {int(values[i])} is out of range, expected 0..{limit}"
                + (" (255 means unlabelled and is not a class)" if name == "class" else "")
            )


Value = TypeVar("Value")
Output = TypeVar("Output")


def _member_masks(
    labels: np.ndarray,
    members: tuple[MemberConfig, ...],
    *,
    flat_points: np.ndarray,
    point_classes: np.ndarray,
    source: FullResolutionFeatures,
    min_size: int,
    engine: EngineConfig,
    survey_classifier: SurveyClassifier | None,
    survey_source: FullResolutionFeatures | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Every member's connected segments and mask, int32 and uint8 [M, H, W], from its pixel
    labels ``[M, H * W]``: the segments member by member, then every member's segment means in
    one pass over the features (:func:`member_segment_means`), then each member's classes."""
    shape = (source.height, source.width)
    segments = _map_members(
        lambda member_labels, _: connected_segments(
            member_labels.reshape(shape), flat_points, min_size
        ),
        list(labels),
        members,
    )
    means: list[torch.Tensor | None] = [None] * len(members)
    if engine.fallback_class is None and flat_points.size:
        means = list(member_segment_means(segments, source))

    def mask_of(member_index: int, member: MemberConfig) -> np.ndarray:
        member_segments = segments[member_index]
        classes = segment_classes(
            member_segments, flat_points, point_classes, source, member, engine,
            survey_classifier, survey_source, means[member_index],
        )  # fmt: skip
        return classes[member_segments]

    masks = _map_members(mask_of, list(range(len(members))), members)
    return np.stack(segments), np.stack(masks)


def _map_members(
    function: Callable[[Value, MemberConfig], Output],
    values: list[Value],
    members: tuple[MemberConfig, ...],
) -> list[Output]:
    """``function(values[m], members[m])`` for every member, on up to torch's thread count of
    threads: segments and their classes are single-threaded NumPy and SciPy work that releases
    the GIL, so members overlap on the cores the GEMMs use (each pool thread runs torch on one
    thread of its own)."""
    workers = min(len(members), torch.get_num_threads())
    if workers <= 1:
        return [function(value, member) for value, member in zip(values, members, strict=True)]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(function, values, members))


@contextlib.contextmanager
def cuda_precision(device: torch.device):
    """On CUDA, TF32 for the encoder's cuDNN convolutions only; matmuls stay fp32 (restored
    afterwards). The losses' expanded-form distances, the tiled assignment and the cdist of
    unlabelled segments have margins sized for fp32: TF32 there changes the argmax of 1-2 % of
    pixels. Nothing changes on CPU."""
    if device.type != "cuda":
        yield
        return
    previous = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = False, True
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = previous


def _propagate_batch(
    images: list[np.ndarray],
    points: list[Points],
    config: PropagationConfig,
    encoder: InferenceEncoder,
    device: torch.device,
    survey_classifier: SurveyClassifier | None,
) -> list[PropagationResult]:
    engine = config.engine
    members = config.active_members
    height, width = images[0].shape[:2]
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(phase: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[phase] = timings.get(phase, 0.0) + (now - clock) / len(images)
        clock = now

    pixels = torch.from_numpy(np.stack(images)).to(device)  # [B, H, W, 3] uint8
    proc_height, proc_width = processing_size(height, width, engine.max_side)
    pixels = resize_to_processing(pixels, (proc_height, proc_width))
    grid = grid_for(proc_height, proc_width, engine.num_superpixels)
    features = encode(pixels, grid, encoder, engine)  # [B, n, C_T]
    xy = pixel_xy(grid, device)  # [n, 2]
    lap("features")

    point_index, point_classes = [], []
    for image_points in points:
        flat = scaled_point_index(image_points, (height, width), (proc_height, proc_width))
        point_index.append(torch.from_numpy(flat).to(device))
        point_classes.append(torch.from_numpy(image_points.classes.astype(np.int64)).to(device))
    point_features = PointFeatures.gather(xy, features, point_index, point_classes)
    seeds = [derive_seed(engine.seed, image) for image in images]
    scales = [conflict_scale(len(image_points), engine.density) for image_points in points]
    centres = optimise_centres(
        xy, features, point_features, grid, members, engine, seeds, conflict_scales=scales
    )
    lap("superpixels")

    sigma_xy = torch.tensor([m.sigma_xy for m in members], device=device)
    sigma_t = torch.tensor([m.sigma_feature for m in members], device=device)
    min_size = int(engine.min_segment_fraction * height * width / grid.num_cells)
    results = []
    for b, image_points in enumerate(points):
        source = FullResolutionFeatures(features[b], grid, height, width)
        labels = assign_pixels(source, centres[b], sigma_xy, sigma_t).cpu().numpy()  # [M, N]
        lap("assign")
        own_source = None
        if engine.unlabelled_rule == "survey":
            own_source = survey_source(images[b], engine, device)
            lap("survey features")
        segments, masks = _member_masks(
            labels,
            members,
            flat_points=image_points.rows.astype(np.int64) * width + image_points.cols,
            point_classes=image_points.classes,
            source=source,
            min_size=min_size,
            engine=engine,
            survey_classifier=survey_classifier,
            survey_source=own_source,
        )
        lap("propagate")
        mask, agreement = vote(masks, config.tie_break)
        if len(image_points) == 0:
            agreement[:] = 0
        lap("vote")
        results.append(PropagationResult(mask, agreement, segments, timings))
    for result in results:
        result.timings = dict(timings, total=sum(timings.values()))
    return results
