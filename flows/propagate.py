"""`propagate_survey`: dense masks for every image of a survey, on Dask, cached per image.

The cache is the mask store itself: every mask is stored under its key (image content hash,
points, propagation config, code version). The survey's jobs are made on a worker and stay on
the cluster for the run (a Dask future); a worker reads the mask index once to find the images
whose mask is missing or was computed for another key, and the flow gets back only counts, keys
and ranges of job positions (:class:`~plas.stage_one.SurveyPlan`), so its memory does not grow
with the survey. Only the pending positions are sharded. Each shard is one Prefect task, which
hands its positions to Dask in parts of ``compute.batch_size`` (one Dask task each, shared out
among the workers, each given the jobs beside it); a survey has at most ``SHARDS_PER_SLOT``
shards per worker thread, so Prefect's cost per run does not grow with the survey either. An
unchanged rerun runs no task at all, an interrupted run resumes image by image, and a grown
archive computes only its new images. A worker checks each image's key again before computing
it, for runs that overlap.
"""

from __future__ import annotations

import math
import time
from typing import Any

from distributed import Future, wait
from prefect import flow, get_run_logger, task
from prefect.artifacts import (
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.cache_policies import NO_CACHE, CacheKeyFnPolicy
from prefect.futures import as_completed
from prefect.task_runners import ThreadPoolTaskRunner
from pydantic import BaseModel

from plas.catalog import Catalog, load_catalog
from plas.config import PropagationConfig
from plas.engine.auto import DENSITY_EXPONENT, AutoChoice
from plas.engine.classifier import SurveyClassifier
from plas.stage_one import (
    OutcomeTally,
    SurveyPlan,
    mask_attributes,
    plan_survey,
    quarantine_outcomes,
    record_estimate,
    survey_jobs,
)
from plas.store import parquet
from plas.store.masks import MaskStore
from plas_flows import runtime
from plas_flows.params import PropagateParams
from plas_flows.retry import is_transient, transient_retries
from plas_flows.worker import (
    EncoderPlugin,
    Shard,
    choose_survey_settings,
    fit_survey_classifier,
    plugin_name,
    propagate_shard,
)

# Prefect threads that wait on Dask futures; more than any cluster here has task slots, so Dask,
# not the thread pool, decides what runs when.
SHARDS_IN_FLIGHT = 64

# A Prefect task run costs about 0.3 s of CPU in the flow and Prefect's server (measured at
# 1,000 images on 2 cores), taken from the workers' cores on a small machine: a survey is split
# into at most this many shards per worker thread, whatever its size. Dask balances the parts.
SHARDS_PER_SLOT = 8


class PropagationSummary(BaseModel):
    """What a propagation run did, counted per image and per shard."""

    survey: str
    images: int
    points: int
    shards: int
    computed: int
    already_stored: int  # stored under the same key before this run: nothing to do
    quarantined: int
    no_points: int
    seconds: float
    engine_seconds_per_image: float
    auto: dict[str, Any] | None = None  # unlabelled_rule auto: the choice and the estimate


@task(
    name="propagate-shard",
    task_run_name="propagate-{shard.survey}-{index}",
    cache_policy=NO_CACHE,  # the mask store is the cache (see the module docstring)
    **transient_retries(backoff_factor=2, retries=3),
    retry_jitter_factor=0.5,
)
def propagate_shard_task(
    shard: Shard,
    index: int,
    part_size: int,
    resources: dict[str, float] | None,
    jobs: Future,
) -> OutcomeTally:
    """Run one shard on the Dask cluster, ``part_size`` images per Dask task, each given the
    survey's ``jobs`` (held on the cluster), and wait for their tallies. Every part has finished
    or failed before this returns or raises, so no part of this attempt still writes when a
    retry starts (one writer per image)."""
    client = runtime.active_client()
    if client is None:
        raise RuntimeError("propagate_shard_task needs plas_flows.runtime.dask_client() to be open")
    # Dask reschedules a part itself if its worker dies; the retry here covers the rest, and
    # skips the images that the failed attempt stored.
    parts = shard.parts(part_size)
    futures = client.map(
        propagate_shard, parts, [jobs] * len(parts), resources=resources, pure=False, retries=1
    )
    wait(futures)
    return sum(client.gather(futures), OutcomeTally())


def _survey_key(context: Any, parameters: dict[str, Any]) -> str:
    """The cache key of a once-per-survey step: its ``survey_key`` parameter (a SurveyPlan key)."""
    return parameters["survey_key"]


@task(
    name="fit-survey-classifier",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_survey_key),
    persist_result=True,
    retries=2,
    retry_condition_fn=is_transient,
)
def fit_survey_classifier_task(
    survey_key: str, jobs: Future, config: PropagationConfig, num_classes: int, device: str
) -> SurveyClassifier:
    """Fit the 'survey' rule's classifier once per survey, on a worker; cached under
    ``survey_key`` (:attr:`SurveyPlan.classifier_key`: every image and point)."""
    (classifier,) = runtime.run_on_cluster(
        fit_survey_classifier, [(jobs, config, num_classes, device)]
    )
    return classifier


