"""Scale: the whole Stage One pipeline (`plas run --no-train`) on 8, 100 and 1,000 demo images.

For each size, a fresh storage root and the same warm Dask cluster (N single-thread workers,
as a long-running deployment keeps one): the run's wall time; the engine's seconds per image
measured on the workers, and in a separate process on the same images at one thread; the
orchestration overhead, (wall x workers - engine seconds on the workers) / engine seconds,
which counts ingest, reading and writing, Dask and Prefect; the CPU that the flow process (with
the local Dask scheduler) and Prefect's server take from the workers' cores; the workers' CPU
seconds per image and their memory after the run; the flow process's peak RSS (reset before each
run); an unchanged rerun; and, at the largest size, the survey grown by 10 %. The engine alone is
measured before and after the runs, because a VM's speed can drift within the hour.
After every run the store must hold one complete mask per image and the points table every
point row of the export. The surveys are made, and the stores checked, in a helper process, so
that the flow process's peak memory is the flow's alone (they read the 110,000-row point
export with pandas, and glibc keeps what that freed). Prints one table.

The demo generator draws one image in a third of a second, so the survey is made of
``--distinct`` generated images, each repeated with one pixel changed: every image has its
own content hash (the pipeline's image id) and its own mask.

    .venv/bin/python bench/scale.py [--sizes 8,100,1000] [--workers 2]
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import multiprocessing
import os
import shutil
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from PIL import Image
from workspace import offline_workspace

SURVEY = "scale"


def make_archive(folder: Path, images: int, distinct: int) -> Path:
    """``images`` demo images (``distinct`` drawn, the rest copies with one pixel changed), their
    masks and one CoralNet point export."""
    from plas.demo import write_demo_survey

    base = write_demo_survey(folder / "base", n_images=distinct)
    points = pd.read_csv(base / "points.csv")
    for sub in ("images", "masks"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    tables = []
    for index in range(images):
        source = f"demo_{index % distinct:03d}.png"
        name = f"img_{index:05d}.png"
        pixels = np.array(Image.open(base / "images" / source))
        pixels[0, 0] = [index % 256, (index // 256) % 256, 7]  # a content hash of its own
        Image.fromarray(pixels).save(folder / "images" / name)
        shutil.copy(base / "masks" / source, folder / "masks" / name)
        tables.append(points[points.Name == source].assign(Name=name))
    pd.concat(tables).to_csv(folder / "points.csv", index=False)
    shutil.copy(base / "labelset.csv", folder / "labelset.csv")
    return folder


def subset(archive: Path, folder: Path, images: int) -> Path:
    """The first ``images`` of the archive as a survey folder (hard links) with a catalog."""
    for sub in ("images", "masks"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    names = sorted(p.name for p in (archive / "images").iterdir())[:images]
    for name in names:
        for sub in ("images", "masks"):
            target = folder / sub / name
            if not target.exists():
                os.link(archive / sub / name, target)
    points = pd.read_csv(archive / "points.csv")
    points[points.Name.isin(names)].to_csv(folder / "points.csv", index=False)
    shutil.copy(archive / "labelset.csv", folder / "labelset.csv")
    return folder


def write_catalog(survey: Path, root: Path, workers: int) -> Path:
    path = survey / "catalog.yaml"
    path.write_text(
        textwrap.dedent(
            f"""\
            storage: {{root: {root}}}
            surveys:
              - id: {SURVEY}
                images: {survey / "images"}
                points: {{format: coralnet, path: {survey / "points.csv"}}}
                labelset: {{format: coralnet, path: {survey / "labelset.csv"}}}
                masks: {{format: index_png, path: {survey / "masks"}, ignore: 255}}
            dataset: {{train: [{SURVEY}], evaluate: [{SURVEY}]}}
            compute: {{n_workers: {workers}}}
            """
        )
    )
    return path


def cpu_seconds() -> dict[str, float]:
    """CPU seconds so far of the flow (this process and the local Dask cluster's own, with the
    scheduler and nannies), of Prefect's temporary server and of the Dask workers (all children
    of this process)."""
    import psutil

    def used(process: psutil.Process) -> float:
        times = process.cpu_times()
        return times.user + times.system

    totals = {"flow": used(psutil.Process()), "server": 0.0, "workers": 0.0}
    for child in psutil.Process().children(recursive=True):
        try:
            command = " ".join(child.cmdline())
            role = (
                "server" if "uvicorn" in command
                else "workers" if is_dask_worker(child)
                else "flow" if "plas_flows.cluster_process" in command
                else ""
            )  # fmt: skip
            if role:
                totals[role] += used(child)
        except psutil.NoSuchProcess:
            continue
    return totals


def is_dask_worker(process) -> bool:
    """A worker the cluster's nannies spawned: the bench's own helper process is spawned the
    same way, but by this process."""
    return "spawn_main" in " ".join(process.cmdline()) and process.ppid() != os.getpid()


def worker_rss_mb() -> float:
    """The largest resident memory of the Dask workers now (growth across runs means a leak)."""
    import psutil

    sizes = [
        child.memory_info().rss / 2**20
        for child in psutil.Process().children(recursive=True)
        if is_dask_worker(child)
    ]
    return max(sizes, default=float("nan"))


def reset_peak_rss() -> None:
    """Linux: start this process's peak RSS (VmHWM) again from its current RSS, once glibc has
    handed back what earlier runs freed (about 0.5 MB a run that it keeps otherwise, whatever
    the survey's size), so that the peak is this run's."""
    gc.collect()
    ctypes.CDLL(None).malloc_trim(0)
    Path("/proc/self/clear_refs").write_text("5")


def peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run_pipeline(catalog: Path) -> tuple[float, Any, float, dict[str, float]]:
    """(wall seconds, the run's summary, peak RSS MB, CPU seconds by process role) of one
    `plas run --no-train`."""
    from plas_flows.params import ReprocessParams
    from plas_flows.reprocess import reprocess_archive

    reset_peak_rss()
    before = cpu_seconds()
    started = time.perf_counter()
    result = reprocess_archive(ReprocessParams(catalog=str(catalog), train=False))
    wall = time.perf_counter() - started
    after = cpu_seconds()
    used = {role: after[role] - before[role] for role in before}
    return wall, result, peak_rss_mb(), used


def check_complete(catalog: Path, images: int) -> None:
    """One complete mask per image and every exported point row in the points table."""
    from plas.catalog import load_catalog
    from plas.store import parquet
    from plas.store.masks import MaskStore

    root = load_catalog(catalog).storage.root
    ids = parquet.read_images(root, SURVEY)["image_id"]
    store = MaskStore(root)
    missing = [i for i in ids if not store.has(SURVEY, i)]
    exported = len(pd.read_csv(catalog.parent / "points.csv"))
    stored = len(parquet.read_points(root, SURVEY))
    if len(ids) != images or missing or stored != exported:
        raise SystemExit(
            f"{catalog}: {len(ids)} of {images} images catalogued, {len(missing)} masks "
            f"missing, {stored} of {exported} point rows stored"
        )


def engine_alone(survey: Path, images: int, copies: int = 1) -> float:
    """Seconds per image of plas.propagate at one thread, in a fresh process, on the first
    ``images`` images of the survey (one warm-up first, as a worker has); with ``copies``, that
    many such processes run at once (as the workers do) and their mean is returned."""
    code = textwrap.dedent(
        f"""\
        import sys, time
        import numpy as np, pandas as pd, torch
        from PIL import Image
        from plas import propagate
        from plas.config import PropagationConfig
        from plas.engine.features import build_encoder
        from plas.labels.labelset import read_labelset
        from plas.labels.points import Points
        torch.set_num_threads(1)
        folder = {str(survey)!r}
        codes = list(read_labelset(folder + "/labelset.csv", "coralnet").codes)
        table = pd.read_csv(folder + "/points.csv")
        names = sorted(table.Name.unique())[: {images} + 1]
        images, points = [], []
        for name in names:
            rows = table[table.Name == name]
            images.append(np.array(Image.open(folder + "/images/" + name).convert("RGB")))
            classes = rows.Label.map(codes.index).to_numpy(np.int32)
            points.append(Points(rows.Row.to_numpy(np.int32), rows.Column.to_numpy(np.int32),
                                 classes))
        config = PropagationConfig()
        encoder = build_encoder(config.engine)
        propagate(images[0], points[0], config, encoder=encoder)
        started = time.perf_counter()
        propagate(images[1:], points[1:], config, encoder=encoder)
        print((time.perf_counter() - started) / (len(images) - 1))
        """
    )
    runs = [
        subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        for _ in range(copies)
    ]
    seconds = []
    for run in runs:
        out, _ = run.communicate()
        if run.returncode:
            raise SystemExit(f"the in-process engine failed (exit {run.returncode})")
        seconds.append(float(out.split()[-1]))
    return sum(seconds) / len(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="8,100,1000")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--distinct", type=int, default=110, help="images actually generated")
    parser.add_argument("--engine-images", type=int, default=8, help="for the in-process engine")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    grown = sizes[-1] + sizes[-1] // 10
    work = offline_workspace("plas-bench-scale-")
    helper = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))

    def in_helper(function, *arguments):
        return helper.submit(function, *arguments).result()

    started = time.perf_counter()
    archive = in_helper(make_archive, work / "archive", grown, min(args.distinct, grown))
    print(f"archive of {grown} images made in {time.perf_counter() - started:.0f} s", flush=True)
    alone_before = engine_alone(archive, args.engine_images)

    from plas_flows import runtime

    rows = []
    with runtime.local_cluster(args.workers) as cluster:
        os.environ[runtime.SCHEDULER_ENV] = cluster.scheduler_address
        warm_survey = in_helper(subset, archive, work / "warm", 2)
        run_pipeline(write_catalog(warm_survey, work / "warm-root", args.workers))
        warm_rss = worker_rss_mb()  # workers import torch and build the encoder once, as in service
        for size in sizes:
            survey = in_helper(subset, archive, work / f"survey-{size}", size)
            catalog = write_catalog(survey, work / f"root-{size}", args.workers)
            wall, result, rss, cpu = run_pipeline(catalog)
            summary = result.propagation[SURVEY]
            stages = (result.ingest[SURVEY].seconds, summary.seconds)
            workers_rss = worker_rss_mb()
            in_helper(check_complete, catalog, size)
            rerun, again, _, _ = run_pipeline(catalog)
            assert again.propagation[SURVEY].computed == 0, again
            grown_wall = grown_computed = None
            if size == sizes[-1]:
                in_helper(subset, archive, survey, grown)  # the same folder, 10 % more images
                grown_wall, bigger, _, _ = run_pipeline(catalog)
                grown_computed = bigger.propagation[SURVEY].computed
                in_helper(check_complete, catalog, grown)
            engine_workers = summary.engine_seconds_per_image
            engine_seconds = engine_workers * summary.computed
            overhead = (wall * args.workers - engine_seconds) / engine_seconds
            flow_cpu, server_cpu = (100 * cpu[role] / wall for role in ("flow", "server"))
            rows.append((size, wall, *stages, summary.shards, engine_workers, overhead, rss, rerun,
                         grown_wall, grown_computed, flow_cpu, server_cpu, cpu["workers"] / size,
                         workers_rss))  # fmt: skip
            print(f"{size} images done: {wall:.1f} s", flush=True)
        del os.environ[runtime.SCHEDULER_ENV]
    helper.shutdown()
    alone_after = engine_alone(archive, args.engine_images)
    side_by_side = engine_alone(archive, args.engine_images, copies=args.workers)
    alone = (alone_before + alone_after) / 2  # the machine's speed may drift during the runs
    print(f"\nplas run --no-train, demo images 320x240, ensemble, {args.workers} workers x 1 thread, "
          f"{os.cpu_count()} CPUs; engine alone at one thread: {alone_before:.3f} s/image before "
          f"the runs, {alone_after:.3f} after (the targets use their mean, {alone:.3f}); "
          f"{args.workers} such engines at once: {side_by_side:.3f} s/image each "
          f"({side_by_side / alone_after:.2f}x); Dask workers' RSS after the warm-up run: "
          f"{warm_rss:.0f} MB")  # fmt: skip
    print(
        "| images | wall s | ingest s | propagation s | Prefect tasks | wall s/image | "
        "target (engine alone / workers) | engine s/image "
        "in workers | vs alone | overhead % | flow peak RSS MB | rerun wall s | "
        "grown +10 % wall s (computed) | flow and Dask scheduler CPU, % of a core | "
        "Prefect server CPU, % of a core | "
        "worker CPU s/image | "
        "worker RSS MB |"
    )
    print(
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- "
        "| ---: | ---: | ---: | ---: |"
    )
    for (size, wall, ingest, propagation, tasks, on_workers, overhead, rss, rerun, grown_wall,
         computed, flow_cpu, server_cpu, worker_cpu, workers_rss) in rows:  # fmt: skip
        grown_text = "" if grown_wall is None else f"{grown_wall:.1f} ({computed})"
        print(
            f"| {size} | {wall:.1f} | {ingest:.1f} | {propagation:.1f} | {tasks} | "
            f"{wall / size:.3f} | {alone / args.workers:.3f} | "
            f"{on_workers:.3f} | {on_workers / alone:.2f}x | {100 * overhead:.1f} | {rss:.0f} | "
            f"{rerun:.1f} | {grown_text} | {flow_cpu:.1f} | {server_cpu:.1f} | {worker_cpu:.3f} | "
            f"{workers_rss:.0f} |"
        )


if __name__ == "__main__":
    main()
