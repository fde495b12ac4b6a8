"""Start a long-lived Dask cluster from a spec file and print its scheduler address.

    python deploy/clusters/start_cluster.py deploy/clusters/local.yaml

Then point the flows at it without touching their code:
``export PLAS_DASK_SCHEDULER=tcp://HOST:8786`` (or ``compute.scheduler_address`` in the catalog).
The spec's ``kind`` picks the cluster class; ``options`` go to its constructor unchanged;
``scale`` (workers or jobs) is applied after start-up.
"""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

import yaml

CLUSTER_CLASSES = {
    "local": "distributed:LocalCluster",
    "local-cuda": "dask_cuda:LocalCUDACluster",
    "slurm": "dask_jobqueue:SLURMCluster",
    "pbs": "dask_jobqueue:PBSCluster",
}


def cluster_class(kind: str) -> type:
    """Import the class for ``kind``, naming the package to install when it is missing."""
    if kind not in CLUSTER_CLASSES:
        raise SystemExit(
            f"unknown cluster kind {kind!r}; expected one of {sorted(CLUSTER_CLASSES)}"
        )
    module_name, class_name = CLUSTER_CLASSES[kind].split(":")
    try:
        return getattr(importlib.import_module(module_name), class_name)
    except ImportError as error:
        package = module_name.replace("_", "-")
        raise SystemExit(
            f"cluster kind {kind!r} needs `pip install {package}` ({error})"
        ) from error


def main(spec_path: str) -> None:
    import dask

    from plas_flows.runtime import ENGINE_WORKER_SETTINGS

    spec = yaml.safe_load(Path(spec_path).read_text())
    dask.config.set(ENGINE_WORKER_SETTINGS)  # memory stays mapped, no stack profiler
    cluster = cluster_class(spec["kind"])(**spec.get("options", {}))
    if spec.get("scale"):
        cluster.scale(spec["scale"])
    print(f"scheduler address: {cluster.scheduler_address}", flush=True)
    print(f"export PLAS_DASK_SCHEDULER={cluster.scheduler_address}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        cluster.close()


if __name__ == "__main__":
    main(sys.argv[1])
