"""The one place that decides where flows run and where their cached results live.

* Prefect: with ``PREFECT_API_URL`` set, runs report to that server; without it, Prefect runs
  embedded (a temporary local server under ``PREFECT_HOME``), so ``plas run`` needs no setup.
* Dask: a scheduler address (``PLAS_DASK_SCHEDULER``, else the catalog's
  ``compute.scheduler_address``) connects to an existing cluster (dask-cuda, dask-jobqueue,
  dask-kubernetes: see ``deploy/``); otherwise a ``LocalCUDACluster`` with one worker per GPU
  when GPUs and dask-cuda are present, else a ``LocalCluster`` of worker processes sized from
  the catalog or the CPU count, run in a process of its own (:class:`LocalClusterProcess`).
* Result storage: ``PLAS_RESULT_STORAGE`` or ``<storage root>/prefect-results``, a local
  folder or any fsspec URL.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from distributed import Client

from plas.cache_keys import stable_hash
from plas.store.outputs import is_remote

SCHEDULER_ENV = "PLAS_DASK_SCHEDULER"
T = TypeVar("T")
RESULT_STORAGE_ENV = "PLAS_RESULT_STORAGE"
GPU_RESOURCE = "GPU"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClusterPlan:
    """Which Dask cluster a run uses, decided from the catalog and the environment."""

    kind: Literal["address", "local", "local-cuda"]
    address: str | None = None
    n_workers: int = 1
    threads_per_worker: int = 1


def available_cpus() -> int:
    """CPUs this process may use (respects affinity masks and container CPU sets)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def local_gpu_count() -> int:
    """GPUs visible here; 0 without CUDA."""
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def _dask_cuda_installed() -> bool:
    return importlib.util.find_spec("dask_cuda") is not None


def plan_cluster(scheduler_address: str | None, n_workers: int | None) -> ClusterPlan:
    """Choose the cluster: an explicit address wins, then local GPUs, then local CPUs."""
    address = os.environ.get(SCHEDULER_ENV) or scheduler_address
    if address:
        return ClusterPlan(kind="address", address=address)
    gpus = local_gpu_count()
    if gpus and _dask_cuda_installed():
        return ClusterPlan(kind="local-cuda", n_workers=n_workers or gpus)
    cpus = available_cpus()
    workers = n_workers or cpus
    return ClusterPlan(kind="local", n_workers=workers, threads_per_worker=1)


