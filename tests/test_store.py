"""Zarr mask store and Parquet catalogues: layout, attributes, concurrency and crash safety."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr
from distributed import Client, LocalCluster
from PIL import Image

from plas.config import PropagationConfig
from plas.labels.labelset import LabelSet
from plas.report.export import export_masks
from plas.store import parquet
from plas.store.masks import MaskStore, MaskToWrite
from plas.version import code_version

LABELS = LabelSet.from_codes(["Sand", "Porit", "CCA"])


def random_mask(seed: int, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    mask = rng.integers(0, 3, shape, dtype=np.uint8)
    mask[rng.random(shape) < 0.05] = 255
    return mask, rng.integers(1, 4, shape, dtype=np.uint8)


def image_id(seed: int) -> str:
    return f"{seed:064x}"


def test_write_read_layout_and_attributes(tmp_path):
    store = MaskStore(tmp_path)
    mask, agreement = random_mask(0, (30, 50))
    attrs = {"method": "plas-ensemble", "parameters": PropagationConfig(), "labelset": LABELS}
    location = store.write("reef", image_id(0), mask, agreement, attrs)
    assert location == f"propagated/reef/{image_id(0)}"
    got_mask, got_agreement = store.read("reef", image_id(0))
    assert np.array_equal(got_mask, mask) and np.array_equal(got_agreement, agreement)
    assert store.has("reef", image_id(0)) and not store.has("reef", image_id(0), kind="predicted")

    group = zarr.open_group(str(tmp_path / "masks.zarr"), mode="r")
    node = group[location]
    assert node.attrs["complete"] is True
    assert node.attrs["code_version"] == code_version()
    assert node.attrs["labelset"]["codes"] == ["Sand", "Porit", "CCA"]
    assert node.attrs["parameters"]["engine"]["num_superpixels"] == 100
    assert node.attrs["method"] == "plas-ensemble" and "written_at" in node.attrs
    assert isinstance(node, zarr.Array) and node.attrs["bands"] == ["mask", "agreement"]
    assert node.metadata.dimension_names == ("band", "y", "x")
    assert node.chunks == (2, 30, 50)  # one image = one chunk
    assert group.attrs["plas_layout"] == "2"
    assert group["propagated/reef"].attrs["labelset"]["names"] == list(LABELS.names)

    index = store.index()
    assert index[["image_id", "location", "height", "width", "kind", "survey"]].values.tolist() == [
        [image_id(0), location, 30, 50, "propagated", "reef"]
    ]
    store.write("reef", image_id(0), mask, agreement, attrs)  # idempotent
    assert len(store.index()) == 1
    with pytest.raises(KeyError, match="no complete"):
        store.read("reef", image_id(9))
    with pytest.raises(ValueError, match="safe store name"):
        store.write("../x", image_id(0), mask, agreement, {})


def test_half_written_mask_is_never_read(tmp_path):
    store = MaskStore(tmp_path)
    mask, agreement = random_mask(1, (8, 8))
    store.write("reef", image_id(1), mask, agreement, {})
    group = zarr.open_group(str(tmp_path / "masks.zarr"), mode="a")[
        f"propagated/reef/{image_id(1)}"
    ]
    group.update_attributes({"complete": False})  # what a crash between the two steps leaves
    assert not store.has("reef", image_id(1))
    with pytest.raises(KeyError):
        store.read("reef", image_id(1))
    store.write("reef", image_id(1), mask, agreement, {})  # a retry repairs it
    assert store.has("reef", image_id(1))


def test_rewrites_replace_or_drop_the_agreement_and_pairs_skip_incomplete_masks(tmp_path):
    store = MaskStore(tmp_path)
    mask, agreement = random_mask(2, (12, 16))
    store.write("reef", image_id(2), mask, agreement, {})
    assert store.read("reef", image_id(2), agreement=False)[1] is None
    store.write("reef", image_id(2), mask, None, {})  # a rewrite without agreement drops it
    assert store.read("reef", image_id(2))[1] is None
    stored = zarr.open_group(str(tmp_path / "masks.zarr"))[f"propagated/reef/{image_id(2)}"]
    assert stored.shape == (1, 12, 16) and stored.attrs["bands"] == ["mask"]
    other, _ = random_mask(3, (12, 16))
    store.write("reef", image_id(2), other, agreement, {})
    got, got_agreement = store.read("reef", image_id(2))
    assert np.array_equal(got, other) and np.array_equal(got_agreement, agreement)

    truth, _ = random_mask(4, (12, 16))
    for seed in (2, 3):
        store.write("reef", image_id(seed), truth, None, {}, kind="ground_truth")
    # image 3 has ground truth only, image 5 nothing: only image 2 is a pair.
    pairs = list(store.scored_pairs("reef", [image_id(s) for s in (2, 3, 5)]))
    assert len(pairs) == 1
    assert np.array_equal(pairs[0][0], other) and np.array_equal(pairs[0][1], truth)


def test_layout_1_masks_are_read_and_a_rewrite_replaces_them(tmp_path):
    """Stores written before layout 2 held a group per image with ``mask`` and ``agreement``
    arrays: they stay readable, and rewriting such an image leaves a layout 2 array."""
    mask, agreement = random_mask(5, (10, 14))
    root = zarr.open_group(str(tmp_path / "masks.zarr"), mode="a", use_consolidated=False)
    root.update_attributes({"plas_layout": "1"})
    for seed, arrays in ((5, {"mask": mask, "agreement": agreement}), (6, {"mask": mask})):
        legacy = root.create_group(f"propagated/reef/{image_id(seed)}")
        for name, data in arrays.items():
            legacy.create_array(name, data=data, chunks=data.shape, dimension_names=("y", "x"))
        legacy.update_attributes({"complete": True, "has_agreement": len(arrays) == 2})
    store = MaskStore(tmp_path)
    got_mask, got_agreement = store.read("reef", image_id(5))
    assert np.array_equal(got_mask, mask) and np.array_equal(got_agreement, agreement)
    assert store.read("reef", image_id(6))[1] is None
    assert store.has("reef", image_id(5)) and store.attrs("reef", image_id(5))["complete"]

    other, _ = random_mask(6, (10, 14))
    store.write("reef", image_id(5), other, agreement, {})
    assert isinstance(store.group[f"propagated/reef/{image_id(5)}"], zarr.Array)
    got_mask, got_agreement = store.read("reef", image_id(5))
    assert np.array_equal(got_mask, other) and np.array_equal(got_agreement, agreement)


def _write_one(root: str, seed: int) -> str:
    mask, agreement = random_mask(seed, (40 + seed % 5 * 7, 60 + seed % 3 * 11))
    return MaskStore(root).write(
        "reef", image_id(seed), mask, agreement, {"method": "test", "labelset": LABELS}
    )


def test_many_worker_processes_write_at_once(tmp_path):
    root = str(tmp_path)
    seeds = list(range(24))
    with (
        LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0"
        ) as cluster,
        Client(cluster) as client,
    ):
        locations = client.gather(client.map(_write_one, [root] * len(seeds), seeds))
        pids = set(client.run(lambda: __import__("os").getpid()).values())
    assert len(set(locations)) == 24 and len(pids) == 2
    store = MaskStore(root)
    store.compact_index()
    for seed in seeds:
        expected_mask, expected_agreement = random_mask(
            seed, (40 + seed % 5 * 7, 60 + seed % 3 * 11)
        )
        mask, agreement = store.read("reef", image_id(seed))
        assert np.array_equal(mask, expected_mask) and np.array_equal(agreement, expected_agreement)
    index = store.index(survey="reef")
    assert sorted(index["image_id"]) == [image_id(s) for s in seeds]
    files = list(
        (tmp_path / "catalog" / "mask_index" / "kind=propagated" / "survey=reef").iterdir()
    )
    assert len(files) == 1  # compacted
    root_metadata = json.loads((tmp_path / "masks.zarr" / "zarr.json").read_text())
    assert "consolidated_metadata" not in root_metadata  # every writer would parse it
    reopened = zarr.open_group(str(tmp_path / "masks.zarr"), mode="r", use_consolidated=False)
    assert reopened[f"propagated/reef/{image_id(3)}"].shape == (2, 61, 60)


def test_prepare_drops_consolidated_metadata_an_older_version_left(tmp_path):
    """Stores written before the consolidated metadata was dropped carry it in the root's
    zarr.json, where it made every write parse the whole store's metadata."""
    import warnings

    store = MaskStore(tmp_path)
    mask, agreement = random_mask(0, (20, 30))
    store.write("reef", image_id(0), mask, agreement)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        zarr.consolidate_metadata(store.zarr_uri)
    root_json = tmp_path / "masks.zarr" / "zarr.json"
    assert "consolidated_metadata" in json.loads(root_json.read_text())
    MaskStore(tmp_path).prepare("reef", None)
    assert "consolidated_metadata" not in json.loads(root_json.read_text())
    assert np.array_equal(MaskStore(tmp_path).read("reef", image_id(0))[0], mask)


