"""Flows on a real Dask cluster and a real (test-harness) Prefect server, on SUIM scenes.

One LocalCluster of two worker processes serves the whole module (the flows reach it through
PLAS_DASK_SCHEDULER, the same switch an operator uses for a real cluster). Propagation is kept
cheap (single member, 10 steps, optimised at 160 px) so the tests measure orchestration, not the engine.
"""

from __future__ import annotations

import gc
import importlib
import os
import pkgutil
import platform
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from distributed import Client

from plas.catalog import load_catalog
from plas.stage_one import ImageJob
from plas.store import parquet
from plas.store.masks import MaskStore
from plas_flows import propagate as propagate_module
from plas_flows import runtime
from plas_flows.params import PropagateParams
from plas_flows.propagate import SHARDS_PER_SLOT, propagate_survey, shard_size
from plas_flows.worker import Shard
from support.suim import SUIM_CODES, SURVEY, add_images, ingest, stored, suim_names, write_catalog

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cluster():
    with (
        runtime.local_cluster(2) as local,
        Client(local.scheduler_address) as client,
    ):
        yield local, client


@pytest.fixture
def scheduler(cluster, monkeypatch):
    local, client = cluster
    monkeypatch.setenv(runtime.SCHEDULER_ENV, local.scheduler_address)
    client.wait_for_workers(2, timeout=120)
    return client


def assert_one_intact_mask_per_image(catalog_path: Path) -> None:
    root = load_catalog(catalog_path).storage.root
    images = parquet.read_images(root, SURVEY)
    store = MaskStore(root)
    index = store.index(kind="propagated", survey=SURVEY)
    assert sorted(index["image_id"]) == sorted(images["image_id"])  # one entry each
    for image in images.itertuples(index=False):
        mask, agreement = store.read(SURVEY, image.image_id)
        assert mask.shape == (image.height, image.width)
        assert agreement is not None and agreement.shape == mask.shape
        labelled = mask[mask != 255]
        assert labelled.size > 0.5 * mask.size and labelled.max() < len(SUIM_CODES)


def test_second_run_is_all_cache_hits_and_growth_recomputes_only_new(
    tmp_path, suim_dir, prefect_api, scheduler
):
    catalog = write_catalog(tmp_path, suim_dir, n_images=4)
    ingest(catalog)
    params = PropagateParams(catalog=str(catalog), survey=SURVEY)

    first = propagate_survey(params)
    assert (first.images, first.shards, first.computed, first.already_stored) == (4, 2, 4, 0)
    written = stored(catalog)
    assert len(written) == 4

    second = propagate_survey(params)
    assert second.shards == 0  # every mask is stored under its key: no task, no Dask work
    assert second.already_stored == 4 and second.computed == 0
    assert stored(catalog) == written  # nothing rewritten

    # A grown archive: only the new image is sharded and propagated.
    add_images(tmp_path, suim_dir, suim_names(suim_dir)[4:5])
    ingest(catalog)
    grown = propagate_survey(params)
    assert grown.images == 5 and grown.computed == 1
    assert grown.already_stored == 4 and grown.shards == 1
    after = stored(catalog)
    assert {k: after[k] for k in written} == written
    assert_one_intact_mask_per_image(catalog)


def test_the_flow_process_never_holds_the_surveys_jobs(tmp_path, suim_dir, prefect_api, scheduler):
    """The survey's jobs (every image's points) stay on the cluster: the flow process holds no
    job while the propagation runs, and no part of it (Shard or job) once it is done. Dask's
    message logs once kept every part sent until 1,000 batches had passed, and the flow held
    every job for the whole run, so its memory grew with the survey."""
    catalog = write_catalog(tmp_path, suim_dir, n_images=4)
    ingest(catalog)

    def held(types: tuple[type, ...]) -> int:
        gc.collect()
        # type(), not isinstance(): that asks every object for its __class__, and one of
        # torch's deprecated objects warns when asked.
        return sum(type(o) in types for o in gc.get_objects())

    seen_during_run: list[int] = []
    running = threading.Event()
    running.set()

    def sample() -> None:
        while running.is_set():
            seen_during_run.append(held((ImageJob,)))
            time.sleep(0.05)

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        summary = propagate_survey(PropagateParams(catalog=str(catalog), survey=SURVEY))
    finally:
        running.clear()
        sampler.join()
    assert summary.computed == 4 and summary.points > 0
    assert len(seen_during_run) >= 3 and max(seen_during_run) == 0, seen_during_run

    # The scheduler forgets the parts' tasks a moment after the client releases them.
    deadline = time.monotonic() + 30
    while (count := held((Shard, ImageJob))) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert count == 0, f"{count} Shards and jobs are still held"


