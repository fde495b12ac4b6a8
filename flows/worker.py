"""What runs on a Dask worker: read a shard's images by URI, propagate, write masks to Zarr.

The flow only ships small records (URIs, points, keys) and gets small records back; image
pixels and masks never pass through the flow process. Each worker builds the encoder once
(:class:`EncoderPlugin`) and reuses it for every shard it runs.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from distributed import WorkerPlugin, get_worker

from plas.cache_keys import cache_key
from plas.config import EngineConfig, PropagationConfig

ImageStatus = Literal["computed", "already_stored", "quarantined", "no_points"]


@dataclass(frozen=True)
class ImageJob:
    """One image to propagate: where to read it, its points, and the key of its expected mask."""

    image_id: str
    name: str
    uri: str
    rows: np.ndarray  # [P] int32
    cols: np.ndarray  # [P] int32
    classes: np.ndarray  # [P] int32
    key: str


@dataclass(frozen=True)
class Shard:
    """A batch of images that one Dask task propagates and writes."""

    survey: str
    store_root: str
    config: PropagationConfig
    jobs: tuple[ImageJob, ...]
    mask_attrs: dict[str, Any] = field(default_factory=dict)
    plugin_name: str = ""
    overwrite: bool = False  # recompute images even where the store has them under their key

    @property
    def key(self) -> str:
        """Determined by the survey, the store and each image's key (content, points, config,
        code version); never by the run."""
        return cache_key("propagate", self.survey, self.store_root, [job.key for job in self.jobs])


@dataclass(frozen=True)
class ImageOutcome:
    image_id: str
    name: str
    status: ImageStatus
    seconds: float = 0.0
    reason: str = ""
    uri: str = ""


def image_key(image_id: str, points: tuple[np.ndarray, np.ndarray, np.ndarray], config: PropagationConfig) -> str:
    """The cache key of one mask: image content hash, its points, the configuration, the code."""
    return cache_key("mask", image_id, config, *(np.asarray(c, dtype=np.int32) for c in points))


def plugin_name(engine: EngineConfig) -> str:
    return cache_key("encoder", engine)[:25]


class EncoderPlugin(WorkerPlugin):
    """Builds the engine's encoder once per worker (and per engine configuration)."""

    def __init__(self, engine: EngineConfig, torch_threads: int | None = None, device: str = "auto"):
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


def _propagate_with_smaller_batches(images, points, config, device, encoder, batch_size):
    """Run the engine; on CUDA out-of-memory retry with half the batch until one image fits."""
    import torch

    from plas import propagate

    while True:
        try:
            return propagate(images, points, config, device=device, encoder=encoder, batch_size=batch_size)
        except torch.cuda.OutOfMemoryError:
            if batch_size == 1:
                raise
            torch.cuda.empty_cache()
            batch_size = max(1, batch_size // 2)


def propagate_shard(shard: Shard) -> list[ImageOutcome]:
    """Propagate the shard's images that are not already stored under their key.

    Images in the store with the same key are left untouched (resume after an interruption);
    unreadable images are reported as quarantined, not raised, so the rest carries on.
    """
    from plas.images import ImageError, read_image
    from plas.labels.sources import read_bytes
    from plas.store.masks import MaskStore

    store = MaskStore(shard.store_root)
    outcomes: list[ImageOutcome] = []
    pending: list[tuple[ImageJob, np.ndarray]] = []
    for job in shard.jobs:
        if not shard.overwrite and stored_key(store, shard.survey, job.image_id) == job.key:
            outcomes.append(ImageOutcome(job.image_id, job.name, "already_stored"))
            continue
        if len(job.rows) == 0:
            outcomes.append(ImageOutcome(job.image_id, job.name, "no_points"))
            continue
        try:
            image = read_image(read_bytes(job.uri), name=job.uri)
        except (ImageError, FileNotFoundError) as error:
            outcomes.append(ImageOutcome(job.image_id, job.name, "quarantined", reason=str(error), uri=job.uri))
            continue
        pending.append((job, image))
    if not pending:
        return outcomes
    plugin = _plugin(shard)
    plugin.claim_threads()
    try:
        outcomes += _propagate_and_store(store, shard, pending, plugin)
    except ValueError:  # the engine rejected some input: find which, quarantine it, keep the rest
        for job, image in pending:
            try:
                outcomes += _propagate_and_store(store, shard, [(job, image)], plugin)
            except ValueError as error:
                outcomes.append(ImageOutcome(job.image_id, job.name, "quarantined", reason=str(error), uri=job.uri))
    return outcomes


def _propagate_and_store(store: Any, shard: Shard, pending: list[tuple[ImageJob, np.ndarray]], plugin: EncoderPlugin) -> list[ImageOutcome]:
    from plas.labels.points import Points

    started = time.perf_counter()
    results = _propagate_with_smaller_batches(
        [image for _, image in pending],
        [Points(rows=job.rows, cols=job.cols, classes=job.classes) for job, _ in pending],
        shard.config,
        plugin.device,
        plugin.encoder,
        batch_size=len(pending),
    )
    seconds = (time.perf_counter() - started) / len(pending)
    outcomes = []
    for (job, _), result in zip(pending, results, strict=True):
        attrs = {**shard.mask_attrs, "cache_key": job.key, "points": int(len(job.rows))}
        store.write(shard.survey, job.image_id, result.mask, result.agreement, attrs)
        outcomes.append(ImageOutcome(job.image_id, job.name, "computed", seconds=seconds))
    return outcomes


def stored_key(store: Any, survey: str, image_id: str) -> str | None:
    """The cache key a stored mask was written under, or None if the image has no mask."""
    if not store.has(survey, image_id):
        return None
    return store.attrs(survey, image_id).get("cache_key")
