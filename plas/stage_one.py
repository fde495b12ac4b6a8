"""Stage One for a survey: jobs from the catalogue tables, skip what is stored, write masks.

:func:`propagate_jobs` is the one loop that turns image jobs into stored masks, whoever runs it
(a Dask worker through ``plas_flows``, or ``plas propagate`` on a folder): images already stored
under their key are skipped, a batch that runs out of CUDA memory is halved, and an image the
engine or the decoder refuses is quarantined with its reason while the rest carries on. Where the
masks go is a :class:`MaskSink`: the survey's Zarr store (:class:`SurveyStore`) or a folder of
PNGs (:class:`PngFolder`).
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from plas.cache_keys import cache_key
from plas.catalog import Catalog
from plas.config import PropagationConfig
from plas.engine.auto import AutoChoice
from plas.engine.classifier import SurveyClassifier
from plas.engine.result import PropagationResult
from plas.labels.labelset import LabelSet
from plas.labels.points import Points
from plas.quarantine import Rejection
from plas.store.outputs import file_sha256

if TYPE_CHECKING:
    from plas.store.masks import MaskStore

# Columns of the points table, in the order of Points(rows, cols, classes).
POINT_COLUMNS = ("row", "column", "class_index")
ImageStatus = Literal["computed", "already_stored", "quarantined", "no_points"]


@dataclass(frozen=True)
class ImageJob:
    """One image to propagate: where to read it, its points, and the key of its expected mask."""

    image_id: str
    name: str
    uri: str
    points: Points
    key: str = ""


@dataclass(frozen=True)
class ImageOutcome:
    image_id: str
    name: str
    status: ImageStatus
    seconds: float = 0.0
    reason: str = ""
    uri: str = ""

    def rejection(self) -> Rejection:
        return Rejection(source=self.uri, item=self.name, row=None, reason=self.reason)


@dataclass(frozen=True)
class OutcomeTally:
    """Many images' outcomes in a size that does not grow with them: how many of each status,
    the computed images' engine seconds, and the quarantined outcomes themselves (bad input is
    rare, and the quarantine table names each one)."""

    counts: Counter[ImageStatus] = field(default_factory=Counter)
    computed_seconds: float = 0.0
    quarantined: tuple[ImageOutcome, ...] = ()

    @classmethod
    def of(cls, outcomes: Sequence[ImageOutcome]) -> OutcomeTally:
        return cls(
            counts=Counter(outcome.status for outcome in outcomes),
            computed_seconds=sum(o.seconds for o in outcomes if o.status == "computed"),
            quarantined=tuple(o for o in outcomes if o.status == "quarantined"),
        )

    def __add__(self, other: OutcomeTally) -> OutcomeTally:
        return OutcomeTally(
            counts=self.counts + other.counts,
            computed_seconds=self.computed_seconds + other.computed_seconds,
            quarantined=self.quarantined + other.quarantined,
        )

    @property
    def images(self) -> int:
        return self.counts.total()


class MaskSink(Protocol):
    """Where masks go, and whether one is already there for a job."""

    def is_stored(self, job: ImageJob) -> bool: ...

    def write(self, job: ImageJob, image: np.ndarray, result: PropagationResult) -> None: ...


def mask_key(
    image_id: str, points: Points, config: PropagationConfig, weights_sha256: str | None
) -> str:
    """The cache key of one mask: image content hash, its points, the configuration, the
    encoder weights by content (``config`` names them only by path), the code."""
    columns = (points.rows, points.cols, points.classes)
    arrays = (np.asarray(c, dtype=np.int32) for c in columns)
    return cache_key("mask", image_id, config, weights_sha256, *arrays)


def mask_attributes(
    config: PropagationConfig, labelset: LabelSet, auto: AutoChoice | None = None
) -> dict[str, Any]:
    """Provenance stored with every propagated mask (the store adds the code version); with
    ``auto``, what the survey chose (``config`` is then the chosen configuration)."""
    from plas.store.masks import labelset_attrs

    attrs = {
        "method": "plas-ensemble" if config.ensemble else "plas-single",
        "parameters": config.model_dump(mode="json"),
        "labelset": labelset_attrs(labelset),
    }
    return attrs if auto is None else {**attrs, "auto": auto.to_json()}


def record_estimate(root: str, survey: str, choice: AutoChoice, settings_key: str) -> None:
    """What the survey chose and the accuracy its masks can expect, in the catalogue's
    estimates table (:func:`plas.store.parquet.read_estimates`)."""
    from plas.store.parquet import write_estimate

    estimate = choice.estimate
    write_estimate(
        root,
        survey,
        {
            "settings_key": settings_key,
            "rule": choice.chosen.rule,
            "conflict_factor": choice.chosen.conflict_factor,
            "images": len(choice.image_ids),
            "held_out_points": choice.held_out_points,
            "points_per_image": estimate.points_per_image,
            "given_per_image": estimate.given_per_image,
            "accuracy_given": estimate.accuracy_given,
            "recall_given": estimate.recall_given,
            "accuracy_chosen": estimate.accuracy_chosen,
            "recall_chosen": estimate.recall_chosen,
            "estimated_accuracy": estimate.accuracy,
            "estimated_class_recall": estimate.class_recall,
            "accuracy_se": estimate.accuracy_se,
        },
    )


def survey_jobs(catalog: Catalog, survey: str) -> list[ImageJob]:
    """One job per catalogued image (sorted by name), with its points and its mask key."""
    from plas.store import parquet

    root = catalog.storage.root
    images = parquet.read_images(root, survey).sort_values("name")
    # Only the columns a job needs, grouped in NumPy: a pandas frame per image (with the label
    # codes and annotators) held the flow 80 MB more at 1,000 images of 100 points.
    points = parquet.read_table(root, "points", survey, ["image_id", *POINT_COLUMNS])
    config = catalog.propagation_for(survey, parquet.read_labelset(root, survey))
    weights = config.engine.weights
    weights_sha256 = None if weights is None else file_sha256(weights)
    image_ids = points["image_id"].to_numpy()
    order = np.argsort(image_ids, kind="stable")  # each image's points in table order
    values = points[list(POINT_COLUMNS)].to_numpy(np.int32)[order]
    grouped_ids, starts = np.unique(image_ids[order], return_index=True)
    bounds = dict(zip(grouped_ids, zip(starts, [*starts[1:], len(order)], strict=True)))
    jobs = []
    for image in images.itertuples(index=False):
        start, stop = bounds.get(image.image_id, (0, 0))
        image_points = Points(*(values[start:stop, c].copy() for c in range(len(POINT_COLUMNS))))
        key = mask_key(image.image_id, image_points, config, weights_sha256)
        jobs.append(ImageJob(image.image_id, image.name, image.uri, image_points, key))
    if config.engine.unlabelled_rule in ("survey", "auto"):
        # Every mask then depends on every image's points (through the survey classifier, or
        # through the setting the survey's points chose).
        evidence = survey_points_key(CLASSIFIER_KEY, jobs)
        jobs = [replace(job, key=cache_key("mask", job.key, evidence)) for job in jobs]
    return jobs


def stored_mask_confusion(
    root: str, survey: str, num_classes: int, share: int = 0, shares: int = 1
) -> tuple[np.ndarray, int]:
    """Stage One's accuracy on one share of the survey's images (every ``shares``-th from the
    ``share``-th, so each caller reads only the images table, not a list of ids that grows
    with the survey): the confusion matrix of their stored propagated masks against their
    dense ground truth, pooled, and how many of them had both."""
    from plas.metrics import pooled_confusion
    from plas.store.masks import MaskStore
    from plas.store.parquet import read_images

    image_ids = list(read_images(root, survey)["image_id"])[share::shares]
    return pooled_confusion(MaskStore(root).scored_pairs(survey, image_ids), num_classes)


def stored_masks_key(root: str, survey: str) -> str:
    """What a survey's Stage One score depends on: the key of every stored propagated mask and
    every ground-truth write, both from the mask index, so an unchanged rerun reads no mask
    (1,000 images: four store reads each) and builds no per-point job list for the key."""
    from plas.store.masks import MaskStore

    store = MaskStore(root)
    truth = store.index(kind="ground_truth", survey=survey)
    writes = sorted(zip(truth["image_id"], truth["written_at"].astype(str), strict=True))
    propagated = store.index(kind="propagated", survey=survey)
    keys = sorted(zip(propagated["image_id"], propagated["cache_key"].astype(str), strict=True))
    return cache_key("score-propagation", survey, keys, writes)


CLASSIFIER_KEY, AUTO_SETTINGS_KEY = "survey-classifier", "auto-settings"


def survey_points_key(purpose: str, jobs: Sequence[ImageJob]) -> str:
    """The key of a step computed once per survey from every image and its points (the job
    keys, which hold the configuration): the survey classifier (``CLASSIFIER_KEY``) or the
    ``auto`` choice (``AUTO_SETTINGS_KEY``), so a grown or relabelled survey computes it again."""
    return cache_key(purpose, sorted(job.key for job in jobs))


def fit_jobs_classifier(
    jobs: Sequence[ImageJob],
    config: PropagationConfig,
    num_classes: int,
    *,
    encoder: Any,
    device: str = "cpu",
) -> SurveyClassifier:
    """The survey classifier of the ``survey`` unlabelled rule, fitted on every point of every
    readable job (unreadable images are left to :func:`propagate_jobs` to quarantine)."""
    from plas.engine.survey import fit_survey_classifier, point_features, survey_regularisation
    from plas.images import ImageError, read_image

    features, classes = [], []
    for job in jobs:
        if len(job.points) == 0:
            continue
        try:
            image = read_image(job.uri, name=job.uri)
        except (ImageError, FileNotFoundError):
            continue
        rows, labels = point_features([image], [job.points], config.engine, encoder, device)
        features.append(rows)
        classes.append(labels)
    if not features:
        raise ValueError("no readable image with points to fit the survey classifier on")
    return fit_survey_classifier(
        np.concatenate(features),
        np.concatenate(classes),
        num_classes,
        survey_regularisation(config.engine),
    )


def choose_jobs_settings(
    jobs: Sequence[ImageJob],
    config: PropagationConfig,
    num_classes: int,
    *,
    encoder: Any,
    device: str = "cpu",
) -> AutoChoice:
    """``unlabelled_rule: auto`` for a survey's jobs:
    :func:`plas.engine.auto.choice.choose_settings` on a seeded sample of its readable images,
    the ``survey`` candidate's classifier also fitted on the points of up to
    ``config.auto.classifier_images`` other images. Reads the jobs' images
    and points only (never a dense mask); unreadable images are skipped, left to
    :func:`propagate_jobs` to quarantine. Raises ValueError when no readable image has two
    points."""
    from plas.engine.auto.choice import choose_settings, sample_order
    from plas.engine.survey import point_features

    auto = config.auto
    ids, counts = [job.image_id for job in jobs], [len(job.points) for job in jobs]
    ranked = [jobs[i] for i in sample_order(ids, counts, auto.seed)]
    sample = _readable(ranked, auto.max_images)
    if not sample:
        raise ValueError("auto: no readable image with two points or more in the survey")
    classifier_points = None
    if "survey" in auto.rules and auto.classifier_images:
        sampled = {job.image_id for job, _ in sample}
        others = [jobs[i] for i in sample_order(ids, counts, auto.seed, minimum=1)]
        extra = _readable([j for j in others if j.image_id not in sampled], auto.classifier_images)
        if extra:
            classifier_points = point_features(
                [image for _, image in extra], [job.points for job, _ in extra], config.engine,
                encoder, device,
            )  # fmt: skip
    return choose_settings(
        [image for _, image in sample], [job.points for job, _ in sample],
        [job.image_id for job, _ in sample], config, num_classes, encoder=encoder,
        device=device, classifier_points=classifier_points,
    )  # fmt: skip


def _readable(jobs: Sequence[ImageJob], limit: int) -> list[tuple[ImageJob, np.ndarray]]:
    """The first ``limit`` jobs whose image can be read, with their pixels."""
    from plas.images import ImageError, read_image

    found = []
    for job in jobs:
        if len(found) == limit:
            break
        try:
            found.append((job, read_image(job.uri, name=job.uri)))
        except (ImageError, FileNotFoundError):
            continue
    return found


@dataclass(frozen=True)
class SurveyStore:
    """The survey's masks in the Zarr store, each under the key it was computed for."""

    root: str
    survey: str
    attrs: dict[str, Any] = field(default_factory=dict)
    overwrite: bool = False  # recompute even where the store has the image under its key

    @functools.cached_property
    def _store(self) -> MaskStore:
        """One store per sink: a fresh one per image reopened the Zarr root and the survey's
        group at every lookup and write (about 25 ms an image)."""
        from plas.store.masks import MaskStore

        return MaskStore(self.root)

    def is_stored(self, job: ImageJob) -> bool:
        """True where the store holds the image's mask under the job's key."""
        if self.overwrite or not self._store.has(self.survey, job.image_id):
            return False
        return self._store.attrs(self.survey, job.image_id).get("cache_key") == job.key

    def write(self, job: ImageJob, image: np.ndarray, result: PropagationResult) -> None:
        attrs = {**self.attrs, "cache_key": job.key, "points": len(job.points)}
        self._store.write(self.survey, job.image_id, result.mask, result.agreement, attrs)

    def deferred_index(self) -> contextlib.AbstractContextManager[MaskStore]:
        """The index rows of the masks written inside leave together at the end (a part of a
        few images on a worker: see :meth:`MaskStore.deferred_index`)."""
        return self._store.deferred_index()