ARENA_COUNT = """
import ctypes, sys, threading
import plas_flows
libc = ctypes.CDLL(None)
libc.malloc.restype = libc.fopen.restype = ctypes.c_void_p
libc.free.argtypes = libc.fclose.argtypes = [ctypes.c_void_p]
libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
alive = threading.Barrier(7)
def allocate():
    libc.free(libc.malloc(4096))  # a thread's first malloc gives it an arena, a new one if allowed
    alive.wait()
    alive.wait()
threads = [threading.Thread(target=allocate) for _ in range(6)]
for thread in threads:
    thread.start()
alive.wait()
report = libc.fopen(sys.argv[1].encode(), b"w")
libc.malloc_info(0, report)
libc.fclose(report)
alive.wait()
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="needs glibc's malloc")
@pytest.mark.parametrize("user_setting, most", [(None, 2), ("16", 16)])
def test_the_flow_process_caps_malloc_arenas_unless_the_user_set_them(tmp_path, user_setting, most):
    """Six threads alive at once each get an arena of their own by default; after importing
    plas_flows they share two, and a user's MALLOC_ARENA_MAX still decides."""
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    if user_setting:
        env["MALLOC_ARENA_MAX"] = user_setting
    report = tmp_path / "malloc_info.xml"
    subprocess.run(
        [sys.executable, "-c", ARENA_COUNT, str(report)], env=env, check=True, timeout=120
    )
    arenas = report.read_text().count("<heap nr=")
    assert arenas <= most
    if user_setting:
        assert arenas > 2  # so the count above sees the arenas the cap prevents


def test_shards_grow_with_the_survey_in_whole_parts_and_stay_few():
    assert shard_size(3, part_size=4, slots=2) == 4  # a small survey: one part per shard
    assert shard_size(64, part_size=4, slots=2) == 4  # 16 parts: one shard per part still
    assert shard_size(1000, part_size=4, slots=2) == 64  # 250 parts: 16 shards of 16 parts
    for images in (1, 17, 999, 1000, 12345):
        for slots in (1, 2, 7):
            size = shard_size(images, part_size=3, slots=slots)
            assert size % 3 == 0
            assert -(-images // size) <= max(1, slots * SHARDS_PER_SLOT)


def test_killed_dask_worker_mid_propagation(
    tmp_path, suim_dir, prefect_api, scheduler, monkeypatch
):
    catalog = write_catalog(tmp_path, suim_dir, n_images=4)
    ingest(catalog)
    # One shard per worker thread: each Prefect task sends two one-image parts to Dask, and a
    # worker killed under one part must not lose or duplicate either.
    monkeypatch.setattr(propagate_module, "SHARDS_PER_SLOT", 1)
    killed: list[int] = []

    def kill_a_busy_worker() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            busy = [
                w
                for w, keys in scheduler.processing().items()
                if any("propagate_shard" in str(k) for k in keys)
            ]
            if busy:
                pid = scheduler.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.05)

    killer = threading.Thread(target=kill_a_busy_worker, daemon=True)
    killer.start()
    summary = propagate_survey(PropagateParams(catalog=str(catalog), survey=SURVEY, batch_size=1))
    killer.join(timeout=5)
    assert killed, "no worker was busy with propagation to kill"
    assert summary.images == 4 and summary.quarantined == 0 and summary.shards == 2
    assert summary.computed + summary.already_stored == 4
    assert_one_intact_mask_per_image(catalog)


def wait_until_idle(client: Client, timeout_s: float = 120) -> None:
    """Until the scheduler holds no tasks and no worker thread is executing one, twice in a row."""
    deadline, quiet = time.monotonic() + timeout_s, 0
    while quiet < 2:
        assert time.monotonic() < deadline, "the Dask cluster did not go idle"
        tasks = client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))
        executing = sum(client.run(lambda dask_worker: dask_worker.state.executing_count).values())
        quiet = quiet + 1 if tasks == 0 and executing == 0 else 0
        time.sleep(0.5)


