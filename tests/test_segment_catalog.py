"""Stage Two over a catalogue: ingest the demo survey, train from the store's propagated layer
through the CLI, predict into the store, evaluate against dense masks and held-out points."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from plas.catalog import load_catalog
from plas.cli import main
from plas.ingest import ingest_catalog
from plas.segment.card import read_card
from plas.segment.catalog_data import evaluation_sets, image_table, training_data
from plas.segment.model import read_checkpoint
from plas.store.masks import MaskStore
from plas.store.parquet import read_images, read_points
from support.demo import DEMO_SURVEY

CATALOG = (
    """
storage: {{root: {root}}}
surveys:"""
    + DEMO_SURVEY
    + """  - id: demo-points
    images: {demo}/images
    points: {{format: coralnet, path: {demo}/points.csv}}
    labelset: {{format: coralnet, path: {demo}/labelset.csv}}
dataset:
  train: [demo]
  evaluate: [demo, demo-points]
  split: {{by: source_photo, fractions: {{train: 0.5, validation: 0.25, test: 0.25}}, seed: 0}}
training: {{epochs: 2, batch_size: 2, crop_size: 64, crops_per_image: 2, scale: 0.5,
            tile_size: 128, tile_overlap: 16, device: cpu}}
"""
)


@pytest.fixture(scope="module")
def catalog_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo survey ingested twice (with and without dense masks), and stand-in propagated
    masks (the dense masks with a band left unlabelled) in the store's propagated layer."""
    folder = tmp_path_factory.mktemp("catalog")
    path = folder / "catalog.yaml"
    path.write_text(CATALOG.format(root=folder / "var", demo=folder / "demo"))
    catalog = load_catalog(path)
    ingest_catalog(catalog)
    store = MaskStore(catalog.storage.root)
    for image_id in read_images(catalog.storage.root, "demo")["image_id"]:
        mask, _ = store.read("demo", image_id, kind="ground_truth")
        propagated = mask.copy()
        propagated[:, :40] = 255
        store.write("demo", image_id, propagated, np.full_like(mask, 3), {"method": "test"})
    return path


def test_split_keeps_photos_apart_and_training_data_reads_the_store(catalog_path: Path) -> None:
    catalog = load_catalog(catalog_path)
    table = image_table(catalog)
    assert set(table["split"]) == {"train", "validation", "test"}
    assert table.groupby("group")["split"].nunique().max() == 1
    data = training_data(catalog)
    assert {s.survey for s in data.train} == {"demo"}
    assert all(s.mask.kind == "propagated" for s in data.train)
    assert (data.train[0].mask()[:, :40] == 255).all()  # really the propagated layer
    assert data.description["validation_ground_truth"] == {"demo": "dense masks"}
    assert data.description["catalog_sha256"] and len(data.description["dataset_hash"]) == 64
    assert training_data(catalog).description["dataset_hash"] == data.description["dataset_hash"]
    dense = training_data(catalog, labels="ground_truth")
    assert dense.description["dataset_hash"] != data.description["dataset_hash"]


def test_evaluation_uses_dense_masks_or_held_out_points(catalog_path: Path) -> None:
    sets = {s.survey: s for s in evaluation_sets(load_catalog(catalog_path))}
    assert sets["demo"].ground_truth == "dense masks" and sets["demo"].split == "test"
    points = sets["demo-points"]
    assert points.ground_truth == "held-out points"
    sample = points.samples[0]
    mask = sample.mask()
    stored = read_points(load_catalog(catalog_path).storage.root, "demo-points")
    mine = stored[stored["image_id"] == sample.image_id]
    assert int((mask != 255).sum()) == len(mine) > 0  # the image's points, nothing else
    assert (mask[mine["row"], mine["column"]] == mine["class_index"]).all()


def test_cli_train_resume_predict_evaluate(catalog_path: Path, capsys) -> None:
    catalog = load_catalog(catalog_path)
    assert main(["train", str(catalog_path)]) == 0
    models = list((Path(catalog.storage.root) / "models").iterdir())
    assert len(models) == 1 and models[0].name.startswith("propagated-")
    best = models[0] / "best.pt"
    card = read_card(best)
    assert card["data"]["surveys"] == ["demo"] and card["data"]["labels"] == "propagated"
    assert card["classes"] == list(training_data(catalog).class_names)

    capsys.readouterr()
    assert main(["train", str(catalog_path)]) == 0  # a retry: nothing left to do
    assert "resumed after epoch 2" in capsys.readouterr().out

    assert (
        main(
            [
                "predict",
                str(catalog_path),
                "--model",
                str(best),
                "--survey",
                "demo",
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    store = MaskStore(catalog.storage.root)
    images = read_images(catalog.storage.root, "demo")
    for row in images.itertuples():
        mask, confidence = store.read("demo", row.image_id, kind="predicted")
        assert mask.shape == (row.height, row.width) and mask.max() < len(card["classes"])
        assert confidence.max() <= 100
    attrs = store.attrs("demo", images["image_id"][0], kind="predicted")
    assert attrs["method"] == "deeplabv3plus"
    # The predictions were normalised as the checkpoint records: [-1, 1] for efficientnet-lite0.
    assert attrs["parameters"]["normalisation"] == read_checkpoint(best)["normalisation"]
    assert attrs["parameters"]["normalisation"] == {"mean": [0.5] * 3, "std": [0.5] * 3}
    assert "demo: 6 predicted, 0 already there" in capsys.readouterr().out
    assert (
        main(
            [
                "predict",
                str(catalog_path),
                "--model",
                str(best),
                "--survey",
                "demo",
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    assert "0 predicted, 6 already there" in capsys.readouterr().out

    out = catalog_path.parent / "evaluation"
    assert (
        main(
            [
                "evaluate-model",
                str(catalog_path),
                "--model",
                str(best),
                "--out",
                str(out),
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "| demo | dense masks |" in printed and "| demo-points | held-out points |" in printed
    scores = json.loads((out / "demo-points" / "scores.json").read_text())
    assert scores["ground_truth"] == "held-out points" and 0 <= scores["miou"] <= 1
    assert (out / "demo" / "confusion.png").is_file()