def torch_threads_per_worker(n_workers: int) -> int:
    """Intra-op threads for each local worker so that workers do not oversubscribe the CPUs."""
    return max(1, available_cpus() // max(1, n_workers))


_active_clients: list[tuple[Client, ClusterPlan]] = []


@contextmanager
def dask_client(
    scheduler_address: str | None = None, n_workers: int | None = None
) -> Iterator[Client]:
    """A Dask client for the planned cluster; nested calls (sub-flows) reuse the outer one."""
    if _active_clients:
        yield _active_clients[-1][0]
        return
    import dask

    dask.config.set(FLOW_PROCESS_SETTINGS)  # before any client or scheduler opens its streams
    plan = plan_cluster(scheduler_address, n_workers)
    log.info("Dask cluster: %s", plan)
    cluster: Any = None
    # Dask's own INFO lines (workers joining, comms closing) drown the run's progress for a
    # person watching a terminal; warnings and errors still show.
    logging.getLogger("distributed").setLevel(logging.WARNING)
    if plan.kind == "address":
        client = Client(plan.address)
    elif plan.kind == "local-cuda":
        from dask_cuda import LocalCUDACluster

        dask.config.set(ENGINE_WORKER_SETTINGS)
        cluster = LocalCUDACluster(
            n_workers=plan.n_workers, resources={GPU_RESOURCE: 1}, dashboard_address=None
        )
        client = Client(cluster)
    else:
        cluster = local_cluster(plan.n_workers, plan.threads_per_worker)
        client = Client(cluster.scheduler_address)
    _active_clients.append((client, plan))
    try:
        yield client
    finally:
        _active_clients.pop()
        client.close()
        if cluster is not None:
            cluster.close()


# Dask keeps the last 1,000 batches sent on each of its message streams, for debugging: the
# client's task submissions in the flow process and the scheduler's tasks for its workers. Each
# holds a part's Shard with its jobs and points, so with the scheduler in the flow process, that
# process kept every part of a survey until 1,000 batches had passed (after a 1,000-image survey:
# 252 Shards and 1,008 jobs, about 10 MB; a second such survey doubled both). Nobody reads these
# logs in a batch run; with none kept, nothing of a finished run stays in either process.
FLOW_PROCESS_SETTINGS = {"distributed.admin.low-level-log-length": 0}


# Dask's housekeeping on a local cluster, slowed from its defaults: the scheduler and the nannies
# share the machine with the workers, and at the defaults (a 20 ms event-loop tick per server, a
# system monitor with disk counters every 500 ms, a memory check every 100 ms) an idle two-worker
# cluster took 8 % of a core, from the cores the workers compute on; 1.3 % with these settings.
LOCAL_CLUSTER_SETTINGS = {
    "distributed.admin.tick.interval": "500ms",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.disk": False,
    "distributed.worker.memory.monitor-interval": "1s",
}


# What every Dask worker that runs the engine needs, on any cluster PLAS starts (local, CUDA or
# from deploy/clusters):
# - Dask's nannies start every worker with MALLOC_TRIM_THRESHOLD_=65536, so that a worker hands
#   freed memory back to the OS at once. Setting it also fixes glibc's mmap threshold at 128 KB:
#   every large tensor the engine frees is unmapped, and faulted in again page by page at its
#   next use. In such a worker the engine took 1.00 s per demo image against 0.63 (one thread,
#   AMD EPYC; 100,000 page faults per image against a few thousand). Unset, glibc's own adaptive
#   thresholds apply, as in any other process.
# - Each worker's statistical profiler (the dashboard's profile page) walks every task thread's
#   stack every 10 ms. With it, the engine took 1.213 s per demo image in the workers against
#   1.125 without (60 images, 2 workers, two pairs of runs, AMD EPYC), and two idle workers took
#   10.3 % of a core against 0.9.
ENGINE_WORKER_SETTINGS = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
}


class LocalClusterProcess:
    """A ``LocalCluster`` of worker processes on this machine, its scheduler and nannies in a
    process of their own (:mod:`plas_flows.cluster_process`), each worker's torch and BLAS
    threads sized so that the workers do not oversubscribe the CPUs.

    In the flow process, the scheduler kept about 10 MB more per 1,000-image survey (freed
    memory of its task bookkeeping that the allocator holds on to); out of it, the flow is a
    client, as with a remote cluster. A context manager; the cluster stops with it, or when
    this process dies."""

    def __init__(self, n_workers: int, threads_per_worker: int = 1) -> None:
        with tempfile.TemporaryDirectory(prefix="plas-cluster-") as folder:
            address_file = Path(folder) / "scheduler-address"
            self._process = subprocess.Popen(
                [sys.executable, "-m", "plas_flows.cluster_process", str(n_workers),
                 str(threads_per_worker), str(address_file)],
                stdin=subprocess.PIPE,
            )  # fmt: skip
            deadline = time.monotonic() + CLUSTER_START_SECONDS
            while not address_file.exists():
                if self._process.poll() is not None or time.monotonic() > deadline:
                    self.close()
                    raise RuntimeError(
                        f"the local Dask cluster did not start (exit code {self._process.poll()})"
                    )
                time.sleep(0.05)
            self.scheduler_address = address_file.read_text().strip()

    def close(self) -> None:
        """Stop the cluster: its process ends when its standard input closes."""
        if self._process.poll() is None:
            assert self._process.stdin is not None
            self._process.stdin.close()
            try:
                self._process.wait(timeout=CLUSTER_STOP_SECONDS)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()

    def __enter__(self) -> LocalClusterProcess:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


CLUSTER_START_SECONDS = 300
CLUSTER_STOP_SECONDS = 60


def local_cluster(n_workers: int, threads_per_worker: int = 1) -> LocalClusterProcess:
    """Start a local cluster (see :class:`LocalClusterProcess`); connect with its
    ``scheduler_address``."""
    return LocalClusterProcess(n_workers, threads_per_worker)


def active_client() -> Client | None:
    """The client opened by the outermost :func:`dask_client`, if any."""
    return _active_clients[-1][0] if _active_clients else None