INTERRUPTED_RUN = """
import sys
from plas_flows.params import PropagateParams
from plas_flows import propagate as propagate_module
from plas_flows.propagate import SHARDS_PER_SLOT, propagate_survey, shard_size
propagate_survey(PropagateParams(catalog=sys.argv[1], survey=sys.argv[2], batch_size=1))
"""


def test_interrupted_run_recomputes_only_unfinished_images(
    tmp_path, suim_dir, prefect_api, scheduler
):
    total = 8
    catalog = write_catalog(tmp_path, suim_dir, n_images=total)
    ingest(catalog)
    env = {**os.environ, "PREFECT_API_URL": prefect_api}
    run = subprocess.Popen(
        [sys.executable, "-c", INTERRUPTED_RUN, str(catalog), SURVEY],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 240
        while len(stored(catalog)) < 2:
            assert run.poll() is None, "the flow run ended before it could be interrupted"
            assert time.monotonic() < deadline, "no masks written by the flow run"
            time.sleep(0.05)
    finally:
        os.killpg(run.pid, signal.SIGKILL)
        run.wait(timeout=30)
    wait_until_idle(scheduler)  # shards already running when the flow died finish their writes
    finished = stored(catalog)
    assert 2 <= len(finished) < total

    rerun = propagate_survey(PropagateParams(catalog=str(catalog), survey=SURVEY, batch_size=1))
    assert rerun.computed == total - len(finished)
    assert rerun.already_stored == len(finished)
    after = stored(catalog)
    assert {k: after[k] for k in finished} == finished  # finished masks untouched
    assert_one_intact_mask_per_image(catalog)


TORCH_FREE_RUN = """
import sys

class NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "torch":
            raise ImportError(f"the flow process imported {name}")

sys.meta_path.insert(0, NoTorch())
from plas_flows.params import PropagateParams
from plas_flows.propagate import propagate_survey
summary = propagate_survey(PropagateParams(catalog=sys.argv[1], survey=sys.argv[2]))
assert (summary.computed, summary.quarantined) == (2, 0), summary
import plas.engine.auto  # what a cached auto choice needs to unpickle
print("torch-free")
"""


def test_the_flow_process_never_imports_torch(tmp_path, suim_dir, prefect_api, scheduler):
    """The flow only orchestrates: torch (about 470 MB of a process) loads on the workers
    alone, also for the 'survey' rule, whose classifier the flow caches and ships."""
    catalog = write_catalog(tmp_path, suim_dir, n_images=2)
    text = catalog.read_text().replace("max_steps: 10}", "max_steps: 10, unlabelled_rule: survey}")
    catalog.write_text(text)
    ingest(catalog)
    run = subprocess.run(
        [sys.executable, "-c", TORCH_FREE_RUN, str(catalog), SURVEY],
        cwd=REPO,
        env={**os.environ, "PREFECT_API_URL": prefect_api},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0 and "torch-free" in run.stdout, run.stderr[-3000:]


def test_bad_image_is_quarantined_not_retried(tmp_path, suim_dir, prefect_api, scheduler):
    catalog = write_catalog(tmp_path, suim_dir, n_images=2)
    ingest(catalog)
    root = load_catalog(catalog).storage.root
    images = parquet.read_images(root, SURVEY).sort_values("name")
    broken = images.iloc[0]
    Path(broken.uri.removeprefix("file://")).write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    summary = propagate_survey(PropagateParams(catalog=str(catalog), survey=SURVEY))
    assert (summary.quarantined, summary.computed) == (1, 1)
    quarantine = parquet.read_quarantine(root, SURVEY)
    assert broken["name"] in set(quarantine["item"])
    assert not MaskStore(root).has(SURVEY, broken.image_id)


def count_catalog_loads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Wrap load_catalog in plas.catalog and in every flow module that imports it; the list
    returned grows by the path of each catalogue read from then on."""
    import plas.catalog
    import plas_flows

    real = plas.catalog.load_catalog
    loads: list[str] = []

    def counted(path: str | Path) -> plas.catalog.Catalog:
        loads.append(str(path))
        return real(path)

    flow_modules = [
        importlib.import_module(f"plas_flows.{m.name}")
        for m in pkgutil.iter_modules(plas_flows.__path__)
    ]
    for module in [plas.catalog, *flow_modules]:
        if getattr(module, "load_catalog", None) is real:
            monkeypatch.setattr(module, "load_catalog", counted)
    return loads


def test_a_run_reads_no_table_that_grows_with_the_survey_in_the_flow_process(
    tmp_path, suim_dir, prefect_api, scheduler, monkeypatch
):
    """The survey's points and images tables are read on the workers only: the jobs, the
    choice, the report's overlays and the score all need them, and any of them reading one
    here grew the flow's memory with the survey (the overlays by 29 MB at 2,000 images)."""
    from plas_flows.params import ReprocessParams
    from plas_flows.reprocess import reprocess_archive

    catalog = write_catalog(tmp_path, suim_dir, n_images=2)
    real = parquet.read_table
    tables: list[str] = []

    def recorded(root, table, *args, **kwargs):
        tables.append(table)
        return real(root, table, *args, **kwargs)

    monkeypatch.setattr(parquet, "read_table", recorded)
    result = reprocess_archive(ReprocessParams(catalog=str(catalog), train=False))
    assert result.propagation[SURVEY].computed == 2
    assert len(list(Path(load_catalog(catalog).storage.root, "reports", SURVEY).glob("*.png"))) == 2
    assert "labelsets" in tables  # the spy sees this process's reads
    assert "points" not in tables and "images" not in tables


def test_each_flow_run_reads_the_catalog_once(
    tmp_path, suim_dir, prefect_api, scheduler, monkeypatch
):
    """The flow reads and validates catalog.yaml once and hands that Catalog to its tasks and
    stages: a task or stage that re-read it by path would show as a second load."""
    from plas_flows.cli import summary_lines
    from plas_flows.ingest import ingest_survey
    from plas_flows.params import ReprocessParams, SurveyParams
    from plas_flows.reprocess import reprocess_archive

    catalog = write_catalog(tmp_path, suim_dir, n_images=2)
    loads = count_catalog_loads(monkeypatch)

    result = reprocess_archive(ReprocessParams(catalog=str(catalog), train=False))
    assert loads == [str(catalog)]
    assert result.ingest[SURVEY].images_added == 2
    propagated, score = result.propagation[SURVEY], result.propagation_scores[SURVEY]
    assert (propagated.computed, propagated.already_stored) == (2, 0)
    assert score is not None and (score.ground_truth, score.images) == ("dense masks", 2)
    assert f"  {SURVEY}: 2 images, 2 masks written, 0 unchanged (cache), 0 quarantined" in (
        summary_lines(result)
    )

    loads.clear()
    assert ingest_survey(SurveyParams(catalog=str(catalog), survey=SURVEY)).images_skipped == 2
    assert loads == [str(catalog)]
    loads.clear()
    assert propagate_survey(PropagateParams(catalog=str(catalog), survey=SURVEY)).computed == 0
    assert loads == [str(catalog)]


def test_cluster_plan_follows_environment(monkeypatch):
    monkeypatch.setenv(runtime.SCHEDULER_ENV, "tcp://10.0.0.5:8786")
    assert runtime.plan_cluster(None, None) == runtime.ClusterPlan(
        kind="address", address="tcp://10.0.0.5:8786"
    )
    monkeypatch.delenv(runtime.SCHEDULER_ENV)
    assert runtime.plan_cluster("tcp://catalog:8786", 3).address == "tcp://catalog:8786"
    local = runtime.plan_cluster(None, 3)
    assert local.kind in {"local", "local-cuda"} and local.n_workers == 3


def test_a_local_cluster_stops_with_the_process_that_started_it():
    """The scheduler and nannies run in a process of their own: it must not outlive the flow
    process, also when that one is killed and cannot close it."""
    import psutil

    script = (
        "import time\nfrom plas_flows import runtime\n"
        "with runtime.local_cluster(1) as cluster:\n"
        "    print(cluster.scheduler_address, flush=True)\n    time.sleep(600)\n"
    )
    starter = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert starter.stdout is not None and starter.stdout.readline().startswith("tcp://")
        (cluster,) = [
            child
            for child in psutil.Process(starter.pid).children()
            if "plas_flows.cluster_process" in " ".join(child.cmdline())
        ]
        processes = [cluster, *cluster.children(recursive=True)]  # with the nannies' workers
        assert len(processes) >= 2
    finally:
        starter.kill()
        starter.wait()

    def running(process: psutil.Process) -> bool:  # an exited orphan may wait as a zombie
        try:
            return process.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    deadline = time.monotonic() + 60
    while (alive := [p for p in processes if running(p)]) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not alive, f"still running after the flow process died: {alive}"


def test_local_cluster_workers_and_nannies_run_the_slowed_housekeeping(cluster, scheduler):
    """The settings reach the worker processes, a worker its nanny restarts after a crash too,
    and the scheduler in the cluster's own process; each worker gets its share of the CPUs,
    glibc's own memory thresholds, no stack profiler and, as this process, Arrow's system
    allocator."""
    import dask
    import pyarrow

    local, client = cluster
    keys = list(runtime.LOCAL_CLUSTER_SETTINGS)
    expected = {key: runtime.LOCAL_CLUSTER_SETTINGS[key] for key in keys}
    threads = str(runtime.torch_threads_per_worker(2))

    def assert_every_worker_has_them() -> None:
        on_workers = client.run(lambda: {key: dask.config.get(key) for key in keys})
        assert len(on_workers) == 2 and all(seen == expected for seen in on_workers.values())
        assert set(client.run(lambda: os.environ["OMP_NUM_THREADS"]).values()) == {threads}
        # Dask's default MALLOC_TRIM_THRESHOLD_ would unmap the engine's freed tensors.
        trim = client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
        assert set(trim.values()) == {None}
        pools = client.run(lambda: pyarrow.default_memory_pool().backend_name)
        assert set(pools.values()) == {"system"}
        # Dask's statistical profiler would sample the engine's threads every 10 ms.
        profiling = client.run(lambda dask_worker: "profile" in dask_worker.periodic_callbacks)
        assert set(profiling.values()) == {False}

    assert pyarrow.default_memory_pool().backend_name == "system"
    assert_every_worker_has_them()
    victim = next(iter(client.scheduler_info()["workers"]))
    os.kill(client.run(os.getpid, workers=[victim])[victim], signal.SIGKILL)
    deadline = time.monotonic() + 120
    while (
        victim in client.scheduler_info()["workers"] or len(client.scheduler_info()["workers"]) < 2
    ):
        assert time.monotonic() < deadline, "the nanny did not restart the killed worker"
        time.sleep(0.2)
    assert_every_worker_has_them()
    tick = dask.utils.parse_timedelta(expected["distributed.admin.tick.interval"])
    scheduler_tick = client.run_on_scheduler(
        lambda dask_scheduler: dask_scheduler.periodic_callbacks["tick"].callback_time
    )
    assert scheduler_tick == 1000 * tick


def test_result_storage_local_default_and_url(tmp_path, monkeypatch, prefect_api):
    monkeypatch.delenv(runtime.RESULT_STORAGE_ENV, raising=False)
    assert runtime.result_storage(str(tmp_path)) == (tmp_path / "prefect-results").resolve()
    monkeypatch.setenv(runtime.RESULT_STORAGE_ENV, "memory://plas-results")
    block = runtime.result_storage(str(tmp_path))
    assert block.basepath == "memory://plas-results"
    assert block._block_document_id is not None  # saved server-side, as Prefect requires
    block.write_path("probe", b"cached")
    assert block.read_path("probe") == b"cached"


def test_plas_run_is_registered_through_the_entry_point():
    from plas.cli import build_parser

    args = build_parser().parse_args(["run", "catalog.yaml", "--survey", "demo", "--no-train"])
    assert (
        args.surveys == ["demo"] and args.no_train and args.handler.__module__ == "plas_flows.cli"
    )


def test_transient_faults_are_retried_and_bad_input_is_not():
    from distributed import KilledWorker

    from plas_flows.retry import is_transient_error

    assert is_transient_error(OSError("disk hiccup"))
    assert is_transient_error(KilledWorker("propagate_shard-1", "tcp://w", None))
    assert not is_transient_error(ValueError("point outside the image"))


def test_benchmark_flow_writes_outputs(tmp_path, suim_dir, prefect_api):
    from plas_flows.benchmark import BenchmarkParams, benchmark_methods

    catalog = write_catalog(tmp_path, suim_dir, n_images=2)
    outcome = benchmark_methods(
        BenchmarkParams(catalog=str(catalog), survey=SURVEY, methods=["nearest"], points=[10, 25])
    )
    assert [(r["method"], r["points_per_image"]) for r in outcome.rows] == [
        ("nearest", 10),
        ("nearest", 25),
    ]
    assert all(0 <= r["miou"] <= 1 for r in outcome.rows)
    assert all(Path(path).is_file() for path in outcome.files.values())


def test_survey_rule_fits_one_classifier_per_survey_and_reruns_are_cache_hits(
    tmp_path, suim_dir, prefect_api, scheduler
):
    """The 'survey' unlabelled rule: one cached classifier step before propagation; every mask
    depends on every image's points, so a grown survey recomputes every mask."""
    catalog = write_catalog(tmp_path, suim_dir, n_images=3)
    text = catalog.read_text().replace("max_steps: 10}", "max_steps: 10, unlabelled_rule: survey}")
    catalog.write_text(text)
    ingest(catalog)
    params = PropagateParams(catalog=str(catalog), survey=SURVEY)

    first = propagate_survey(params)
    assert first.computed == 3
    root = load_catalog(catalog).storage.root
    image_id = parquet.read_images(root, SURVEY)["image_id"].iloc[0]
    assert (
        MaskStore(root).attrs(SURVEY, image_id)["parameters"]["engine"]["unlabelled_rule"]
        == "survey"
    )
    written = stored(catalog)

    second = propagate_survey(params)
    assert second.computed == 0 and second.already_stored == 3
    assert stored(catalog) == written

    add_images(tmp_path, suim_dir, suim_names(suim_dir)[3:4])
    ingest(catalog)
    grown = propagate_survey(params)
    assert grown.images == 4 and grown.computed == 4
    assert_one_intact_mask_per_image(catalog)


def test_score_key_follows_the_stored_masks_keys_and_the_ground_truth(tmp_path):
    from types import SimpleNamespace

    from plas_flows.evaluate import _score_key

    store = MaskStore(tmp_path)
    mask = np.zeros((4, 6), np.uint8)
    for image_id in ("a", "b"):
        store.write(SURVEY, image_id, mask, None, {"method": "imported"}, kind="ground_truth")
        store.write(SURVEY, image_id, mask, mask, {"cache_key": f"key-{image_id}"})
    parameters = {
        "catalog": SimpleNamespace(storage=SimpleNamespace(root=str(tmp_path))),
        "survey": SURVEY,
    }
    first = _score_key(None, parameters)
    store.compact_index()
    assert _score_key(None, parameters) == first  # compaction changes files, not content
    store.write(SURVEY, "b", mask, mask, {"cache_key": "key-b"})
    assert _score_key(None, parameters) == first  # the same mask rewritten under its key
    store.write(SURVEY, "b", mask + 1, mask, {"cache_key": "key-b2"})
    changed = _score_key(None, parameters)
    assert changed != first
    store.write(SURVEY, "a", mask, None, {"method": "imported"}, kind="ground_truth")
    assert _score_key(None, parameters) != changed  # new ground truth is scored again


def test_ingest_on_a_worker_stores_masks_on_every_worker_as_in_process(
    tmp_path, suim_dir, scheduler
):
    from distributed import get_task_stream

    from plas.ingest import ingest_survey

    roots = {}
    for where in ("here", "cluster"):
        catalog_path = write_catalog(tmp_path / where, suim_dir, n_images=5)
        broken = sorted((tmp_path / where / "masks").glob("*.bmp"))[2]
        broken.write_bytes(b"not an image")
        catalog = load_catalog(catalog_path)
        if where == "here":
            report = ingest_survey(catalog, SURVEY)
        else:  # as the ingest task runs it: on a worker, its masks stored by both workers
            with get_task_stream(scheduler) as stream:
                future = scheduler.submit(
                    ingest_survey, catalog, SURVEY, runtime.run_from_task, 2, pure=False
                )
                report = future.result()
            writers = {t["worker"] for t in stream.data if "ingest_survey" not in t["key"]}
            assert len(writers) == 2, stream.data
        assert (report.images_added, report.masks_added) == (5, 4)
        roots[where] = catalog.storage.root

    def contents(root: str):
        store = MaskStore(root)
        images = parquet.read_images(root, SURVEY).sort_values("name")
        masks = {
            name: store.read(SURVEY, image_id, kind="ground_truth")[0].tobytes()
            for name, image_id in zip(images["name"], images["image_id"])
            if store.has(SURVEY, image_id, kind="ground_truth")
        }
        points = parquet.read_points(root, SURVEY)[["image_id", "row", "column", "class_index"]]
        reasons = sorted(parquet.read_quarantine(root, SURVEY)["reason"])
        return masks, points.reset_index(drop=True), reasons, list(images["mask_uri"].isna())

    here, cluster = contents(roots["here"]), contents(roots["cluster"])
    assert here[0] == cluster[0] and len(here[0]) == 4
    pd.testing.assert_frame_equal(here[1], cluster[1])  # the same points, in the same order
    assert here[2] == cluster[2] and len(here[2]) == 2  # the bad mask once, its image once
    assert here[3] == cluster[3]


def choose_task_states() -> list[str]:
    """State names of every choose-survey-settings task run so far, oldest first."""
    from prefect import get_client
    from prefect.client.schemas.filters import TaskRunFilter, TaskRunFilterName
    from prefect.client.schemas.sorting import TaskRunSort

    with get_client(sync_client=True) as client:
        runs = client.read_task_runs(
            task_run_filter=TaskRunFilter(name=TaskRunFilterName(like_="choose-survey-settings")),
            sort=TaskRunSort.EXPECTED_START_TIME_ASC,
        )
    return [run.state.name for run in runs]


def test_auto_chooses_once_per_survey_records_it_and_a_grown_survey_chooses_again(
    tmp_path, suim_dir, prefect_api, scheduler
):
    """``unlabelled_rule: auto``: one cached choice per survey before propagation, in the mask
    attributes, the run summary and the catalogue's estimates table; a grown survey chooses
    again (and, as with the 'survey' rule, recomputes every mask)."""
    from plas.stage_one import AUTO_SETTINGS_KEY, survey_jobs, survey_points_key
    from plas_flows.cli import summary_lines
    from plas_flows.reprocess import ReprocessSummary

    catalog = write_catalog(tmp_path, suim_dir, n_images=3, points=24)
    text = catalog.read_text().replace(
        "max_steps: 10}", "max_steps: 10, unlabelled_rule: auto}\n  auto: {max_images: 2, folds: 2}"
    )
    catalog.write_text(text)
    ingest(catalog)
    params = PropagateParams(catalog=str(catalog), survey=SURVEY)
    before = len(choose_task_states())

    first = propagate_survey(params)
    assert first.computed == 3 and first.auto is not None
    chosen = first.auto["rule"]
    assert chosen in ("similarity", "features", "graph", "survey")
    assert 0 <= first.auto["estimate"]["accuracy"] <= 1
    root = load_catalog(catalog).storage.root
    image_id = parquet.read_images(root, SURVEY)["image_id"].iloc[0]
    attrs = MaskStore(root).attrs(SURVEY, image_id)
    assert attrs["auto"] == first.auto
    assert attrs["parameters"]["engine"]["unlabelled_rule"] == chosen  # the resolved setting
    (estimate,) = parquet.read_estimates(root, SURVEY).itertuples(index=False)
    key = survey_points_key(AUTO_SETTINGS_KEY, survey_jobs(load_catalog(catalog), SURVEY))
    assert (estimate.rule, estimate.settings_key) == (chosen, key)
    assert estimate.estimated_accuracy == first.auto["estimate"]["accuracy"]
    assert estimate.accuracy_chosen == first.auto["estimate"]["accuracy_chosen"]
    assert first.auto["default_rule"] == "similarity"
    run = ReprocessSummary(
        storage_root=root, ingest={}, propagation={SURVEY: first}, propagation_scores={},
        evaluation=None,
    )  # fmt: skip
    expected = f"expected point accuracy {100 * first.auto['estimate']['accuracy']:.1f} %"
    (line,) = [line for line in summary_lines(run) if "auto chose" in line]
    assert line.startswith(f"    auto chose {chosen}, conflict factor") and expected in line
    written = stored(catalog)

    second = propagate_survey(params)
    assert second.computed == 0 and second.already_stored == 3
    assert second.auto == first.auto and stored(catalog) == written
    assert choose_task_states()[before:] == ["Completed", "Cached"]

    add_images(tmp_path, suim_dir, suim_names(suim_dir)[3:4])
    ingest(catalog)
    grown = propagate_survey(params)
    assert grown.images == 4 and grown.computed == 4
    assert choose_task_states()[before:] == ["Completed", "Cached", "Completed"]
    (estimate,) = parquet.read_estimates(root, SURVEY).itertuples(index=False)
    assert estimate.settings_key == survey_points_key(
        AUTO_SETTINGS_KEY, survey_jobs(load_catalog(catalog), SURVEY)
    )
    assert estimate.settings_key != key
    assert_one_intact_mask_per_image(catalog)
