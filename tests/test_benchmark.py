"""The benchmark on real EilatMixx tiles (downscaled small): table, plot and grid are written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from plas.baselines.registry import MethodRegistry
from plas.cli import main
from plas.config import EngineConfig, PropagationConfig
from plas.images import read_image
from plas.labels.labelset import read_labelset
from plas.labels.masks import read_index_mask, sample_points
from plas.report.benchmark import (
    BenchmarkData,
    downscale_pair,
    run_benchmark,
    table_markdown,
    write_benchmark,
)

SIDE = 160  # EilatMixx tiles are 1380x920; 160x107 keeps every method fast
# The engine at a few optimisation steps: this checks the benchmark's batch path, not accuracy.
QUICK_ENGINE = PropagationConfig(engine=EngineConfig(max_steps=3, num_superpixels=25))


def eilat_tiles(eilat_dir: Path, count: int = 3) -> BenchmarkData:
    names = sorted(p.name for p in (eilat_dir / "images").glob("*.png"))[:count]
    images, masks = [], []
    for name in names:
        image, mask = downscale_pair(
            read_image(eilat_dir / "images" / name),
            read_index_mask(eilat_dir / "labels" / name),
            SIDE,
        )
        images.append(image)
        masks.append(mask)
    return BenchmarkData(
        images, masks, names, read_labelset(eilat_dir / "legend.txt", "index_names")
    )


def test_downscale_keeps_labels_and_aspect(eilat_dir: Path) -> None:
    data = eilat_tiles(eilat_dir, 1)
    assert data.images[0].shape == (107, 160, 3) and data.masks[0].shape == (107, 160)
    original = read_index_mask(eilat_dir / "labels" / data.names[0])
    assert set(np.unique(data.masks[0])) <= set(np.unique(original))


def test_benchmark_writes_table_plot_and_grid(eilat_dir: Path, tmp_path: Path) -> None:
    data = eilat_tiles(eilat_dir)
    methods = ["nearest", "coralseg", "fast-multilevel", "feature-nn", "plas-single"]
    result = run_benchmark(
        data,
        methods=methods,
        points_per_image=[10, 50],
        grid_images=2,
        registry=MethodRegistry(propagation=QUICK_ENGINE),
    )
    table = result.table
    assert len(table) == len(methods) * 2
    assert set(table["method"]) == set(methods)
    assert (table["images"] == 3).all()
    for column in ("pa", "mpa", "miou"):
        assert table[column].between(0, 1).all()
    assert (table["seconds_per_image"] > 0).all()
    assert {f"iou_{code}" for code in data.labelset.codes} <= set(table.columns)
    # more points help every baseline on real tiles
    by = table.set_index(["method", "points_per_image"])["miou"]
    assert sum(by[(m, 50)] > by[(m, 10)] for m in methods[:4]) >= 3
    assert by[("fast-multilevel", 50)] > 0.2

    paths = {name: Path(uri) for name, uri in write_benchmark(result, tmp_path).items()}
    assert pd.read_parquet(paths["table_parquet"]).equals(table)
    markdown = paths["table_markdown"].read_text()
    assert markdown.count("\n") == len(table) + 2 and "| coralseg | 50 | 3 |" in markdown
    plot = Image.open(paths["plot"])
    grid = Image.open(paths["grid"])
    assert plot.size[0] > 300 and grid.size[0] > grid.size[1]  # 2 rows x (2 + 5) columns
    assert len(result.grid_rows) == 2 and set(result.grid_rows[0].predictions) == set(methods)
    assert len(result.grid_rows[0].points) == 50


def test_every_method_sees_the_same_points(eilat_dir: Path) -> None:
    data = eilat_tiles(eilat_dir, 2)
    first = run_benchmark(data, methods=["nearest"], points_per_image=[25], grid_images=1)
    second = run_benchmark(
        data, methods=["nearest", "coralseg"], points_per_image=[25], grid_images=1
    )
    assert first.table.loc[0, "miou"] == second.table.loc[0, "miou"]
    assert first.grid_rows[0].points == second.grid_rows[0].points
    # The benchmark draws what `plas sample-points --seed 0` draws from the same mask.
    assert first.grid_rows[0].points == sample_points(data.masks[0], 25, 0)


def test_benchmark_refuses_unknown_methods_and_mismatched_data(eilat_dir: Path) -> None:
    data = eilat_tiles(eilat_dir, 1)
    with pytest.raises(ValueError, match="known methods"):
        run_benchmark(data, methods=["magic"])
    with pytest.raises(ValueError, match="differ in size"):
        BenchmarkData([data.images[0]], [data.masks[0][:50]], ["x"], data.labelset)
    assert "PA" in table_markdown(
        run_benchmark(data, methods=["nearest"], points_per_image=[5]).table, data.labelset
    )


def test_cli_benchmark_on_folders(eilat_dir: Path, tmp_path: Path, capsys) -> None:
    code = main([
        "benchmark", "--images", str(eilat_dir / "images"), "--masks", str(eilat_dir / "labels"),
        "--labelset", str(eilat_dir / "legend.txt"), "--methods", "nearest,fast-multilevel",
        "--points", "10,25", "--limit", "2", "--max-side", "120", "--grid-images", "2",
        "--out", str(tmp_path),
    ])  # fmt: skip
    assert code == 0
    table = pd.read_parquet(tmp_path / "benchmark.parquet")
    assert len(table) == 4 and (table["images"] == 2).all()
    assert (tmp_path / "grid.png").exists() and (tmp_path / "miou_vs_points.png").exists()
    assert "fast-multilevel" in capsys.readouterr().out


def test_cli_benchmark_on_a_catalog_demo_survey(tmp_path: Path) -> None:
    import yaml

    folder = tmp_path / "demo"
    survey = {
        "id": "demo", "demo": {"n_images": 2, "seed": 0}, "images": str(folder / "images"),
        "points": {"format": "coralnet", "path": str(folder / "points.csv")},
        "labelset": {"format": "coralnet", "path": str(folder / "labelset.csv")},
        "masks": {"format": "index_png", "path": str(folder / "masks")},
    }  # fmt: skip
    catalog = tmp_path / "catalog.yaml"
    catalog.write_text(
        yaml.safe_dump({"storage": {"root": str(tmp_path / "var")}, "surveys": [survey]})
    )
    out = tmp_path / "bench"
    assert main(["benchmark", str(catalog), "--methods", "nearest", "--points", "20", "--max-side", "96",
                 "--out", str(out)]) == 0  # fmt: skip
    table = pd.read_parquet(out / "benchmark.parquet")
    assert table.loc[0, "images"] == 2 and table.loc[0, "miou"] > 0.2