@task(
    name="choose-survey-settings",
    cache_policy=CacheKeyFnPolicy(cache_key_fn=_survey_key),
    persist_result=True,
    retries=2,
    retry_condition_fn=is_transient,
)
def choose_survey_settings_task(
    survey_key: str, jobs: Future, config: PropagationConfig, num_classes: int, device: str
) -> AutoChoice:
    """``unlabelled_rule: auto``: the survey's setting from held-out points of its own, once per
    survey, on a worker; cached under ``survey_key`` (:attr:`SurveyPlan.settings_key`: every
    image and point, as the classifier step is)."""
    (choice,) = runtime.run_on_cluster(
        choose_survey_settings, [(jobs, config, num_classes, device)]
    )
    return choice


def shard_size(images: int, part_size: int, slots: int) -> int:
    """Images per shard: one part of ``part_size`` for a small survey, whole parts enough for at
    most ``SHARDS_PER_SLOT`` shards per worker thread for a large one."""
    parts = math.ceil(images / part_size)
    return part_size * max(1, math.ceil(parts / (slots * SHARDS_PER_SLOT)))


def make_shards(
    catalog: Catalog,
    survey: str,
    positions: tuple[range, ...],
    batch_size: int,
    overwrite: bool = False,
    survey_classifier: SurveyClassifier | None = None,
    auto: AutoChoice | None = None,
) -> list[Shard]:
    """Shards of ``batch_size`` job positions; with ``auto``, under the configuration the survey
    chose."""
    root = catalog.storage.root
    labelset = parquet.read_labelset(root, survey)
    config = catalog.propagation_for(survey, labelset)
    if auto is not None:
        config = auto.chosen.apply(config)
    attrs = mask_attributes(config, labelset, auto)
    survey_shard = Shard(
        survey=survey,
        store_root=root,
        config=config,
        positions=positions,
        mask_attrs=attrs,
        plugin_name=plugin_name(config.engine),
        overwrite=overwrite,
        survey_classifier=survey_classifier,
    )
    return survey_shard.parts(batch_size)


@flow(
    name="propagate-survey",
    task_runner=ThreadPoolTaskRunner(max_workers=SHARDS_IN_FLIGHT),
    log_prints=True,
)
def propagate_survey(params: PropagateParams) -> PropagationSummary:
    """Propagate every image of one survey into the Zarr mask store."""
    return propagate(load_catalog(params.catalog), params)


def propagate(catalog: Catalog, params: PropagateParams) -> PropagationSummary:
    """:func:`propagate_survey` in a flow that has read the catalogue already (``params.catalog``
    is not read again); the calling flow's task runner needs SHARDS_IN_FLIGHT threads."""
    logger = get_run_logger()
    started = time.perf_counter()
    part_size = params.batch_size or catalog.compute.batch_size
    root = catalog.storage.root
    labelset = parquet.read_labelset(root, params.survey)
    config = catalog.propagation_for(params.survey, labelset)
    tally = OutcomeTally()
    failures: list[str] = []
    device = catalog.compute.device
    with runtime.dask_client(
        catalog.compute.scheduler_address, catalog.compute.n_workers
    ) as client:
        # The jobs stay on the cluster: in the flow, the survey's points kept it 26 MB larger
        # at 1,000 images as a table and 3.4 MB as jobs.
        jobs = client.submit(survey_jobs, catalog, params.survey, pure=False)
        (plan,) = runtime.run_on_cluster(
            plan_survey, [(root, params.survey, jobs, params.refresh_cache)]
        )
        choice = None
        if config.engine.unlabelled_rule == "auto":
            choose = choose_survey_settings_task.with_options(
                result_storage=runtime.result_storage(root), refresh_cache=params.refresh_cache
            )
            choice = choose(plan.settings_key, jobs, config, len(labelset), device)
            config = choice.chosen.apply(config)
            record_estimate(root, params.survey, choice, plan.settings_key)
            _publish_choice(params.survey, choice)
        classifier = None
        if config.engine.unlabelled_rule == "survey":
            fit = fit_survey_classifier_task.with_options(
                result_storage=runtime.result_storage(root), refresh_cache=params.refresh_cache
            )
            classifier = fit(plan.classifier_key, jobs, config, len(labelset), device)
        MaskStore(root).prepare(params.survey, labelset)
        size = shard_size(plan.pending_images, part_size, runtime.worker_slots())
        shards = make_shards(
            catalog, params.survey, plan.pending, size, overwrite=params.refresh_cache,
            survey_classifier=classifier, auto=choice,
        )  # fmt: skip
        progress = create_progress_artifact(
            0.0,
            key=f"propagation-{_artifact_slug(params.survey)}",
            description=f"{params.survey}: shards done",
        )
        register_encoder_plugin(client, shards, device)
        resources = runtime.gpu_resources(client)
        futures = [
            propagate_shard_task.submit(shard, index, part_size, resources, jobs)
            for index, shard in enumerate(shards)
        ]
        for done, future in enumerate(as_completed(futures), start=1):
            result = future.result(raise_on_failure=False)
            if isinstance(result, BaseException):  # retries exhausted; the other shards go on
                failures.append(f"{future.task_run_id}: {result!r}")
            else:
                tally += result
            update_progress_artifact(progress, 100.0 * done / len(shards))
        # On a worker: reading one index file per written mask grew the flow's memory with the
        # survey (+46 MB for 1,000 files, measured in-process).
        runtime.run_on_cluster(MaskStore.compact_index, [(MaskStore(catalog.storage.root),)])
    quarantine_outcomes(catalog.storage.root, params.survey, tally.quarantined)
    summary = _summarise(params.survey, plan, shards, tally, started, choice)
    _publish_table(summary)
    logger.info("propagation of %s: %s", params.survey, summary.model_dump())
    if failures:
        raise RuntimeError(
            f"{len(failures)} of {len(shards)} shards of {params.survey} failed after retries "
            f"(finished images are stored; a rerun resumes): {failures[:3]}"
        )
    return summary


