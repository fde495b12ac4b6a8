"""fit_encoder on real EilatMixx tiles: killed and resumed, resumed = uninterrupted, cached,
and a short dense training lowers the SSN loss."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from plas.config import EncoderTrainConfig, EngineConfig, PropagationConfig
from plas.encoder.data import EncoderSample
from plas.encoder.train import fit_encoder
from plas.engine.features import build_encoder, load_encoder_state
from plas.images import read_image
from plas.labels.masks import read_index_mask
from plas.segment.card import read_card
from plas.version import code_version

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TILES = ("1v6kubz3rj00.png", "1v6kubz3rj01.png", "LFT_0178.JPG01.png")
# 138 x 92 tiles, 48-pixel crops, 9 superpixels: an iteration takes a fraction of a second.
TINY = dict(
    scale=0.1,
    crop_size=48,
    batch_size=2,
    num_superpixels=9,
    ssn_iterations=3,
    monitor_crops=4,
    device="cpu",
    seed=3,
)

CHILD = textwrap.dedent(
    """
    import sys
    import torch
    from plas.config import EncoderTrainConfig
    from plas.encoder.data import EncoderSample
    from plas.encoder.train import fit_encoder
    from plas.images import read_image
    from plas.labels.masks import read_index_mask

    torch.set_num_threads(1)
    eilat, out_dir, settings = sys.argv[1], sys.argv[2], sys.argv[3]
    samples = [EncoderSample(read_image(f"{eilat}/images/{n}"), read_index_mask(f"{eilat}/labels/{n}"))
               for n in sys.argv[4:]]
    fit_encoder(samples, EncoderTrainConfig.model_validate_json(settings), out_dir)
    """
)


def dense_samples(eilat_dir: Path) -> list[EncoderSample]:
    return [
        EncoderSample(
            read_image(eilat_dir / "images" / n), read_index_mask(eilat_dir / "labels" / n), n
        )
        for n in TILES
    ]


def test_killed_training_resumes_from_its_checkpoint(eilat_dir: Path, tmp_path: Path) -> None:
    config = EncoderTrainConfig(iterations=1000, checkpoint_interval=3, **TINY)
    checkpoint = tmp_path / "encoder.last.pt"
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            CHILD,
            str(eilat_dir),
            str(tmp_path),
            config.model_dump_json(),
            *TILES,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        _wait_for(checkpoint, process, timeout=300)
    finally:
        os.kill(process.pid, signal.SIGKILL)  # a real kill, possibly in the middle of a save
        process.wait()
    assert process.returncode == -signal.SIGKILL
    killed_at = len(torch.load(checkpoint, weights_only=True)["history"])
    assert killed_at >= 3 and killed_at % 3 == 0
    assert not (tmp_path / "encoder.pt").exists()

    finish = killed_at + 2
    result = fit_encoder(
        dense_samples(eilat_dir), config.model_copy(update={"iterations": finish}), tmp_path
    )
    assert result.resumed_from_iteration == killed_at and not result.cache_hit
    assert [r.iteration for r in result.history] == list(range(1, finish + 1))
    # The weights are a plain encoder state dict the engine loads, with a card beside them.
    engine = EngineConfig(weights=result.weights)
    encoder = build_encoder(EngineConfig())
    assert set(load_encoder_state(result.weights, encoder)) == set(encoder.state_dict())
    build_encoder(engine)
    card = read_card(result.weights)
    assert card["code_version"] == code_version() and card["cache_key"] == result.cache_key
    assert card["metrics"]["iterations"] == finish and card["parameters"]["labels"] == "dense"


def _wait_for(path: Path, process: subprocess.Popen, timeout: float) -> None:
    import time

    deadline = time.monotonic() + timeout
    while not path.is_file():
        if process.poll() is not None:
            raise AssertionError(f"training exited early: {process.stderr.read().decode()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no checkpoint {path} within {timeout} s")
        time.sleep(0.05)


def test_resumed_training_equals_an_uninterrupted_one(eilat_dir: Path, tmp_path: Path) -> None:
    samples = dense_samples(eilat_dir)
    config = EncoderTrainConfig(iterations=4, checkpoint_interval=2, **TINY)
    straight = fit_encoder(samples, config, tmp_path / "straight")
    fit_encoder(samples, config.model_copy(update={"iterations": 2}), tmp_path / "stopped")
    resumed = fit_encoder(samples, config, tmp_path / "stopped")
    assert resumed.resumed_from_iteration == 2
    assert resumed.history[-1].loss == pytest.approx(straight.history[-1].loss, rel=1e-5)
    for key, value in straight.state_dict.items():
        assert torch.allclose(value.float(), resumed.state_dict[key].float(), atol=1e-6), key


def test_rerun_with_the_same_inputs_is_a_cache_hit(eilat_dir: Path, tmp_path: Path) -> None:
    samples = dense_samples(eilat_dir)
    config = EncoderTrainConfig(iterations=2, **TINY)
    first = fit_encoder(samples, config, tmp_path)
    weights = Path(first.weights)
    stamp = weights.stat().st_mtime_ns
    again = fit_encoder(samples, config, tmp_path)
    assert again.cache_hit and again.history == [] and weights.stat().st_mtime_ns == stamp
    assert again.cache_key == first.cache_key
    assert all(torch.equal(again.state_dict[k], v) for k, v in first.state_dict.items())
    # Other settings, other data or another starting encoder are not the same training.
    other = fit_encoder(
        samples, config.model_copy(update={"learning_rate": 2e-4}), tmp_path / "other"
    )
    assert not other.cache_hit and other.cache_key != first.cache_key
    fewer = fit_encoder(samples[:2], config, tmp_path / "fewer")
    assert fewer.cache_key != first.cache_key
    reseeded = PropagationConfig(engine=EngineConfig(seed=1))
    assert fit_encoder(samples, config, propagation=reseeded).cache_key != first.cache_key


def test_refuses_to_resume_with_other_settings(eilat_dir: Path, tmp_path: Path) -> None:
    samples = dense_samples(eilat_dir)
    fit_encoder(samples, EncoderTrainConfig(iterations=1, **TINY), tmp_path)
    changed = EncoderTrainConfig(iterations=2, **{**TINY, "crop_size": 32})
    with pytest.raises(ValueError, match="crop_size"):
        fit_encoder(samples, changed, tmp_path)
    with pytest.raises(ValueError, match="labels are dense but the config asks for points"):
        fit_encoder(samples, EncoderTrainConfig(labels="points", **TINY))


def test_short_dense_training_lowers_the_loss(eilat_dir: Path) -> None:
    settings = {
        **TINY,
        "scale": 0.25,
        "crop_size": 64,
        "num_superpixels": 16,
        "monitor_crops": 8,
        "learning_rate": 1e-3,
    }
    result = fit_encoder(dense_samples(eilat_dir), EncoderTrainConfig(iterations=30, **settings))
    assert result.weights is None and len(result.history) == 30
    assert result.monitor_loss_after < result.monitor_loss_before


def test_weights_in_a_bucket_resume_cache_and_load_from_there(
    eilat_dir: Path, s3_bucket: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Encoder weights under an S3 storage root: each checkpoint reaches the bucket, a longer
    run on another machine (an empty local cache) resumes from the bucket's checkpoint, a rerun
    there is a cache hit, and the engine loads the weights by their URL."""
    import fsspec

    samples = dense_samples(eilat_dir)
    out = f"{s3_bucket}/models/encoder-run"
    first = fit_encoder(samples, EncoderTrainConfig(iterations=2, **TINY), out)
    assert first.weights == f"{out}/encoder.pt"
    bucket = fsspec.filesystem("s3", skip_instance_cache=True)
    stored = sorted(p.rsplit("/", 1)[1] for p in bucket.ls(out.removeprefix("s3://")))
    assert stored == ["encoder.card.json", "encoder.last.pt", "encoder.pt"]

    monkeypatch.setenv("PLAS_CACHE_DIR", str(tmp_path / "other-machine"))
    longer = EncoderTrainConfig(iterations=4, **TINY)
    resumed = fit_encoder(samples, longer, out)
    assert resumed.resumed_from_iteration == 2 and not resumed.cache_hit
    monkeypatch.setenv("PLAS_CACHE_DIR", str(tmp_path / "third-machine"))
    again = fit_encoder(samples, longer, out)
    assert again.cache_hit and again.cache_key == resumed.cache_key
    loaded = build_encoder(EngineConfig(weights=again.weights)).state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in resumed.state_dict.items())
    assert read_card(again.weights)["metrics"]["iterations"] == 4
