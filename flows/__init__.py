"""Prefect flows that run the plas library over survey archives on Dask workers.

The repository's `flows/` folder installs as the package ``plas_flows`` (a top-level ``flows``
would clash with any other project's). Its modules import each other by that name, so Prefect
can also load a flow by file path (``flows/reprocess.py:reprocess_archive``).

It is the only place that knows about Prefect and Dask: each task calls one `plas/`
function, and :mod:`plas_flows.runtime` alone decides where things run (embedded Prefect or a server,
a LocalCluster, a scheduler address or dask-cuda) and where cached results live.
"""

import ctypes
import os
import platform

M_ARENA_MAX = -8  # mallopt's parameter number (malloc.h)
FLOW_MALLOC_ARENAS = 2

# The embedded (serverless) mode starts a temporary Prefect server; on a busy laptop or CI runner
# its default 20 s start-up allowance is too short. Set before Prefect reads its settings.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
# That temporary server lives for one run and holds no automations, yet its triggers service
# evaluated them every few seconds: idle, the server took 2.6-2.7 % of a core without it and
# 2.8-3.1 % with it (AMD EPYC, 30 s each, twice), taken from the cores the workers compute on.
# Only servers started from a process that imported this package inherit it; a Prefect server
# started on its own (deploy/README.md) keeps its automations.
os.environ.setdefault("PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED", "false")

# The flow process reads small Parquet tables from many threads (Prefect's task threads), and
# Arrow's default pool (mimalloc) keeps what each thread freed: the flow's peak memory grew by
# 60-68 MB over a 1,000-image survey, 29-40 MB with the system allocator (3 runs each, a fast
# engine). Child processes (Dask workers) inherit the choice; a user's own setting wins.
if "ARROW_DEFAULT_MEMORY_POOL" not in os.environ:
    import pyarrow

    os.environ["ARROW_DEFAULT_MEMORY_POOL"] = "system"
    pyarrow.set_memory_pool(pyarrow.system_memory_pool())  # pyarrow may be imported already

# glibc gives each new thread a malloc arena of its own (up to 8 per core) and keeps what the
# thread freed there; the flow process runs many threads (Prefect's task runs, Dask's client),
# so its peak memory grew with the survey: a 1,000-image survey after an 8-image one added
# 35, 35, 36 MB by default and 30, 29, 28 MB with two arenas (a fast engine, 2 workers). Capped
# where this package is first imported (Dask workers import it too, so their threads share two
# arenas as well); MALLOC_ARENA_MAX, read by glibc at start, wins if set.
if "MALLOC_ARENA_MAX" not in os.environ and platform.libc_ver()[0] == "glibc":
    ctypes.CDLL(None).mallopt(M_ARENA_MAX, FLOW_MALLOC_ARENAS)
