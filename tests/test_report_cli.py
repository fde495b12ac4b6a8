"""`plas cover` and `plas suggest-points` end to end on small files written in tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from plas.cli import main
from plas.images import write_png


def write_labelset(path: Path) -> Path:
    path.write_text("Name,Short Code\nCrustose coralline algae,CCA\nPorites,Porit\nSand,Sand\n")
    return path


def test_cli_cover_from_masks_and_points(tmp_path: Path) -> None:
    labelset = write_labelset(tmp_path / "labelset.csv")
    masks = tmp_path / "masks"
    first = np.zeros((20, 20), np.uint8)
    first[:, 10:] = 1  # half CCA, half Porites
    write_png(masks / "q1.png", first)
    write_png(masks / "q2.png", np.full((20, 20), 2, np.uint8))  # all sand
    (tmp_path / "points.csv").write_text(
        "Name,Row,Column,Label\n"
        "q1.jpg,1,1,CCA\nq1.jpg,2,15,Porit\nq1.jpg,3,16,Porit\nq1.jpg,4,17,Porit\n"
        "q2.jpg,5,5,Sand\nq2.jpg,6,6,Nonsense\n"
    )
    out = tmp_path / "cover"
    code = main([
        "cover", "--masks", str(masks), "--points", str(tmp_path / "points.csv"),
        "--labelset", str(labelset), "--survey", "lagoon", "--out", str(out),
    ])  # fmt: skip
    assert code == 1  # the unknown label is reported, the rest is still written
    per_image = pd.read_csv(out / "cover_per_image.csv").set_index(["image", "code"])
    assert per_image.loc[("q1", "Porit"), "mask_cover_percent"] == pytest.approx(50.0)
    assert per_image.loc[("q1", "Porit"), "point_cover_percent"] == pytest.approx(75.0)
    assert per_image.loc[("q2", "Sand"), "mask_cover_percent"] == pytest.approx(100.0)
    survey = pd.read_parquet(out / "cover_per_survey.parquet").set_index("code")
    assert survey.loc["Sand", "mask_cover_percent"] == pytest.approx(50.0)
    assert survey.loc["Sand", "points"] == 5
    assert (out / "cover_by_survey.png").stat().st_size > 1000


def test_cli_suggest_points_writes_coralnet_csv_away_from_points(tmp_path: Path) -> None:
    labelset = write_labelset(tmp_path / "labelset.csv")
    rows, cols = np.mgrid[:40, :56]
    image = np.zeros((40, 56, 3), np.uint8)
    image[:] = (40, 90, 160)
    image[(rows - 20) ** 2 + (cols - 18) ** 2 < 12**2] = (220, 180, 60)
    write_png(tmp_path / "images" / "tile.png", image)
    points = tmp_path / "points.csv"
    points.write_text(
        "Name,Row,Column,Label\ntile.png,20,18,Porit\ntile.png,5,50,Sand\ntile.png,35,3,Sand\n"
    )
    out = tmp_path / "suggested.csv"
    code = main([
        "suggest-points", "--images", str(tmp_path / "images"), "--points", str(points),
        "--labelset", str(labelset), "--n", "4", "--min-distance", "6", "--out", str(out),
        "--figures", str(tmp_path / "figures"),
    ])  # fmt: skip
    assert code == 0
    suggested = pd.read_csv(out, keep_default_na=False)
    assert list(suggested.columns) == ["Name", "Row", "Column", "Label"]
    assert (
        len(suggested) == 4
        and (suggested["Name"] == "tile.png").all()
        and (suggested["Label"] == "").all()
    )
    existing = np.array([[20, 18], [5, 50], [35, 3]])
    gaps = np.hypot(
        suggested["Row"].to_numpy()[:, None] - existing[:, 0],
        suggested["Column"].to_numpy()[:, None] - existing[:, 1],
    )
    assert gaps.min() >= 6
    agreement = pd.read_csv(tmp_path / "suggested_agreement.csv")
    assert agreement.loc[0, "full_agreement_fraction"] <= 1.0
    assert (tmp_path / "figures" / "tile_disagreement.png").exists()


def test_cli_cover_from_an_ingested_catalog_matches_the_files(tmp_path: Path) -> None:
    import yaml

    from plas.catalog import load_catalog
    from plas.ingest import ingest_survey
    from plas.labels.coralnet import points_by_image, read_point_csv
    from plas.labels.labelset import read_labelset
    from plas.labels.masks import read_index_mask
    from plas.report.cover import image_cover

    folder = tmp_path / "demo"
    survey = {
        "id": "demo", "demo": {"n_images": 3, "seed": 0}, "images": str(folder / "images"),
        "points": {"format": "coralnet", "path": str(folder / "points.csv")},
        "labelset": {"format": "coralnet", "path": str(folder / "labelset.csv")},
        "masks": {"format": "index_png", "path": str(folder / "masks")},
    }  # fmt: skip
    path = tmp_path / "catalog.yaml"
    path.write_text(
        yaml.safe_dump({"storage": {"root": str(tmp_path / "var")}, "surveys": [survey]})
    )
    ingest_survey(load_catalog(path), "demo")
    out = tmp_path / "cover"
    assert main(["cover", str(path), "--kind", "ground_truth", "--out", str(out)]) == 0
    stored = pd.read_parquet(out / "cover_per_image.parquet")

    labelset = read_labelset(folder / "labelset.csv")
    frame, _ = read_point_csv(folder / "points.csv", labelset)
    points = points_by_image(frame)
    masks = {
        name: read_index_mask(folder / "masks" / (Path(name).stem + ".png")) for name in points
    }
    expected = image_cover(masks, points, labelset, "demo")
    assert len(stored) == len(expected) == 3 * len(labelset)
    key = ["image", "class_index"]
    stored, expected = (
        stored.sort_values(key).reset_index(drop=True),
        expected.sort_values(key).reset_index(drop=True),
    )
    assert stored["image"].tolist() == expected["image"].tolist()
    np.testing.assert_allclose(stored["mask_cover_percent"], expected["mask_cover_percent"])
    np.testing.assert_allclose(stored["point_cover_percent"], expected["point_cover_percent"])
