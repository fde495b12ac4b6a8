"""Engine alone vs the same images through the propagate flow on 1 and 2 Dask workers.

    .venv/bin/python bench/pipeline.py [--images 8] [--batch-size 4] [--max-side N] [--single]

Engine alone: `plas.propagate` on images already in memory, in this process, with all CPUs.
Flow: `propagate_survey` on a warm LocalCluster (torch imported, encoder built by the worker
plugin), with a fresh store and no cache, so every image is read by URI on a worker,
propagated and written to Zarr, and the flow records, caches, and publishes artifacts.
Orchestration overhead per image = flow wall time x busy workers / images - engine s/image
measured on the workers: what the flow costs beyond the engine's own time (reading images by URI, Zarr
writes, Dask, Prefect), as a share of the engine's time. Engine alone runs before and after the
flows and the faster is kept.
Prints one table.
"""

from __future__ import annotations

import argparse
import os
import shutil
import textwrap
import time
from pathlib import Path

from workspace import REPO, offline_workspace

SURVEY = "bench"


def write_catalog(folder: Path, source: Path, names: list[str], args: argparse.Namespace) -> Path:
    for sub in ("images", "labels"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
        for name in names:
            shutil.copy(source / sub / name, folder / sub / name)
    shutil.copy(source / "legend.txt", folder / "legend.txt")
    engine = {"max_side": args.max_side} if args.max_side else {}
    path = folder / "catalog.yaml"
    path.write_text(
        textwrap.dedent(
            f"""\
            storage: {{root: ./var}}
            surveys:
              - id: {SURVEY}
                images: images
                masks: {{format: index_png, path: labels, ignore: 255}}
                sample_points: {{n: {args.points}, seed: 0}}
                labelset: {{format: index_names, path: legend.txt}}
            propagation:
              ensemble: {str(not args.single).lower()}
              engine: {engine}
            compute: {{batch_size: {args.batch_size}}}
            """
        )
    )
    return path


def engine_alone(catalog_path: Path, batch_size: int) -> float:
    """Seconds per image of plas.propagate on in-memory images (reading them not counted)."""
    import numpy as np
    import torch

    from plas import propagate
    from plas.catalog import load_catalog
    from plas.engine.features import build_encoder
    from plas.images import read_image
    from plas.labels.points import Points
    from plas.store import parquet

    catalog = load_catalog(catalog_path)
    root = catalog.storage.root
    config = catalog.propagation_for(SURVEY, parquet.read_labelset(root, SURVEY))
    images = parquet.read_images(root, SURVEY).sort_values("name")
    points = parquet.read_points(root, SURVEY)
    arrays = [read_image(uri) for uri in images["uri"]]
    point_sets = []
    for image_id in images["image_id"]:
        rows = points[points.image_id == image_id]
        point_sets.append(
            Points(*(rows[c].to_numpy(np.int32) for c in ("row", "column", "class_index")))
        )
    from plas_flows.runtime import torch_threads_per_worker

    torch.set_num_threads(torch_threads_per_worker(1))  # the same threads as one Dask worker gets
    encoder = build_encoder(config.engine, "cpu")
    propagate(arrays[:1], point_sets[:1], config, encoder=encoder, batch_size=1)  # warm-up
    started = time.perf_counter()
    propagate(arrays, point_sets, config, encoder=encoder, batch_size=batch_size)
    return (time.perf_counter() - started) / len(arrays)


def through_flow(catalog_path: Path, warm_catalog: Path, workers: int) -> tuple[float, float]:
    """(wall seconds per image, engine seconds per image measured on the workers)."""
    from plas_flows import runtime
    from plas_flows.params import PropagateParams
    from plas_flows.propagate import propagate_survey

    with runtime.local_cluster(workers) as cluster:
        os.environ[runtime.SCHEDULER_ENV] = cluster.scheduler_address
        propagate_survey(
            PropagateParams(catalog=str(warm_catalog), survey=SURVEY, refresh_cache=True)
        )
        started = time.perf_counter()
        summary = propagate_survey(
            PropagateParams(catalog=str(catalog_path), survey=SURVEY, refresh_cache=True)
        )
        wall = time.perf_counter() - started
        del os.environ[runtime.SCHEDULER_ENV]
    assert summary.computed == summary.images, summary
    return wall / summary.images, summary.engine_seconds_per_image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "eilatmixx")
    parser.add_argument("--images", type=int, default=8)
    parser.add_argument("--points", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=4, help="the catalog default is 4")
    parser.add_argument("--max-side", type=int, default=None)
    parser.add_argument("--single", action="store_true", help="one member instead of the ensemble")
    args = parser.parse_args()

    from plas.catalog import load_catalog
    from plas.ingest import ingest_survey

    names = sorted(p.name for p in (args.data / "images").glob("*.png"))
    work = offline_workspace("plas-bench-pipeline-")
    catalogs = {}
    for label, chosen in (("warm", names[:2]), ("timed", names[: args.images])):
        for workers in (1, 2):
            path = write_catalog(work / f"{label}-{workers}", args.data, chosen, args)
            ingest_survey(load_catalog(path), SURVEY)
            catalogs[label, workers] = path

    engine_before = engine_alone(catalogs["timed", 1], args.batch_size)
    flows = []
    for workers in (1, 2):
        wall, on_worker = through_flow(
            catalogs["timed", workers], catalogs["warm", workers], workers
        )
        busy = min(workers, -(-args.images // args.batch_size))  # workers that get a shard
        label = f"flow, {workers} Dask worker{'s' if workers > 1 else ''}"
        flows.append((label, workers, wall, on_worker, wall * busy))
    # Measured before and after the flows; the faster is kept (a shared machine only slows down).
    engine = min(engine_before, engine_alone(catalogs["timed", 1], args.batch_size))
    rows = [("engine alone (in memory)", 1, engine, engine, None), *flows]

    config = f"ensemble={not args.single}, max_side={args.max_side}, batch={args.batch_size}"
    print(
        f"\nEilatMixx tiles, {args.images} images, {args.points} points, {config}, {os.cpu_count()} CPUs"
    )
    print(
        "| method | images | workers | s/image (wall) | images/s | engine s/image on worker | overhead s/image | overhead % |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for method, workers, wall, on_worker, worker_seconds in rows:
        overhead = "" if worker_seconds is None else f"{worker_seconds - on_worker:.3f}"
        share = (
            ""
            if worker_seconds is None
            else f"{100 * (worker_seconds - on_worker) / on_worker:.1f}"
        )
        print(
            f"| {method} | {args.images} | {workers} | {wall:.3f} | {1 / wall:.2f} | {on_worker:.3f} | {overhead} | {share} |"
        )
    scaling = rows[1][2] / rows[2][2]
    print(
        f"\nscaling 1 -> 2 workers: {scaling:.2f}x images/s; flow (1 worker) vs engine alone: "
        f"{rows[1][2] / engine:.2f}x the time per image"
    )


if __name__ == "__main__":
    main()
