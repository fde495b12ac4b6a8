"""Catalogue schema: validation messages, path resolution, label rules and split rules."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from plas.catalog import (
    CatalogError,
    SplitRule,
    assign_splits,
    effective_labelset,
    index_remap,
    label_map,
    load_catalog,
    load_labelset,
)
from plas.config import PropagationConfig, TrainConfig

REPO_CATALOG = Path(__file__).resolve().parents[1] / "catalog.yaml"


def write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "catalog.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def minimal(**survey) -> dict:
    return {
        "surveys": [
            {
                "id": "s1",
                "images": "imgs",
                "labelset": {"format": "list", "labels": ["Porit", "CCA", "Off"]},
                **survey,
            }
        ]
    }


def test_repo_catalog_is_valid_and_documented():
    catalog = load_catalog(REPO_CATALOG)
    assert catalog.surveys[0].demo is not None
    assert catalog.storage.root == str(REPO_CATALOG.parent / "var")
    assert catalog.surveys[0].folder == REPO_CATALOG.parent / "var" / "demo"
    assert REPO_CATALOG.read_text().count("#") > 30  # a commented example for people


def test_defaults_and_relative_paths(tmp_path):
    catalog = load_catalog(write(tmp_path, minimal(points={"format": "coralnet", "path": "p.csv"})))
    survey = catalog.survey("s1")
    assert survey.images == str(tmp_path / "imgs")
    assert survey.points.path == str(tmp_path / "p.csv")
    assert catalog.storage.root == str(tmp_path / "var")
    assert catalog.propagation == PropagationConfig()
    assert catalog.training == TrainConfig()
    assert catalog.compute.batch_size == 4 and catalog.compute.scheduler_address is None
    assert catalog.source_file == tmp_path / "catalog.yaml"
    url = load_catalog(write(tmp_path, {**minimal(), "storage": {"root": "s3://bucket/plas"}}))
    assert url.storage.root == "s3://bucket/plas"


def test_error_names_file_key_and_expectation(tmp_path):
    path = write(tmp_path, minimal(points={"format": "excel", "path": "p.xlsx"}))
    with pytest.raises(CatalogError) as error:
        load_catalog(path)
    message = str(error.value)
    assert str(path) in message
    assert "surveys[s1].points.format" in message
    assert "'coralnet', 'mlc' or 'csv'" in message and "excel" in message


def test_unknown_key_and_bad_values_rejected(tmp_path):
    with pytest.raises(CatalogError, match=r"surveys\[s1\]\.imagez.*Extra inputs"):
        load_catalog(write(tmp_path, minimal(imagez="x")))
    with pytest.raises(CatalogError, match=r"propagation\.engine\.num_superpixels"):
        load_catalog(
            write(tmp_path, {**minimal(), "propagation": {"engine": {"num_superpixels": 0}}})
        )
    with pytest.raises(CatalogError, match="sample_points needs masks"):
        load_catalog(write(tmp_path, minimal(sample_points={"n": 10})))
    with pytest.raises(CatalogError, match="unknown surveys"):
        load_catalog(write(tmp_path, {**minimal(), "dataset": {"train": ["nope"]}}))
    with pytest.raises(CatalogError, match="sum to 1"):
        load_catalog(
            write(tmp_path, {**minimal(), "dataset": {"split": {"fractions": {"train": 0.5}}}})
        )
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("surveys: [\n")
    with pytest.raises(CatalogError, match="not valid YAML"):
        load_catalog(bad_yaml)
    with pytest.raises(CatalogError, match="no such catalog"):
        load_catalog(tmp_path / "missing.yaml")


def test_label_rules_merge_exclude_fallback(tmp_path):
    catalog = load_catalog(
        write(
            tmp_path,
            minimal(labels={"exclude": ["Off"], "merge": {"CCA": "Porit"}, "fallback": "Porit"}),
        )
    )
    survey = catalog.survey("s1")
    original = load_labelset(survey)
    effective = effective_labelset(survey, original)
    assert effective.codes == ("Porit",)
    assert label_map(survey) == {"Off": None, "CCA": "Porit"}
    assert index_remap(original, effective, survey)[:4].tolist() == [0, 0, 255, 255]
    assert catalog.propagation_for("s1", effective).engine.fallback_class == 0
    typo = load_catalog(write(tmp_path, minimal(labels={"exclude": ["Of"]})))
    with pytest.raises(CatalogError, match="'Of'"):
        effective_labelset(typo.survey("s1"))


def test_split_by_source_photo_keeps_tiles_together(tmp_path, eilat_dir):
    catalog = load_catalog(write(tmp_path, minimal(source_photo={"prefix": 10})))
    survey = catalog.survey("s1")
    names = sorted(p.name for p in (eilat_dir / "images").glob("*.png"))
    images = pd.DataFrame(
        {"survey": "s1", "name": names, "source_photo": [survey.source_photo_of(n) for n in names]}
    )
    assert images["source_photo"].nunique() == 12
    rule = SplitRule(fractions={"train": 0.7, "validation": 0.15, "test": 0.15}, seed=0)
    splits = assign_splits(images, rule)
    per_photo = splits.groupby(images["source_photo"]).nunique()
    assert (per_photo == 1).all()  # never split by tile
    assert splits.groupby(images["source_photo"]).first().value_counts().to_dict() == {
        "train": 8, "validation": 2, "test": 2
    }  # fmt: skip
    shuffled = images.sample(frac=1.0, random_state=3)
    assert assign_splits(shuffled, rule).sort_index().equals(splits)  # order does not matter
    assert not assign_splits(images, SplitRule(seed=1)).equals(splits)
    by_site = assign_splits(images.assign(site=None), SplitRule(by="site"))
    assert by_site.nunique() == 1  # one site (the survey): one split


def test_source_photo_regex(tmp_path):
    catalog = load_catalog(write(tmp_path, minimal(source_photo={"pattern": r"^(.+)_t\d+$"})))
    assert catalog.survey("s1").source_photo_of("reefA_t03.png") == "reefA"
    with pytest.raises(CatalogError, match="exactly one"):
        load_catalog(write(tmp_path, minimal(source_photo={})))


def test_repo_catalog_runs_as_is(tmp_path):
    from plas.ingest import ingest_survey
    from plas.store.parquet import read_images, read_points

    shutil.copy(REPO_CATALOG, tmp_path / "catalog.yaml")
    catalog = load_catalog(tmp_path / "catalog.yaml")
    report = ingest_survey(catalog, "demo")
    n_images = catalog.survey("demo").demo.n_images
    assert report.images_added == n_images and report.rejected == 0
    assert report.masks_added == n_images
    assert len(read_images(catalog.storage.root, "demo")) == n_images
    assert len(read_points(catalog.storage.root, "demo")) == report.points_added > 0
    assert (tmp_path / "var" / "demo" / "images").is_dir()
    assert np.all(read_points(catalog.storage.root, "demo")["class_index"] < 5)
