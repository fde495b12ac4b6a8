"""The Stage One CLI end to end, in-process, on small real EilatMixx tiles.

sample-points -> propagate -> evaluate -> colorize, plus skip-existing, --overwrite and bad inputs
(a corrupt image, malformed CSV rows) that are reported while the good images still get masks.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from PIL import Image

from plas import propagate
from plas.cli import main
from plas.config import EngineConfig, PropagationConfig
from plas.engine.features import build_encoder
from plas.images import read_image
from plas.labels.coralnet import points_by_image, read_point_csv
from plas.labels.labelset import read_labelset
from plas.labels.masks import read_index_mask
from plas.report.overlay import palette_for

TILES = ("1v6kubz3rj00.png", "LFT_0178.JPG01.png")
SIZE = (138, 92)  # a tenth of the 1380x920 tiles: small enough for CI, still real content
POINTS_PER_IMAGE = 60


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def survey(eilat_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """images/, masks/ (downscaled real tiles), labelset.txt and points.csv via sample-points."""
    root = tmp_path_factory.mktemp("survey")
    (root / "images").mkdir()
    (root / "masks").mkdir()
    for name in TILES:
        image = Image.open(eilat_dir / "images" / name).convert("RGB")
        image.resize(SIZE, Image.Resampling.BOX).save(root / "images" / name)
        mask = Image.open(eilat_dir / "labels" / name)
        mask.resize(SIZE, Image.Resampling.NEAREST).save(root / "masks" / name)
    (root / "labelset.txt").write_text((eilat_dir / "legend.txt").read_text())
    code = main(
        [
            "sample-points",
            "--masks", str(root / "masks"),
            "--labelset", str(root / "labelset.txt"),
            "--n", str(POINTS_PER_IMAGE),
            "--seed", "0",
            "--out", str(root / "points.csv"),
        ]
    )  # fmt: skip
    assert code == 0
    return root


def propagate_args(survey: Path, images: Path, points: Path, out: Path, *extra: str) -> list[str]:
    return [
        "propagate",
        "--images", str(images),
        "--points", str(points),
        "--labelset", str(survey / "labelset.txt"),
        "--out", str(out),
        "--batch", "2",
        *extra,
    ]  # fmt: skip


def read_csv_rows(path: Path) -> list[list[str]]:
    with path.open(newline="") as handle:
        return list(csv.reader(handle))


def test_sample_points_is_coralnet_format_on_labelled_pixels(survey: Path) -> None:
    rows = read_csv_rows(survey / "points.csv")
    assert rows[0] == ["Name", "Row", "Column", "Label"]
    labelset = read_labelset(survey / "labelset.txt", "index_names")
    body = rows[1:]
    assert {row[0] for row in body} == set(TILES)
    for name in TILES:
        mine = [row for row in body if row[0] == name]
        assert len(mine) == POINTS_PER_IMAGE
        mask = read_index_mask(survey / "masks" / name)
        for _, row, column, label in mine:
            assert mask[int(row), int(column)] == labelset.index_of(label)


def test_sample_points_is_deterministic_per_seed(survey: Path, tmp_path: Path) -> None:
    def sample(seed: int, out: Path) -> bytes:
        args = ["sample-points", "--masks", str(survey / "masks"), "--labelset",
                str(survey / "labelset.txt"), "--n", str(POINTS_PER_IMAGE), "--seed", str(seed),
                "--out", str(out)]  # fmt: skip
        assert main(args) == 0
        return out.read_bytes()

    assert sample(0, tmp_path / "again.csv") == (survey / "points.csv").read_bytes()
    assert sample(1, tmp_path / "other.csv") != (survey / "points.csv").read_bytes()
    # Each mask has its own seed (from its pixels), so two masks never share a sample pattern.
    points = pd.read_csv(survey / "points.csv")
    first, second = (points[points["Name"] == t][["Row", "Column"]].to_numpy() for t in TILES)
    assert len(first) == len(second) == POINTS_PER_IMAGE and not np.array_equal(first, second)


def test_sample_points_draws_what_ingest_draws_from_the_same_masks(survey: Path, tmp_path: Path):
    from plas.catalog import load_catalog
    from plas.ingest import ingest_survey
    from plas.store.parquet import read_images, read_points

    catalog_path = tmp_path / "catalog.yaml"
    catalog_path.write_text(
        f"storage: {{root: {tmp_path / 'var'}}}\n"
        "surveys:\n"
        "  - id: tiles\n"
        f"    images: {survey / 'images'}\n"
        f"    masks: {{format: index_png, path: {survey / 'masks'}}}\n"
        f"    sample_points: {{n: {POINTS_PER_IMAGE}, seed: 0}}\n"
        f"    labelset: {{format: index_names, path: {survey / 'labelset.txt'}}}\n"
    )
    catalog = load_catalog(catalog_path)
    ingest_survey(catalog, "tiles")
    names = read_images(catalog.storage.root, "tiles").set_index("image_id")["name"]
    ingested = read_points(catalog.storage.root, "tiles")
    sampled = pd.read_csv(survey / "points.csv")
    image = ingested["image_id"].map(names)
    as_rows = sorted(zip(image, ingested["row"], ingested["column"], strict=True))
    assert as_rows == sorted(zip(sampled["Name"], sampled["Row"], sampled["Column"], strict=True))


def test_propagate_writes_masks_skips_existing_and_overwrites(
    survey: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "masks"
    colour = tmp_path / "colour"
    args = propagate_args(survey, survey / "images", survey / "points.csv", out)
    assert main([*args, "--color-out", str(colour)]) == 0
    for name in TILES:
        mask = read_index_mask(out / name)
        assert mask.shape == (SIZE[1], SIZE[0])
        assert set(np.unique(mask)) <= set(range(10)) | {255}
        # Propagation labels most of the image, and most point pixels keep their class.
        assert (mask != 255).mean() > 0.9
        stem = Path(name).stem
        assert (colour / f"{stem}_colour.png").is_file()
        overlay = np.asarray(Image.open(colour / f"{stem}_overlay.png"))
        assert overlay.shape[0] == SIZE[1] and overlay.shape[1] > 3 * SIZE[0]
    rows = read_csv_rows(survey / "points.csv")[1:]
    labelset = read_labelset(survey / "labelset.txt", "index_names")
    hits = [
        read_index_mask(out / name)[int(r), int(c)] == labelset.index_of(label)
        for name, r, c, label in rows
    ]
    assert np.mean(hits) > 0.8

    # A sentinel mask stands for "already done": without --overwrite it must stay untouched.
    sentinel = np.full((SIZE[1], SIZE[0]), 7, np.uint8)
    Image.fromarray(sentinel).save(out / TILES[0])
    capsys.readouterr()
    assert main(args) == 0
    assert "2 existing skipped" in capsys.readouterr().err
    assert np.array_equal(read_index_mask(out / TILES[0]), sentinel)

    assert main([*args, "--overwrite", "--single"]) == 0
    assert not np.array_equal(read_index_mask(out / TILES[0]), sentinel)


def test_propagate_reports_bad_inputs_and_still_does_the_good_images(
    survey: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for name in TILES:
        (images / name).write_bytes((survey / "images" / name).read_bytes())
    (images / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a PNG body")
    lines = (survey / "points.csv").read_text().splitlines()
    first_bad_line = len(lines) + 1
    lines += [
        "corrupt.png,10,10,Acropora",
        f"{TILES[0]},abc,5,Acropora",  # non-numeric row
        f"{TILES[0]},5,5,Seaweed",  # not in the label set
        f"{TILES[1]},5000,5,Acropora",  # outside the 138x92 image
    ]
    points = tmp_path / "points.csv"
    points.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"

    assert main(propagate_args(survey, images, points, out, "--single")) == 1
    err = capsys.readouterr().err
    assert "corrupt.png" in err and "not a readable image" in err
    assert f"row {first_bad_line + 1}: non-numeric coordinate" in err
    assert f"row {first_bad_line + 2}: unknown label 'Seaweed'" in err
    assert f"row {first_bad_line + 3}: coordinate out of image" in err
    assert sorted(path.name for path in out.glob("*.png")) == sorted(TILES)


def test_propagate_refuses_an_unknown_labelset_suffix(
    survey: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    odd = tmp_path / "labels.list"
    odd.write_text((survey / "labelset.txt").read_text())
    args = propagate_args(survey, survey / "images", survey / "points.csv", tmp_path / "out")
    args[args.index("--labelset") + 1] = str(odd)
    assert main(args) == 2
    assert "--labelset-format" in capsys.readouterr().err
    assert main([*args, "--labelset-format", "index_names", "--single"]) == 0


def test_propagate_uses_the_weights_file_like_the_library_does(
    survey: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = tmp_path / "encoder.pt"
    torch.save(build_encoder(EngineConfig(seed=5)).state_dict(), weights)
    out = tmp_path / "out"
    args = propagate_args(survey, survey / "images", survey / "points.csv", out)
    assert main([*args, "--single", "--weights", str(weights), "--max-side", "100"]) == 0

    labelset = read_labelset(survey / "labelset.txt", "index_names")
    table, _ = read_point_csv(survey / "points.csv", labelset)
    points = points_by_image(table)
    config = PropagationConfig(engine=EngineConfig(weights=weights, max_side=100), ensemble=False)
    default = PropagationConfig(engine=EngineConfig(max_side=100), ensemble=False)
    images = [read_image(survey / "images" / name) for name in TILES]
    # One engine call for both tiles, as the command makes: with these weights the bf16 encoder's
    # output on a batch of two differs slightly from one image alone (an engine matter).
    expected = propagate(images, [points[name] for name in TILES], config, batch_size=len(TILES))
    for name, result in zip(TILES, expected, strict=True):
        assert np.array_equal(read_index_mask(out / name), result.mask)
    assert not np.array_equal(result.mask, propagate(images[-1], points[TILES[-1]], default).mask)

    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    broken = [*args, "--overwrite", "--weights", str(tmp_path / "broken.pt")]
    assert main(broken) == 2
    assert "broken.pt" in capsys.readouterr().err


def test_propagate_with_the_survey_rule_matches_the_library(survey: Path, tmp_path: Path) -> None:
    """--unlabelled-rule survey fits one classifier on every image's points first, as the
    library's fit_jobs_classifier does, and gives the library's masks."""
    from plas.engine.survey import fit_survey_classifier, point_features

    out = tmp_path / "out"
    args = propagate_args(survey, survey / "images", survey / "points.csv", out)
    assert main([*args, "--single", "--max-side", "100", "--unlabelled-rule", "survey"]) == 0

    labelset = read_labelset(survey / "labelset.txt", "index_names")
    table, _ = read_point_csv(survey / "points.csv", labelset)
    points = points_by_image(table)
    engine = EngineConfig(max_side=100, unlabelled_rule="survey")
    config = PropagationConfig(engine=engine, ensemble=False)
    images = [read_image(survey / "images" / name) for name in TILES]
    encoder = build_encoder(engine)
    features, classes = point_features(images, [points[n] for n in TILES], engine, encoder)
    classifier = fit_survey_classifier(features, classes, len(labelset))
    # One engine call for both tiles, as the command's --batch 2 makes (see the test above).
    expected = propagate(
        images, [points[n] for n in TILES], config, batch_size=2, survey_classifier=classifier
    )
    for name, result in zip(TILES, expected, strict=True):
        assert np.array_equal(read_index_mask(out / name), result.mask)


def write_mask(path: Path, values: list[list[int]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.array(values, np.uint8)).save(path)


def test_evaluate_prints_pooled_scores(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Two images pooled: class 0 has 3 pixels (2 right), class 1 has 3 (all right),
    # class 2 has 1 pixel never predicted (IoU 0, kept in the mean), one ignored pixel.
    write_mask(tmp_path / "gt" / "a.png", [[0, 0, 1, 255]])
    write_mask(tmp_path / "pred" / "a.png", [[0, 1, 1, 2]])
    write_mask(tmp_path / "gt" / "b.png", [[0, 1, 1, 2]])
    write_mask(tmp_path / "pred" / "b.png", [[0, 1, 1, 1]])
    args = ["evaluate", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]
    assert main(args) == 0
    printed = capsys.readouterr().out
    values = dict(line.split()[:2] for line in printed.splitlines()[:4])
    # PA = 5/7; recall 2/3, 1, 0; IoU 0: 2/3, 1: 3/5, 2: 0/1.
    assert float(values["PA"]) == pytest.approx(100 * 5 / 7, abs=0.01)
    assert float(values["mPA"]) == pytest.approx(100 * (2 / 3 + 1) / 3, abs=0.01)
    assert float(values["mIoU"]) == pytest.approx(100 * (2 / 3 + 3 / 5) / 3, abs=0.01)
    per_class = [line.split() for line in printed.splitlines()[6:]]
    assert [row[0] for row in per_class] == ["0", "1", "2"]
    assert float(per_class[2][1]) == 0.0


def test_evaluate_lists_missing_predictions(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for name in ("a.png", "b.png", "c.png"):
        write_mask(tmp_path / "gt" / name, [[0, 1]])
    write_mask(tmp_path / "pred" / "b.png", [[0, 1]])
    args = ["evaluate", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]
    assert main(args) != 0
    captured = capsys.readouterr()
    assert "a.png, c.png" in captured.err
    assert "mIoU" not in captured.out


def test_evaluate_names_classes_from_the_labelset(
    survey: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["evaluate", "--pred", str(survey / "masks"), "--gt", str(survey / "masks"),
            "--labelset", str(survey / "labelset.txt")]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "mIoU    100.00" in printed
    assert "Acropora" in printed


def test_colorize_writes_colour_masks_and_overlays(survey: Path, tmp_path: Path) -> None:
    out = tmp_path / "colour"
    args = ["colorize", "--masks", str(survey / "masks"), "--labelset",
            str(survey / "labelset.txt"), "--out", str(out), "--images", str(survey / "images"),
            "--points", str(survey / "points.csv")]  # fmt: skip
    assert main(args) == 0
    palette = palette_for(read_labelset(survey / "labelset.txt", "index_names"))
    for name in TILES:
        stem = Path(name).stem
        mask = read_index_mask(survey / "masks" / name)
        colour = np.asarray(Image.open(out / f"{stem}_colour.png").convert("RGB"))
        assert np.array_equal(colour, palette[mask])
        overlay = np.asarray(Image.open(out / f"{stem}_overlay.png").convert("RGB"))
        assert overlay.shape == (SIZE[1], 3 * SIZE[0] + 2 * 4, 3)  # image | points | mask
        image = np.asarray(Image.open(survey / "images" / name))
        assert np.array_equal(overlay[:, : SIZE[0]], image)