def active_plan_is_local() -> bool:
    """True when this process started the cluster on this machine (so it may size threads)."""
    return bool(_active_clients) and _active_clients[-1][1].kind != "address"


def gpu_resources(client: Client) -> dict[str, float] | None:
    """``{"GPU": 1}`` when the cluster's workers advertise GPUs, else None (CPU cluster)."""
    workers = client.scheduler_info(n_workers=-1).get("workers", {})
    has_gpu = any(GPU_RESOURCE in info.get("resources", {}) for info in workers.values())
    return {GPU_RESOURCE: 1} if has_gpu else None


def task_slots(client: Client) -> list[str]:
    """One worker address per thread of the cluster: where its tasks can run at once."""
    workers = client.scheduler_info(n_workers=-1).get("workers", {})
    return [
        address
        for address, info in sorted(workers.items())
        for _ in range(int(info.get("nthreads", 1)))
    ]


def worker_slots() -> int:
    """How many Dask tasks the open cluster runs at once (threads over all workers); 1 when no
    cluster is open."""
    client = active_client()
    if client is None:
        return 1
    return max(1, len(task_slots(client)))


def run_on_cluster(function: Callable[..., T], calls: Sequence[tuple[Any, ...]]) -> list[T]:
    """``function(*args)`` for each ``args`` in ``calls``, on the open cluster's workers, so the
    flow process holds only the results and its memory stays that of a thin orchestrator however
    large the survey; in this process, one after another, when no cluster is open."""
    client = active_client()
    if client is None:
        return [function(*args) for args in calls]
    return _gather_dealt(client, function, calls)


def run_from_task(function: Callable[..., T], calls: Sequence[tuple[Any, ...]]) -> list[T]:
    """:func:`run_on_cluster` for a function that itself runs on a worker (handed to plas as
    its ``map_calls``): it leaves the worker's task slot while it waits, so that slot works on
    the calls too; outside a worker, one after another."""
    from distributed import get_worker, worker_client

    try:
        get_worker()
    except ValueError:  # not inside a Dask task
        return [function(*args) for args in calls]
    with worker_client() as client:
        return _gather_dealt(client, function, calls)


def _gather_dealt(
    client: Client, function: Callable[..., T], calls: Sequence[tuple[Any, ...]]
) -> list[T]:
    """The results of ``calls`` submitted to ``client``. Several calls are dealt out over the
    task slots in turn, so a call per slot puts every slot to work: left to the scheduler, a
    worker that finishes its first call quickly may take them all. A slot that is lost does
    not hold its call back (``allow_other_workers``)."""
    slots = task_slots(client) if len(calls) > 1 else []
    futures = []
    for index, args in enumerate(calls):
        where = (
            {"workers": [slots[index % len(slots)]], "allow_other_workers": True} if slots else {}
        )
        futures.append(client.submit(function, *args, pure=False, **where))
    return client.gather(futures)


def result_storage_location(storage_root: str) -> str:
    """Where Prefect keeps cached task results: the override, else under the storage root."""
    override = os.environ.get(RESULT_STORAGE_ENV)
    if override:
        return override
    return storage_root.rstrip("/") + "/prefect-results"


def result_storage(storage_root: str) -> Path | Any:
    """Prefect result storage for this run: a local folder, or a saved fsspec-backed block.

    Prefect only accepts server-side-saved blocks, so a URL becomes a ``RemoteFileSystem`` block
    saved under a name derived from the URL (idempotent).
    """
    location = result_storage_location(storage_root)
    if not is_remote(location):
        path = Path(location.removeprefix("file://")).expanduser().resolve()
        path.mkdir(parents=True, exist_ok=True)
        return path
    from prefect.filesystems import RemoteFileSystem

    block = RemoteFileSystem(basepath=location)
    name = "plas-results-" + stable_hash(location)[:12]
    block.save(name, overwrite=True)
    return RemoteFileSystem.load(name)


def prefect_mode() -> str:
    """'server at URL' or 'embedded', for logs and the run summary."""
    from prefect.settings import PREFECT_API_URL

    url = PREFECT_API_URL.value()
    return f"server at {url}" if url else "embedded"