def test_export_and_import_round_trip(tmp_path, suim_dir):
    import yaml

    from plas.catalog import MasksSource, load_catalog
    from plas.ingest import import_masks, ingest_survey

    palette = [[0, 0, 0], [0, 0, 255], [0, 255, 0], [0, 255, 255],
               [255, 0, 0], [255, 0, 255], [255, 255, 0], [255, 255, 255]]  # fmt: skip
    labels = ["BW", "HD", "PF", "WR", "RO", "RI", "FV", "SR"]
    survey = {
        "id": "suim",
        "images": str(suim_dir / "images"),
        "labelset": {
            "format": "list",
            "labels": [{"code": c, "colour": p} for c, p in zip(labels, palette)],
        },
    }
    path = tmp_path / "catalog.yaml"
    path.write_text(
        yaml.safe_dump({"storage": {"root": str(tmp_path / "var")}, "surveys": [survey]})
    )
    catalog = load_catalog(path)
    ingest_survey(catalog, "suim")
    stored, rejected = import_masks(
        catalog,
        "suim",
        MasksSource(format="colour", path=str(suim_dir / "masks")),
        kind="propagated",
    )
    assert (stored, rejected) == (8, [])
    out = tmp_path / "export"
    assert export_masks(catalog.storage.root, "suim", out) == 8
    index_png = np.asarray(Image.open(out / "index" / "d_r_47_.png"))
    colour_png = np.asarray(Image.open(out / "colour" / "d_r_47_.png"))
    assert index_png.shape == (448, 480) and colour_png.shape == (448, 480, 3)
    assert np.array_equal(colour_png, np.asarray(palette, np.uint8)[index_png])
    from plas.cli import main as plas_main

    command = ["import-masks", str(path), "--survey", "suim", "--masks", str(out / "index")]
    assert plas_main([*command, "--format", "index_png", "--kind", "ground_truth"]) == 0
    cli_out = tmp_path / "cli-export"
    command = ["export-masks", str(path), "--survey", "suim", "--kind", "ground_truth"]
    assert plas_main([*command, "--out", str(cli_out)]) == 0
    assert len(list((cli_out / "colour").glob("*.png"))) == 8
    images = parquet.read_images(catalog.storage.root, "suim")
    store = MaskStore(catalog.storage.root)
    one = images[images["name"] == "d_r_47_.jpg"]["image_id"].iloc[0]
    assert np.array_equal(store.read("suim", one, kind="ground_truth")[0], index_png)