@dataclass(frozen=True)
class SurveyPlan:
    """What orchestrating a survey needs to know of its jobs, so that the jobs themselves (every
    image's points: about 3.4 MB per 1,000 images) can stay on a worker: the counts, the two
    per-survey keys, and where in the job list the images still to compute are, as ranges."""

    images: int
    points: int
    classifier_key: str
    settings_key: str
    pending: tuple[range, ...]

    @property
    def pending_images(self) -> int:
        return sum(len(span) for span in self.pending)


def plan_survey(root: str, survey: str, jobs: Sequence[ImageJob], overwrite: bool) -> SurveyPlan:
    """The :class:`SurveyPlan` of a survey's jobs. Pending are the jobs whose mask the store does
    not hold under the job's key (all of them with ``overwrite``), found with one read of the
    mask index, not one store lookup per image, which a rerun of a large survey would pay for
    every image."""
    from plas.store.masks import MaskStore

    if overwrite:
        pending = [True] * len(jobs)
    else:
        index = MaskStore(root).index(kind="propagated", survey=survey)
        stored = dict(zip(index["image_id"], index["cache_key"], strict=True))
        pending = [stored.get(job.image_id) != job.key for job in jobs]
    return SurveyPlan(
        images=len(jobs),
        points=sum(len(job.points) for job in jobs),
        classifier_key=survey_points_key(CLASSIFIER_KEY, jobs),
        settings_key=survey_points_key(AUTO_SETTINGS_KEY, jobs),
        pending=_runs(pending),
    )


