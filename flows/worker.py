"""What runs on a Dask worker: one shard of image jobs through :mod:`plas.stage_one`.

The survey's jobs (every image's URI, points and key) stay on the cluster, made there once per
run; the flow ships shards of job positions and gets tallies back, so neither image pixels nor
per-image records pass through the flow process. Each worker builds the encoder once
(:class:`EncoderPlugin`) and reuses it for every shard it runs.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from distributed import WorkerPlugin, get_worker

from plas.cache_keys import cache_key
from plas.config import EngineConfig, PropagationConfig
from plas.engine.auto import AutoChoice
from plas.engine.classifier import SurveyClassifier
from plas.stage_one import (
    ImageJob,
    OutcomeTally,
    SurveyStore,
    choose_jobs_settings,
    fit_jobs_classifier,
    propagate_jobs,
    split_ranges,
)


@dataclass(frozen=True)
class Shard:
    """A batch of images that one Dask task propagates and writes: ranges of positions in the
    survey's job list, which the task gets beside it."""

    survey: str
    store_root: str
    config: PropagationConfig
    positions: tuple[range, ...]
    mask_attrs: dict[str, Any] = field(default_factory=dict)
    plugin_name: str = ""
    overwrite: bool = False  # recompute images even where the store has them under their key
    survey_classifier: SurveyClassifier | None = None  # the 'survey' unlabelled rule's

    def parts(self, size: int) -> list[Shard]:
        """This shard as shards of at most ``size`` jobs, one Dask task each."""
        return [replace(self, positions=part) for part in split_ranges(self.positions, size)]

    def jobs(self, survey_jobs: Sequence[ImageJob]) -> list[ImageJob]:
        return [survey_jobs[position] for span in self.positions for position in span]


def plugin_name(engine: EngineConfig) -> str:
    return cache_key("encoder", engine)[:25]


class EncoderPlugin(WorkerPlugin):
    """Builds the engine's encoder once per worker (and per engine configuration)."""

    def __init__(
        self, engine: EngineConfig, torch_threads: int | None = None, device: str = "auto"
    ):
        self.engine = engine
        self.torch_threads = torch_threads
        self.requested_device = device
        self.device = "cpu"
        self.encoder: Any = None

    def setup(self, worker: Any) -> None:
        import torch

        from plas.engine.features import build_encoder

        if self.requested_device == "auto":
            self.device = "cuda" if torch.cuda.is_available() else "cpu"
        else:
            self.device = self.requested_device
        self.encoder = build_encoder(self.engine, self.device)
        if os.environ.get("MALLOC_TRIM_THRESHOLD_"):
            logging.getLogger(__name__).warning(
                "MALLOC_TRIM_THRESHOLD_=%s in this worker's environment (Dask's nannies set it "
                "unless told otherwise) makes the CPU engine about 1.6x slower; set the Dask "
                "config distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_ to null where "
                "the workers start (see plas_flows.runtime.ENGINE_WORKER_SETTINGS)",
                os.environ["MALLOC_TRIM_THRESHOLD_"],
            )

    def claim_threads(self) -> None:
        """Give the calling task thread its share of CPU threads.

        torch's intra-op thread count is per OS thread, and a Dask task runs in an executor
        thread that starts with one, whatever OMP_NUM_THREADS says; so it is set where the
        engine runs, not in ``setup``. Without an explicit share (a cluster this process did not
        start), the worker's OMP_NUM_THREADS is honoured.
        """
        import torch

        threads = self.torch_threads or int(os.environ.get("OMP_NUM_THREADS", "0") or 0)
        if threads and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


def _plugin(shard: Shard) -> EncoderPlugin:
    plugins = get_worker().plugins
    plugin = plugins.get(shard.plugin_name)
    if plugin is None:  # registered after this worker started and not yet set up
        plugin = EncoderPlugin(shard.config.engine)
        plugin.setup(get_worker())
        plugins[shard.plugin_name] = plugin
    return plugin


def propagate_shard(shard: Shard, survey_jobs: Sequence[ImageJob]) -> OutcomeTally:
    """Propagate the shard's images that are not already stored under their key (resume after
    an interruption); unreadable or refused images come back quarantined, not raised."""
    plugin = _plugin(shard)
    plugin.claim_threads()
    sink = SurveyStore(shard.store_root, shard.survey, shard.mask_attrs, shard.overwrite)
    with sink.deferred_index():
        outcomes = propagate_jobs(
            shard.jobs(survey_jobs), shard.config, sink, encoder=plugin.encoder,
            device=plugin.device, survey_classifier=shard.survey_classifier,
        )  # fmt: skip
    return OutcomeTally.of(outcomes)


def choose_survey_settings(
    jobs: list[ImageJob], config: PropagationConfig, num_classes: int, device: str = "auto"
) -> AutoChoice:
    """``unlabelled_rule: auto`` for one survey, on a worker (or in-process without a cluster),
    with the encoder and threads a shard would get there."""
    plugin = _survey_plugin(config, device)
    return choose_jobs_settings(
        jobs, config, num_classes, encoder=plugin.encoder, device=plugin.device
    )


def fit_survey_classifier(
    jobs: list[ImageJob], config: PropagationConfig, num_classes: int, device: str = "auto"
) -> SurveyClassifier:
    """The ``survey`` rule's classifier for one survey, on a worker, as
    :func:`choose_survey_settings` runs there."""
    plugin = _survey_plugin(config, device)
    return fit_jobs_classifier(
        jobs, config, num_classes, encoder=plugin.encoder, device=plugin.device
    )


def _survey_plugin(config: PropagationConfig, device: str) -> EncoderPlugin:
    """An encoder of its own for a once-per-survey step, with a shard's threads."""
    plugin = EncoderPlugin(config.engine, device=device)
    plugin.setup(None)
    plugin.claim_threads()
    return plugin