def test_parquet_schema_version_and_dictionary_codes(tmp_path):
    frame = pd.DataFrame(
        {
            "image_id": ["a", "a"],
            "row": [1, 2],
            "column": [3, 4],
            "label_code": ["Porit", "CCA"],
            "class_index": [1, 2],
            "annotator": [None, "x"],
            "date": [None, None],
            "origin": ["annotated", "annotated"],
        }
    )
    written = parquet.write_part(tmp_path, "points", "reef", frame)
    assert "/catalog/points/survey=reef/part-" in written
    schema = pq.read_schema(written)
    assert schema.metadata[b"plas.schema_version"] == parquet.SCHEMA_VERSION.encode()
    assert str(schema.field("label_code").type).startswith("dictionary")
    back = parquet.read_points(tmp_path)
    assert back["survey"].tolist() == ["reef", "reef"]
    assert back["annotator"].tolist() == [None, "x"]
    assert parquet.read_points(tmp_path, "other").empty
    assert not list(Path(tmp_path).rglob(".tmp-*"))


def test_read_table_keeps_only_the_named_images_and_columns(tmp_path):
    """What the run report reads: the points of a few images, not the survey's whole table."""
    frame = pd.DataFrame(
        {
            "image_id": ["a", "b", "c", "b"],
            "row": [1, 2, 3, 4],
            "column": [5, 6, 7, 8],
            "label_code": ["Porit", "CCA", "Porit", "Sand"],
            "class_index": [1, 2, 1, 3],
            "annotator": [None] * 4,
            "date": [None] * 4,
            "origin": ["annotated"] * 4,
        }
    )
    parquet.write_part(tmp_path, "points", "reef", frame)
    parquet.write_part(tmp_path, "points", "other", frame.assign(row=frame["row"] + 100))
    columns = ["image_id", "row", "class_index"]
    picked = parquet.read_table(tmp_path, "points", "reef", columns, image_ids=["b", "c"])
    assert list(picked.columns) == columns
    assert sorted(picked["row"]) == [2, 3, 4]
    assert parquet.read_table(tmp_path, "points", "reef", columns, image_ids=[]).empty
    assert len(parquet.read_table(tmp_path, "points", None, columns, image_ids=["a"])) == 2