def _runs(flags: Sequence[bool]) -> tuple[range, ...]:
    """The positions of the true flags as maximal ranges: one for a fresh survey, one per run of
    new names for a grown one."""
    runs, start = [], None
    for position, flag in enumerate([*flags, False]):
        if flag and start is None:
            start = position
        elif not flag and start is not None:
            runs.append(range(start, position))
            start = None
    return tuple(runs)


def split_ranges(spans: Sequence[range], size: int) -> list[tuple[range, ...]]:
    """``spans`` cut into consecutive groups of at most ``size`` positions each."""
    groups: list[tuple[range, ...]] = []
    group: list[range] = []
    room = size
    for span in spans:
        while span:
            taken, span = span[:room], span[room:]
            group.append(taken)
            room -= len(taken)
            if room == 0:
                groups.append(tuple(group))
                group, room = [], size
    if group:
        groups.append(tuple(group))
    return groups


@dataclass(frozen=True)
class PngFolder:
    """``OUT/<image stem>.png`` index masks, and optionally colour masks and overlays."""

    out: Path
    overwrite: bool = False
    colour_out: Path | None = None
    palette: np.ndarray | None = None

    def mask_path(self, uri: str) -> Path:
        return self.out / f"{Path(uri).stem}.png"

    def is_stored(self, job: ImageJob) -> bool:
        return not self.overwrite and self.mask_path(job.uri).exists()

    def write(self, job: ImageJob, image: np.ndarray, result: PropagationResult) -> None:
        from plas.images import write_png_atomic
        from plas.report.overlay import write_colour_outputs

        write_png_atomic(self.mask_path(job.uri), result.mask)
        if self.colour_out is not None and self.palette is not None:
            stem, mask = Path(job.uri).stem, result.mask
            write_colour_outputs(self.colour_out, stem, mask, self.palette, image, job.points)


