"""The whole pipeline with its storage root in an object store: `plas run`, killed while it
trains, resumed, and one complete model in the bucket (moto's S3 server, a real Prefect server)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from support.demo import DEMO_SURVEY

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
EPOCHS = 6

CATALOG = (
    """
storage: {{root: {root}}}
compute: {{n_workers: 1}}
surveys:"""
    + DEMO_SURVEY
    + """dataset:
  train: [demo]
  evaluate: [demo]
  split: {{by: source_photo, fractions: {{train: 0.5, validation: 0.25, test: 0.25}}, seed: 0}}
training: {{epochs: {epochs}, batch_size: 2, crop_size: 64, crops_per_image: 2, scale: 0.5,
            tile_size: 128, tile_overlap: 16, device: cpu, pretrained: none}}
"""
)


def plas_run(catalog: Path, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "plas.cli", "run", str(catalog)],
        cwd=catalog.parent,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def read_checkpoint(fs, path: str, local: Path) -> dict:
    fs.get_file(path, str(local))
    return torch.load(local, map_location="cpu", weights_only=True)


def test_killed_run_resumes_from_the_bucket_and_leaves_one_complete_model(
    tmp_path, s3_bucket, prefect_api
):
    import fsspec

    root = f"{s3_bucket}/survey-root"
    catalog = tmp_path / "catalog.yaml"
    catalog.write_text(CATALOG.format(root=root, demo=tmp_path / "demo", epochs=EPOCHS))
    env = {**os.environ, "PREFECT_API_URL": prefect_api, "PLAS_CACHE_DIR": str(tmp_path / "a")}
    env.pop("PLAS_DASK_SCHEDULER", None)
    fs = fsspec.filesystem("s3", skip_instance_cache=True)

    def checkpoints() -> list[str]:
        fs.invalidate_cache()
        return fs.glob(f"{root.removeprefix('s3://')}/models/*/last.pt")

    first = plas_run(catalog, env)
    try:
        deadline = time.monotonic() + 600
        while not checkpoints():
            assert first.poll() is None, first.communicate()[0][-3000:]
            assert time.monotonic() < deadline, "no checkpoint reached the bucket"
            time.sleep(0.2)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
        first.wait(timeout=30)
    (interrupted,) = checkpoints()
    at_kill = read_checkpoint(fs, interrupted, tmp_path / "at-kill.pt")
    epoch_at_kill = at_kill["epoch"]
    assert 1 <= epoch_at_kill < EPOCHS

    # A fresh machine: nothing cached locally, so the resumed run must find last.pt in the bucket.
    env["PLAS_CACHE_DIR"] = str(tmp_path / "b")
    second = plas_run(catalog, env)
    output, _ = second.communicate(timeout=900)
    assert second.returncode == 0, output[-3000:]

    model_dirs = fs.glob(f"{root.removeprefix('s3://')}/models/*")
    assert len(model_dirs) == 1, model_dirs
    names = {path.removeprefix(model_dirs[0] + "/") for path in fs.find(model_dirs[0])}
    assert {"best.pt", "best.card.json", "last.pt", "last.card.json"} <= names
    assert not [n for n in names if n.rsplit("/", 1)[-1].startswith(".")], names  # no partial
    last = read_checkpoint(fs, f"{model_dirs[0]}/last.pt", tmp_path / "last.pt")
    assert last["epoch"] == EPOCHS
    assert [r["epoch"] for r in last["history"]] == list(range(1, EPOCHS + 1))
    # Resumed, not restarted: the epochs before the kill are the interrupted run's own records
    # (a restart would have timed them again).
    assert last["history"][:epoch_at_kill] == at_kill["history"]
    reports = [n for n in names if n.startswith("evaluation-") and n.endswith("/scores.json")]
    assert reports, f"no evaluation report in the bucket: {sorted(names)}"