def test_an_old_estimates_table_reads_without_its_dropped_columns_until_replaced(tmp_path):
    """A store written before auto dropped its thinned score (estimates schema version 1, with
    three more columns) still reads: beside a survey written now, without the dropped columns;
    the survey's next choice replaces its row with one of the current version."""
    row = {
        "settings_key": "plas-auto-settings-old", "rule": "similarity", "conflict_factor": 1.0,
        "images": 8, "held_out_points": 80, "points_per_image": 10.0, "given_per_image": 7.5,
        "accuracy_given": 0.7, "recall_given": 0.6, "accuracy_chosen": 0.72,
        "recall_chosen": 0.61, "estimated_accuracy": 0.72, "estimated_class_recall": 0.62,
        "accuracy_se": 0.04,
    }  # fmt: skip
    dropped_after = {  # where version 1 had them
        "given_per_image": ("thinned_per_image",),
        "recall_chosen": ("accuracy_thinned", "recall_thinned"),
    }
    fields = []
    for field in parquet.ESTIMATES_SCHEMA:
        more = dropped_after.get(field.name, ())
        fields += [field, *(pa.field(name, pa.float64(), nullable=False) for name in more)]
    version_1 = pa.schema(fields, metadata={"plas.table": "estimates", "plas.schema_version": "1"})
    folder = tmp_path / "catalog" / "estimates" / "survey=old"
    folder.mkdir(parents=True)
    recorded = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    thinned = {"thinned_per_image": 5.0, "accuracy_thinned": 0.6, "recall_thinned": 0.5}
    old = pa.Table.from_pylist([{**row, **thinned, "recorded_at": recorded}], schema=version_1)
    pq.write_table(old, folder / "estimate.parquet")
    parquet.write_estimate(tmp_path, "new", {**row, "settings_key": "plas-auto-settings-new"})

    both = parquet.read_estimates(tmp_path).sort_values("survey")
    assert list(both.columns) == [*parquet.ESTIMATES_SCHEMA.names, "survey"]
    assert both["survey"].tolist() == ["new", "old"]
    assert both["settings_key"].tolist() == ["plas-auto-settings-new", "plas-auto-settings-old"]
    assert both["estimated_accuracy"].tolist() == [0.72, 0.72]

    parquet.write_estimate(tmp_path, "old", {**row, "estimated_accuracy": 0.75})
    (again,) = parquet.read_estimates(tmp_path, "old").itertuples(index=False)
    assert again.estimated_accuracy == 0.75 and again.recorded_at > recorded
    assert [p.name for p in folder.iterdir()] == ["estimate.parquet"]
    written = pq.read_schema(folder / "estimate.parquet")
    version = written.metadata[b"plas.schema_version"]
    assert version == parquet.ESTIMATES_SCHEMA.metadata[b"plas.schema_version"] != b"1"
    assert not set(thinned) & set(written.names)