def propagate_jobs(
    jobs: Sequence[ImageJob],
    config: PropagationConfig,
    sink: MaskSink,
    *,
    encoder: Any,
    device: str = "cpu",
    batch_size: int | None = None,
    on_outcome: Callable[[ImageOutcome], None] | None = None,
    survey_classifier: SurveyClassifier | None = None,
) -> list[ImageOutcome]:
    """Propagate and write every job not already in ``sink``, ``batch_size`` images per engine
    pass (default: the engine's for the device), with as many passes per call as the engine
    runs at once (:func:`~plas.engine.pipeline.images_in_flight`); one outcome per job.
    Unreadable images and images the engine refuses are outcomes (status "quarantined", with
    the reason), never exceptions. ``survey_classifier``: see :func:`fit_jobs_classifier` (the
    ``survey`` unlabelled rule needs it)."""
    from plas.images import ImageError, read_image

    outcomes: list[ImageOutcome] = []

    def record(outcome: ImageOutcome) -> None:
        outcomes.append(outcome)
        if on_outcome is not None:
            on_outcome(outcome)

    pending = []
    for job in jobs:
        if sink.is_stored(job):
            record(ImageOutcome(job.image_id, job.name, "already_stored"))
        elif len(job.points) == 0:
            record(ImageOutcome(job.image_id, job.name, "no_points"))
        else:
            pending.append(job)
    from plas.engine.pipeline import default_batch_size, images_in_flight

    batch_size = batch_size or default_batch_size(device)
    engine = _Engine(config, encoder, device, survey_classifier, batch_size)
    per_call = batch_size * images_in_flight(device)
    for start in range(0, len(pending), per_call):
        loaded = []
        for job in pending[start : start + per_call]:
            try:
                loaded.append((job, read_image(job.uri, name=job.uri)))
            except (ImageError, FileNotFoundError) as error:
                record(_quarantined(job, str(error)))
        for outcome in _propagate_isolating(loaded, sink, engine):
            record(outcome)
    return outcomes


