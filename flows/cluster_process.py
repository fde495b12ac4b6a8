"""A local Dask cluster (its scheduler and nannies) in a process of its own.

``python -m plas_flows.cluster_process N_WORKERS THREADS_PER_WORKER ADDRESS_FILE`` starts the
cluster with the project's settings, writes the scheduler's address to ``ADDRESS_FILE`` (whole,
by a rename), and serves until its standard input closes: the flow process closes it to stop
the cluster, and it closes by itself when the flow process dies, so no cluster outlives the run
that started it. Standard output and error stay the flow's, for the workers' messages.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def serve(n_workers: int, threads_per_worker: int, address_file: Path) -> None:
    import dask
    from distributed import LocalCluster

    from plas_flows import runtime

    threads = str(runtime.torch_threads_per_worker(n_workers))
    # Set for the process, not a ``with`` block: a nanny hands its worker a shallow copy of this
    # process's configuration, so a worker it restarts after a crash gets the same settings.
    dask.config.set(
        {
            **runtime.FLOW_PROCESS_SETTINGS,
            **runtime.LOCAL_CLUSTER_SETTINGS,
            **runtime.ENGINE_WORKER_SETTINGS,
        }
    )
    with LocalCluster(
        n_workers=n_workers,
        threads_per_worker=threads_per_worker,
        processes=True,
        dashboard_address=None,
        env={"OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads},
    ) as cluster:
        partial = address_file.with_name(address_file.name + ".partial")
        partial.write_text(cluster.scheduler_address)
        os.replace(partial, address_file)
        sys.stdin.read()  # until the flow process closes it, or dies


if __name__ == "__main__":
    serve(int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3]))
