"""`plas train-encoder` over an ingested catalogue (the demo survey): a points-only run opens
no mask file, a rerun is a cache hit, and the weights go straight into `plas propagate`."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from plas.catalog import load_catalog
from plas.cli import main
from plas.config import EncoderTrainConfig
from plas.encoder.catalog import encoder_images, train_encoder
from plas.ingest import ingest_catalog
from plas.labels.masks import read_index_mask
from support.demo import DEMO_SURVEY

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CATALOG = (
    """
storage: {{root: {root}}}
surveys:"""
    + DEMO_SURVEY
    + """dataset:
  split: {{by: source_photo, fractions: {{train: 0.67, validation: 0.33, test: 0.0}}, seed: 0}}
"""
)
QUICK = ["--iterations", "4", "--crop-size", "48", "--batch-size", "2", "--device", "cpu"]

_opened: list[str] = []
_recording = False


def _record_open(event: str, args: tuple) -> None:
    if _recording and event == "open" and isinstance(args[0], (str, bytes, Path)):
        _opened.append(str(args[0]))


sys.addaudithook(_record_open)  # audit hooks cannot be removed; this one records only when asked


def opened_during(call) -> list[str]:
    """Every path passed to open() (Python's and os.open) while ``call`` runs."""
    global _recording
    _opened.clear()
    _recording = True
    try:
        call()
    finally:
        _recording = False
    return list(_opened)


@pytest.fixture(scope="module")
def catalog_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("catalog")
    path = folder / "catalog.yaml"
    path.write_text(CATALOG.format(root=folder / "var", demo=folder / "demo"))
    ingest_catalog(load_catalog(path))  # also imports the dense masks into the store
    return path


def test_points_run_reads_no_mask_and_reruns_from_cache(
    catalog_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = catalog_path.parent / "models" / "points.pt"
    args = ["train-encoder", str(catalog_path), "--labels", "points", "--out", str(out), *QUICK]
    codes: list[int] = []
    opened = opened_during(lambda: codes.append(main(args)))
    assert codes == [0] and out.is_file() and out.with_suffix(".card.json").is_file()
    demo = catalog_path.parent / "demo"
    images = [p for p in opened if p.startswith(str(demo / "images"))]
    assert len(set(images)) == 4  # the train split's 4 images were read, so reads are seen
    masks = [p for p in opened if str(demo / "masks") in p or "ground_truth" in p]
    assert masks == []
    first = capsys.readouterr().out
    assert "iteration 4/4" in first and "cache hit" not in first

    stamp = out.stat().st_mtime_ns
    assert main(args) == 0
    assert "cache hit" in capsys.readouterr().out and out.stat().st_mtime_ns == stamp


def test_dense_run_reads_the_ground_truth_layer(catalog_path: Path, tmp_path: Path) -> None:
    """The same check sees mask reads when there are some (so the points test can fail)."""
    catalog = load_catalog(catalog_path)
    config = EncoderTrainConfig(
        labels="dense", iterations=1, crop_size=48, batch_size=2, monitor_crops=2, device="cpu"
    )
    opened = opened_during(lambda: train_encoder(catalog, None, tmp_path / "dense.pt", config))
    assert any("ground_truth" in p for p in opened)
    images = encoder_images(catalog, ["demo"], "dense")
    assert len(images.rows) == 4 and images.points is None


def test_trained_weights_round_trip_into_plas_propagate(catalog_path: Path, tmp_path: Path) -> None:
    weights = tmp_path / "encoder.pt"
    assert (
        main(
            [
                "train-encoder",
                str(catalog_path),
                "--labels",
                "dense",
                "--out",
                str(weights),
                "--learning-rate",
                "1e-3",
                *QUICK,
            ]
        )
        == 0
    )
    demo = catalog_path.parent / "demo"
    common = [
        "propagate",
        "--images",
        str(demo / "images"),
        "--points",
        str(demo / "points.csv"),
        "--labelset",
        str(demo / "labelset.csv"),
        "--single",
        "--max-side",
        "160",
    ]
    assert main([*common, "--out", str(tmp_path / "random")]) == 0
    assert main([*common, "--out", str(tmp_path / "trained"), "--weights", str(weights)]) == 0
    names = sorted(p.name for p in (tmp_path / "random").glob("*.png"))
    assert len(names) == 6
    differing = sum(
        not np.array_equal(
            read_index_mask(tmp_path / "random" / n), read_index_mask(tmp_path / "trained" / n)
        )
        for n in names
    )
    assert differing >= 1


def test_mask_keys_follow_the_weights_content_not_their_path(
    catalog_path: Path, tmp_path: Path
) -> None:
    """A retrained encoder written over the same file must recompute the survey's masks."""
    import torch

    from plas.config import EngineConfig
    from plas.engine.features import build_encoder
    from plas.stage_one import survey_jobs

    weights = tmp_path / "encoder.pt"
    catalog = load_catalog(catalog_path)

    def keys_with(seed: int) -> list[str]:
        torch.save(build_encoder(EngineConfig(seed=seed)).state_dict(), weights)
        engine = catalog.propagation.engine.model_copy(update={"weights": str(weights)})
        propagation = catalog.propagation.model_copy(update={"engine": engine})
        return [
            j.key
            for j in survey_jobs(catalog.model_copy(update={"propagation": propagation}), "demo")
        ]

    first = keys_with(0)
    assert len(first) == 6 and keys_with(0) == first
    assert not set(keys_with(1)) & set(first)