def _quarantined(job: ImageJob, reason: str) -> ImageOutcome:
    return ImageOutcome(job.image_id, job.name, "quarantined", reason=reason, uri=job.uri)


@dataclass(frozen=True)
class _Engine:
    """What every engine call of a run shares."""

    config: PropagationConfig
    encoder: Any
    device: str
    survey_classifier: SurveyClassifier | None
    batch_size: int


def _propagate_isolating(loaded, sink, engine: _Engine) -> list[ImageOutcome]:
    """One engine call for the batch; if the engine rejects an input (ValueError), image by
    image, so that only the bad one is quarantined."""
    if not loaded:
        return []
    try:
        return _propagate_and_write(loaded, sink, engine)
    except ValueError as error:
        if len(loaded) == 1:
            return [_quarantined(loaded[0][0], str(error))]
    return [o for one in loaded for o in _propagate_isolating([one], sink, engine)]


def _propagate_and_write(loaded, sink, engine: _Engine) -> list[ImageOutcome]:
    started = time.perf_counter()
    results = propagate_halving_on_oom(
        [image for _, image in loaded], [job.points for job, _ in loaded], engine.config,
        engine.encoder, engine.device, engine.batch_size, engine.survey_classifier,
    )  # fmt: skip
    seconds = (time.perf_counter() - started) / len(loaded)
    outcomes = []
    for (job, image), result in zip(loaded, results, strict=True):
        sink.write(job, image, result)
        outcomes.append(ImageOutcome(job.image_id, job.name, "computed", seconds=seconds))
    return outcomes


def propagate_halving_on_oom(
    images: list[np.ndarray],
    points: list[Points],
    config: PropagationConfig,
    encoder: Any,
    device: str,
    batch_size: int,
    survey_classifier: SurveyClassifier | None = None,
) -> list[PropagationResult]:
    """The engine over all ``images``, ``batch_size`` per pass; on CUDA out-of-memory again with
    half the batch, until one image at a time does not fit (then the error is raised: a retry
    may find more memory)."""
    import torch

    from plas.engine.pipeline import propagate

    while True:
        try:
            return propagate(images, points, config, device=device, encoder=encoder,
                             batch_size=batch_size, survey_classifier=survey_classifier)  # fmt: skip
        except torch.cuda.OutOfMemoryError:
            if batch_size == 1:
                raise
            torch.cuda.empty_cache()
            batch_size = max(1, batch_size // 2)


def quarantine_outcomes(root: str, survey: str, outcomes: Sequence[ImageOutcome]) -> int:
    """Record the quarantined images of a run in the survey's quarantine table."""
    from plas.store.parquet import append_quarantine

    rejected = [o.rejection() for o in outcomes if o.status == "quarantined"]
    return append_quarantine(root, survey, rejected) if rejected else 0