def test_prepared_store_is_only_opened_by_writers(tmp_path):
    """The flow creates the store and the survey group once, before its shards start; writers
    then only open it (two writers both creating a fresh store race, on S3 fatally)."""
    root = str(tmp_path)
    store = MaskStore(root)
    store.prepare("reef", LABELS)
    root_meta = tmp_path / "masks.zarr" / "zarr.json"
    survey_meta = tmp_path / "masks.zarr" / "propagated" / "reef" / "zarr.json"
    before = {
        path: (path.read_bytes(), path.stat().st_mtime_ns) for path in (root_meta, survey_meta)
    }
    assert json.loads(survey_meta.read_text())["attributes"]["labelset"]["codes"] == list(
        LABELS.codes
    )
    with (
        LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0")
        as cluster,
        Client(cluster) as client,
    ):  # fmt: skip
        client.gather(client.map(_write_one, [root] * 6, list(range(6))))
    after = {
        path: (path.read_bytes(), path.stat().st_mtime_ns) for path in (root_meta, survey_meta)
    }
    assert after == before
    assert all(MaskStore(root).has("reef", image_id(seed)) for seed in range(6))


def test_the_index_names_the_key_of_complete_masks_only(tmp_path, monkeypatch):
    """A run decides what to compute from the index's cache keys, so a rewrite that dies half
    way must leave the image without a key there, not with the old mask's."""
    store = MaskStore(tmp_path)
    mask, agreement = random_mask(1, (20, 30))
    store.write("reef", image_id(1), mask, agreement, {"cache_key": "key-1"})
    assert store.index(survey="reef")["cache_key"].tolist() == ["key-1"]

    create_array = zarr.AsyncGroup.create_array

    async def dies_replacing(self, *args, overwrite=False, **kwargs):
        if overwrite:
            raise OSError("disk gone")
        return await create_array(self, *args, overwrite=overwrite, **kwargs)

    monkeypatch.setattr(zarr.AsyncGroup, "create_array", dies_replacing)
    with pytest.raises(OSError, match="disk gone"):
        MaskStore(tmp_path).write("reef", image_id(1), mask, agreement, {"cache_key": "key-1"})
    monkeypatch.undo()
    assert MaskStore(tmp_path).index(survey="reef")["cache_key"].isna().all()
    MaskStore(tmp_path).write("reef", image_id(1), mask, agreement, {"cache_key": "key-1"})
    assert MaskStore(tmp_path).index(survey="reef")["cache_key"].tolist() == ["key-1"]


def index_files(root: Path, kind: str = "propagated") -> list[Path]:
    return sorted((root / "catalog" / "mask_index" / f"kind={kind}").rglob("*.parquet"))


