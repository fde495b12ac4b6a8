"""`prefect deploy` from deploy/prefect.yaml on a real server and process worker, end to end."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from support.prefect_server import PrefectHarness

pytestmark = pytest.mark.server


def test_deployment_run_on_a_real_server(tmp_path, suim_dir):
    """Server, work pool, `prefect deploy` from deploy/prefect.yaml, a worker, `prefect
    deployment run`: the run completes and its masks are in Zarr and its rows in Parquet."""
    import re

    from plas.catalog import load_catalog
    from plas.store import parquet
    from plas.store.masks import MaskStore
    from support.suim import SURVEY, write_catalog

    repo = Path(__file__).resolve().parents[1]
    catalog = write_catalog(tmp_path / "survey", suim_dir, n_images=3, n_workers=1)
    with PrefectHarness(home=tmp_path / "prefect-home", logs=tmp_path / "logs") as prefect:
        prefect.start_server(cwd=tmp_path)
        prefect.cli(["work-pool", "create", "plas-process", "--type", "process"], cwd=repo)
        deployed = prefect.cli(
            ["--no-prompt", "deploy", "--all", "--prefect-file", "deploy/prefect.yaml"], cwd=repo
        )
        for name in (
            "reprocess-archive/nightly",
            "reprocess-archive/bulk-dataset",
            "train-and-evaluate/train-evaluate",
        ):
            assert name in deployed
        worker = prefect.start_worker("plas-process", cwd=repo)
        params = json.dumps({"params": {"catalog": str(catalog), "train": False}})
        created = prefect.cli(
            ["deployment", "run", "reprocess-archive/bulk-dataset", "--params", params], cwd=repo
        )
        flow_run_id = re.search(r"UUID: ([0-9a-f-]{36})", created).group(1)
        run = prefect.wait_for_flow_run(flow_run_id, timeout_s=400)
        assert run["state"]["type"] == "COMPLETED", (
            f"{run['state']}\n{prefect.flow_run_logs(flow_run_id)}\n{prefect.log_tail('worker')}"
        )
        artifacts = httpx.post(f"{prefect.api_url}/artifacts/filter", json={}, timeout=10).json()
        keys = {a["key"] for a in artifacts}
        assert {f"survey-{SURVEY}", f"propagation-{SURVEY}", "plas-run-report"} <= keys
        assert worker.poll() is None
    assert all(p.poll() is not None for p in prefect.processes)  # every process we started stopped

    root = load_catalog(catalog).storage.root
    images = parquet.read_images(root, SURVEY)
    assert len(images) == 3
    assert len(parquet.read_points(root, SURVEY)) == 3 * 60
    store = MaskStore(root)
    for image in images.itertuples(index=False):
        mask, agreement = store.read(SURVEY, image.image_id)
        assert mask.shape == (image.height, image.width) and agreement.shape == mask.shape
    assert sorted(store.index(kind="propagated", survey=SURVEY)["image_id"]) == sorted(
        images["image_id"]
    )
    assert len(list(Path(root, "reports", SURVEY).glob("*_overlay.png"))) == 2  # the report's