def register_encoder_plugin(client: Any, shards: list[Shard], device: str) -> None:
    """Every worker (also ones that join later) builds the encoder once for this configuration."""
    if not shards:
        return
    name = shards[0].plugin_name
    if client.run_on_scheduler(lambda dask_scheduler: name in dask_scheduler.worker_plugins):
        return  # a long-lived cluster keeps the encoder from an earlier run
    workers = max(1, len(client.scheduler_info(n_workers=-1).get("workers", {})))
    threads = runtime.torch_threads_per_worker(workers) if runtime.active_plan_is_local() else None
    client.register_plugin(EncoderPlugin(shards[0].config.engine, threads, device), name=name)


def _summarise(
    survey: str,
    plan: SurveyPlan,
    shards: list[Shard],
    tally: OutcomeTally,
    started: float,
    choice: AutoChoice | None,
) -> PropagationSummary:
    """Images not sent to any shard were already stored under their key."""
    computed = tally.counts["computed"]
    return PropagationSummary(
        survey=survey,
        images=plan.images,
        points=plan.points,
        shards=len(shards),
        computed=computed,
        already_stored=plan.images - tally.images + tally.counts["already_stored"],
        quarantined=tally.counts["quarantined"],
        no_points=tally.counts["no_points"],
        seconds=time.perf_counter() - started,
        engine_seconds_per_image=tally.computed_seconds / computed if computed else 0.0,
        auto=None if choice is None else choice.to_json(),
    )


def _publish_table(summary: PropagationSummary) -> None:
    masks_written = summary.computed
    row = {
        "survey": summary.survey,
        "images": summary.images,
        "points": summary.points,
        "masks written": masks_written,
        "already stored": summary.already_stored,
        "quarantined": summary.quarantined,
        "s/image (engine)": round(summary.engine_seconds_per_image, 3),
        "s/image (wall)": round(summary.seconds / max(1, masks_written), 3)
        if masks_written
        else None,
    }
    create_table_artifact(
        [row],
        key=f"survey-{_artifact_slug(summary.survey)}",
        description=f"Propagation of {summary.survey}",
    )


def _publish_choice(survey: str, choice: AutoChoice) -> None:
    """What ``auto`` chose, every candidate's held-out scores and lead over the default, and the
    accuracy the survey's masks can expect, as a table artifact (one row per candidate, the
    chosen one marked)."""
    estimate = choice.estimate
    rows = [
        {
            "rule": score.candidate.rule,
            "conflict factor": score.candidate.conflict_factor,
            "held-out accuracy": round(100 * score.accuracy, 1),
            "held-out class recall": round(100 * score.class_recall, 1),
            "lead over default": round(100 * score.lead, 1),
            "standard error of the lead": round(100 * score.lead_se, 1),
            "chosen": score.candidate == choice.chosen,
        }
        for score in choice.scores
    ]
    create_table_artifact(
        rows,
        key=f"auto-{_artifact_slug(survey)}",
        description=(
            f"{survey}: {choice.chosen.rule}, conflict factor {choice.chosen.conflict_factor:g} "
            f"(default {choice.default.rule}, {choice.default.conflict_factor:g}, kept unless "
            f"another leads it clearly), chosen on {choice.held_out_points} held-out points of "
            f"{len(choice.image_ids)} images, each point held out once (measured from "
            f"{estimate.given_per_image:.1f} points per image). Expected at the survey's "
            f"{estimate.points_per_image:.1f} points per image: point accuracy "
            f"{100 * estimate.accuracy:.1f} % (standard error {100 * estimate.accuracy_se:.1f}), "
            f"mean class recall {100 * estimate.class_recall:.1f} % (each image scored with the "
            f"setting chosen on the others, its error carried to the survey's density as "
            f"points per image to the power -{DENSITY_EXPONENT:g})"
        ),
    )


def _artifact_slug(text: str) -> str:
    """Artifact keys allow lowercase letters, digits and dashes only."""
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-") or "survey"
