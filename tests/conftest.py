"""Shared fixtures: where the real survey data lives, and an isolated Prefect home per run."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# OpenMP threads that spin while waiting make torch many times slower when other processes
# (Dask workers, a Prefect server) share the cores; set before anything imports torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# Prefect must never phone home or share state between test runs.
os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="plas-test-prefect-"))
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ["DO_NOT_TRACK"] = "1"


# Fixtures that start a Prefect server or a Dask cluster: their tests are marked "server".
SERVER_FIXTURES = {"prefect_api", "cluster", "scheduler"}


@pytest.hookimpl(tryfirst=True)  # before -m deselects by marker
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if SERVER_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.server)


def shared_data_dir() -> Path:
    """The read-only sample data beside the checkout (``../shared/data``), or $PLAS_SHARED_DATA."""
    return Path(os.environ.get("PLAS_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def _require(sub: str) -> Path:
    path = shared_data_dir() / sub
    if not path.is_dir():
        pytest.skip(
            f"sample data {path} is absent: this test needs the public survey data in "
            "../shared/data (set PLAS_SHARED_DATA to point elsewhere)"
        )
    return path


@pytest.fixture(scope="session")
def eilat_dir() -> Path:
    """EilatMixx: images/, labels/ (index PNG, 255 = ignore), legend.txt."""
    return _require("eilatmixx")


@pytest.fixture(scope="session")
def moorea_dir() -> Path:
    """Moorea CoralNet export: images/, all_annotations.csv, labelset.csv."""
    return _require("moorea-coralnet")


@pytest.fixture(scope="session")
def suim_dir() -> Path:
    """SUIM samples: images/ (JPEG), masks/ (RGB colour-coded BMP)."""
    return _require("suim")


@pytest.fixture(scope="module")
def one_torch_thread():
    """Run a module's torch work on one thread: on a shared 2-core machine, OpenMP threads
    waiting on each other run small engine problems many times slower than one thread."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def prefect_api():
    """A Prefect test-harness server for one test module; yields its API URL."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        yield PREFECT_API_URL.value()


@pytest.fixture(scope="module")
def s3_bucket(tmp_path_factory, monkeypatch_module):
    """A local S3-compatible server (moto's server mode) with one empty bucket; yields
    ``s3://<bucket>``. The AWS variables point every client (s3fs, boto) at it, and the cache of
    remote outputs lives in the test's own folder."""
    pytest.importorskip("s3fs", reason="s3fs is a dev dependency: pip install -e '.[dev]'")
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    for name, value in {
        "AWS_ENDPOINT_URL": f"http://{host}:{port}",
        "AWS_ACCESS_KEY_ID": "test",
        "AWS_SECRET_ACCESS_KEY": "test",
        "AWS_DEFAULT_REGION": "us-east-1",
        "PLAS_CACHE_DIR": str(tmp_path_factory.mktemp("plas-cache")),
    }.items():
        monkeypatch_module.setenv(name, value)
    import uuid

    import fsspec
    from s3fs import S3FileSystem

    # fsspec caches one client per set of arguments, and the endpoint comes from the
    # environment: a client left by another module's server would call a closed port.
    S3FileSystem.clear_instance_cache()
    bucket = f"plas-test-{uuid.uuid4().hex[:12]}"  # moto's buckets outlive a server in-process
    fsspec.filesystem("s3", skip_instance_cache=True).mkdir(bucket)
    try:
        yield f"s3://{bucket}"
    finally:
        server.stop()
        S3FileSystem.clear_instance_cache()


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as patch:
        yield patch