def test_deferred_index_rows_leave_together_even_when_the_block_fails(tmp_path, monkeypatch):
    """Inside the block the masks are complete and the rows wait; they leave as one file at
    the end, including those of the writes before a failure; a nested block leaves it to the
    outer one; and a rewrite still drops the old key at once, as outside the block."""
    store = MaskStore(tmp_path)
    mask, agreement = random_mask(2, (20, 30))
    store.write("reef", image_id(9), mask, agreement, {"cache_key": "old"})
    assert len(index_files(tmp_path)) == 1

    async def dies(*args, **kwargs):
        raise OSError("disk gone")

    with pytest.raises(OSError, match="disk gone"), store.deferred_index():
        for seed in (1, 2):
            with store.deferred_index():
                store.write("reef", image_id(seed), mask, agreement, {"cache_key": f"key-{seed}"})
        store.write("reef", image_id(9), mask, agreement, {"cache_key": "new"})
        assert store.has("reef", image_id(1)) and store.has("reef", image_id(9))
        during = store.index(survey="reef")
        assert list(during["image_id"]) == [image_id(9)]  # the deferred rows are not out yet
        assert during["cache_key"].isna().all()  # and the rewritten mask's old key is gone
        assert len(index_files(tmp_path)) == 2  # the rewrite's invalidation, nothing deferred
        monkeypatch.setattr(zarr.AsyncGroup, "create_array", dies)
        store.write("reef", image_id(3), mask, agreement, {"cache_key": "key-3"})
    monkeypatch.undo()

    assert len(index_files(tmp_path)) == 3  # one more file for the three deferred rows
    index = MaskStore(tmp_path).index(survey="reef")
    assert dict(zip(index["image_id"], index["cache_key"])) == {
        image_id(1): "key-1",
        image_id(2): "key-2",
        image_id(9): "new",
    }
    assert not MaskStore(tmp_path).has("reef", image_id(3))
    store.compact_index()
    assert len(index_files(tmp_path)) == 1


def test_a_block_of_writes_keeps_every_mask_but_the_one_that_failed(tmp_path, monkeypatch):
    """write_many creates the block's new arrays together: a rewrite among them still replaces
    the stored mask, a failure of one leaves the others complete and in one index file, and
    the failure is raised afterwards."""
    store = MaskStore(tmp_path)
    old, _ = random_mask(3, (20, 30))
    store.write("reef", image_id(1), old, None, {"cache_key": "old"})
    masks = {seed: random_mask(seed, (20, 30))[0] for seed in (1, 2, 3, 4)}
    create_array = zarr.AsyncGroup.create_array

    async def dies_for_image_3(self, name, *args, **kwargs):
        if name.endswith(image_id(3)):
            raise OSError("disk gone")
        return await create_array(self, name, *args, **kwargs)

    monkeypatch.setattr(zarr.AsyncGroup, "create_array", dies_for_image_3)
    block = [MaskToWrite(image_id(s), m, m, {"cache_key": f"key-{s}"}) for s, m in masks.items()]
    files_before = len(index_files(tmp_path))
    with pytest.raises(OSError, match="disk gone"):
        store.write_many("reef", block)
    monkeypatch.undo()

    reopened = MaskStore(tmp_path)
    for seed in (1, 2, 4):
        mask, agreement = reopened.read("reef", image_id(seed))
        np.testing.assert_array_equal(mask, masks[seed])
        np.testing.assert_array_equal(agreement, masks[seed])
    assert not reopened.has("reef", image_id(3))
    index = reopened.index(survey="reef")
    assert dict(zip(index["image_id"], index["cache_key"])) == {
        image_id(1): "key-1",
        image_id(2): "key-2",
        image_id(4): "key-4",
    }
    # the rewrite's invalidation of the old key, then one file for the three written masks
    assert len(index_files(tmp_path)) == files_before + 2
