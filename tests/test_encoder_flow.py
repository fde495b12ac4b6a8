"""The train-encoder flow and its deployment: parameters validate, and a second run with the
same catalogue and settings is answered by the Prefect task cache."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import yaml

from plas.catalog import load_catalog
from plas.ingest import ingest_catalog
from plas_flows.params import TrainEncoderParams

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CATALOG = """
storage: {{root: {root}}}
surveys:
  - id: demo
    demo: {{n_images: 6, seed: 0}}
    images: {demo}/images
    points: {{format: coralnet, path: {demo}/points.csv}}
    labelset: {{format: coralnet, path: {demo}/labelset.csv}}
dataset:
  split: {{by: source_photo, fractions: {{train: 0.67, validation: 0.33, test: 0.0}}, seed: 0}}
"""


def test_deployment_names_the_flow_with_valid_parameters() -> None:
    spec = yaml.safe_load((REPO / "deploy" / "prefect.yaml").read_text())
    deployment = next(
        d for d in spec["deployments"] if d["entrypoint"].startswith("flows/encoder.py")
    )
    path, name = deployment["entrypoint"].split(":")
    module = path.removesuffix(".py").replace("/", ".")
    flow = getattr(importlib.import_module(module), name)
    assert flow.name == "train-encoder"
    params = TrainEncoderParams.model_validate(deployment["parameters"]["params"])
    assert params.config.labels == "points"


def test_second_flow_run_is_a_task_cache_hit(tmp_path: Path) -> None:
    from prefect.testing.utilities import prefect_test_harness

    from plas_flows.encoder import train_encoder

    path = tmp_path / "catalog.yaml"
    path.write_text(CATALOG.format(root=tmp_path / "var", demo=tmp_path / "demo"))
    ingest_catalog(load_catalog(path))
    params = TrainEncoderParams(
        catalog=str(path),
        config={
            "labels": "points",
            "iterations": 2,
            "crop_size": 48,
            "batch_size": 2,
            "monitor_crops": 2,
            "device": "cpu",
        },
    )
    with prefect_test_harness(server_startup_timeout=180):
        first = train_encoder(params)
        weights = Path(first.weights)
        assert weights.parent == tmp_path / "var" / "models" and weights.is_file()
        stamp = weights.stat().st_mtime_ns
        # Without its card the library would retrain; the task cache must answer first.
        weights.with_suffix(".card.json").unlink()
        second = train_encoder(params)
    assert second == first and weights.stat().st_mtime_ns == stamp
