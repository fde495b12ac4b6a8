"""Ingest of the real sample surveys and of hostile archives, through a catalogue."""

from __future__ import annotations

import io
import shutil
import stat
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from test_images import bomb_png

from plas.catalog import load_catalog
from plas.cli import main as plas_main
from plas.images import read_image
from plas.ingest import ingest_survey
from plas.store.masks import MaskStore
from plas.store.parquet import read_images, read_labelset, read_points, read_quarantine

SUIM_PALETTE = [[0, 0, 0], [0, 0, 255], [0, 255, 0], [0, 255, 255],
                [255, 0, 0], [255, 0, 255], [255, 255, 0], [255, 255, 255]]  # fmt: skip


def catalog_file(tmp_path: Path, surveys: list[dict], **extra) -> Path:
    path = tmp_path / "catalog.yaml"
    path.write_text(
        yaml.safe_dump({"storage": {"root": str(tmp_path / "var")}, "surveys": surveys, **extra})
    )
    return path


def moorea_survey(moorea_dir: Path, images: str | Path | None = None, **extra) -> dict:
    return {
        "id": "moorea",
        "images": str(images or moorea_dir / "images"),
        "points": {"format": "coralnet", "path": str(moorea_dir / "all_annotations.csv")},
        "labelset": {"format": "coralnet", "path": str(moorea_dir / "labelset.csv")},
        "site": "Moorea LTER 1",
        "date": "2008-04-15",
        **extra,
    }


def test_moorea_full_then_reingest_is_noop(tmp_path, moorea_dir):
    catalog = load_catalog(catalog_file(tmp_path, [moorea_survey(moorea_dir)]))
    root = catalog.storage.root
    report = ingest_survey(catalog, "moorea")
    assert (report.images_added, report.points_added, report.rejected) == (21, 4200, 0)
    images = read_images(root, "moorea")
    points = read_points(root, "moorea")
    assert len(images) == 21 and len(points) == 4200
    assert points["label_code"].nunique() == 9
    assert set(points["image_id"]) == set(images["image_id"])
    assert images["image_id"].str.fullmatch(r"[0-9a-f]{64}").all()
    small = images[images["width"] < 1000]
    assert len(small) == 1 and (small["height"].iloc[0], small["width"].iloc[0]) == (800, 800)
    first = images.iloc[0]
    assert read_image(first["uri"]).shape[:2] == (first["height"], first["width"])
    assert str(first["date"]) == "2008-04-15" and first["site"] == "Moorea LTER 1"
    assert read_labelset(root, "moorea").codes[12] == "Porit"
    assert points["annotator"].iloc[0] == "Imported"

    files_before = sorted(p.name for p in Path(root).rglob("*.parquet"))
    again = ingest_survey(catalog, "moorea")
    assert (again.images_added, again.images_skipped, again.points_added) == (0, 21, 0)
    assert len(read_images(root)) == 21 and len(read_points(root)) == 4200
    after = sorted(p.name for p in Path(root).rglob("*.parquet"))
    assert after == files_before  # nothing appended (the label set file is rewritten in place)


def test_moorea_zip_grows_and_off_excluded(tmp_path, moorea_dir):
    names = sorted(p.name for p in (moorea_dir / "images").glob("*.jpg"))[:3]
    archive = tmp_path / "moorea.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for name in names[:2]:
            zf.write(moorea_dir / "images" / name, f"photos/{name}")
    survey = moorea_survey(moorea_dir, archive, labels={"exclude": ["Off"]})
    catalog = load_catalog(catalog_file(tmp_path, [survey]))
    first = ingest_survey(catalog, "moorea")
    assert first.images_added == 2
    assert first.points_added + first.points_excluded == 400 and first.points_excluded > 0
    # points for the 19 photos not in the archive are quarantined, not lost silently
    assert sum("not in the survey" in r.reason for r in first.rejections) == 19 * 200
    points = read_points(catalog.storage.root, "moorea")
    assert "Off" not in set(points["label_code"])
    assert "Off" not in read_labelset(catalog.storage.root, "moorea").codes
    uri = read_images(catalog.storage.root, "moorea")["uri"].iloc[0]
    assert uri.startswith("zip://photos/") and read_image(uri).ndim == 3

    with zipfile.ZipFile(archive, "a") as zf:
        zf.write(moorea_dir / "images" / names[2], f"photos/{names[2]}")
    grown = ingest_survey(catalog, "moorea")
    assert (grown.images_added, grown.images_skipped) == (1, 2)
    assert (
        grown.newly_quarantined == 0
    )  # the 18 remaining missing photos' rows were already recorded
    assert len(read_images(catalog.storage.root, "moorea")) == 3
    assert read_points(catalog.storage.root, "moorea")["image_id"].nunique() == 3


def test_eilat_subset_points_sampled_from_masks(tmp_path, eilat_dir):
    images, labels = tmp_path / "eilat" / "images", tmp_path / "eilat" / "labels"
    images.mkdir(parents=True)
    labels.mkdir()
    chosen = sorted(p.name for p in (eilat_dir / "images").glob("*.png"))[:6]
    for name in chosen:
        shutil.copy(eilat_dir / "images" / name, images / name)
        shutil.copy(eilat_dir / "labels" / name, labels / name)
    survey = {
        "id": "eilat",
        "images": str(images),
        "masks": {"format": "index_png", "path": str(labels), "ignore": 255},
        "sample_points": {"n": 300, "seed": 0},
        "labelset": {"format": "index_names", "path": str(eilat_dir / "legend.txt")},
        "source_photo": {"prefix": 10},
    }
    catalog = load_catalog(catalog_file(tmp_path, [survey]))
    report = ingest_survey(catalog, "eilat")
    assert (report.images_added, report.masks_added, report.points_added) == (6, 6, 1800)
    root = catalog.storage.root
    frame = read_images(root, "eilat")
    assert frame["source_photo"].nunique() == 2 and frame["mask_uri"].notna().all()
    points = read_points(root, "eilat")
    assert (points["origin"] == "sampled").all()
    store = MaskStore(root)
    for image_id, group in points.groupby("image_id"):
        mask, agreement = store.read("eilat", image_id, kind="ground_truth")
        assert agreement is None
        assert np.all(mask[group["row"], group["column"]] == group["class_index"])
    name = frame["name"].iloc[0]
    truth = np.asarray(Image.open(labels / name))
    stored, _ = store.read("eilat", frame["image_id"].iloc[0], kind="ground_truth")
    assert np.array_equal(stored, truth)
    # same seed, same points on a fresh root
    (tmp_path / "b").mkdir()
    again = load_catalog(catalog_file(tmp_path / "b", [survey]))
    ingest_survey(again, "eilat")
    points_b = read_points(again.storage.root, "eilat")
    assert points_b[["image_id", "row", "column"]].sort_values(
        ["image_id", "row", "column"]
    ).values.tolist() == (
        points[["image_id", "row", "column"]]
        .sort_values(["image_id", "row", "column"])
        .values.tolist()
    )


def test_suim_colour_masks(tmp_path, suim_dir):
    survey = {
        "id": "suim",
        "images": str(suim_dir / "images"),
        "masks": {"format": "colour", "path": str(suim_dir / "masks"), "palette": SUIM_PALETTE},
        "sample_points": {"n": 100, "seed": 0},
        "labelset": {"format": "list", "labels": ["BW", "HD", "PF", "WR", "RO", "RI", "FV", "SR"]},
    }
    catalog = load_catalog(catalog_file(tmp_path, [survey]))
    report = ingest_survey(catalog, "suim")
    assert (report.images_added, report.masks_added, report.rejected) == (8, 8, 0)
    images = read_images(catalog.storage.root, "suim")
    odd = images[images["width"] != 640]
    assert len(odd) == 1 and (odd["height"].iloc[0], odd["width"].iloc[0]) == (448, 480)
    mask, _ = MaskStore(catalog.storage.root).read(
        "suim", odd["image_id"].iloc[0], kind="ground_truth"
    )
    assert mask.shape == (448, 480) and mask.max() <= 7
    assert len(read_points(catalog.storage.root, "suim")) == 800


def _png(colour: tuple[int, int, int], size=(40, 30)) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", size, colour).save(buffer, format="PNG")
    return buffer.getvalue()


def _jpeg(seed: int, size=(64, 48)) -> bytes:
    array = np.random.default_rng(seed).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="JPEG")
    return buffer.getvalue()


def _special(name: str, mode: int, data: bytes = b"") -> tuple[zipfile.ZipInfo, bytes]:
    info = zipfile.ZipInfo(name)
    info.external_attr = mode << 16
    return info, data


HOSTILE_POINTS = (
    "Name,Row,Column,Label\n"
    "good1.png,1,1,Porit\n"  # line 2
    "good1.png,2,2,CCA\n"  # 3
    "good2.jpg,10,10,CCA\n"  # 4
    "good1.png,,2,CCA\n"  # 5 missing field
    "good1.png,x,2,CCA\n"  # 6 non-numeric
    "good1.png,30,2,CCA\n"  # 7 out of image (30 rows)
    "good1.png,3,3,Nope\n"  # 8 unknown label
    "good1.png,1,1,Porit\n"  # 9 duplicate
    "missing.png,1,1,CCA\n"  # 10 image does not exist
    "cut.jpg,1,1,CCA\n"  # 11 image refused
)


def hostile_zip(path: Path, *, member_limit: int) -> None:
    full = _jpeg(1)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("good1.png", _png((200, 10, 10)))
        zf.writestr("sub/good2.jpg", _jpeg(0))
        zf.writestr("../escape.png", _png((1, 1, 1)))
        zf.writestr("/abs/root.png", _png((2, 2, 2)))
        zf.writestr(*_special("link.png", stat.S_IFLNK | 0o777, b"/etc/passwd"))
        zf.writestr(*_special("dev.png", stat.S_IFCHR | 0o600))
        zf.writestr("bomb.png", bomb_png())
        zf.writestr("zipbomb.png", b"\0" * (member_limit + 1))
        zf.writestr("cut.jpg", full[: len(full) // 2])
        zf.writestr("junk.jpg", b"this is not a jpeg")
        zf.writestr("__MACOSX/._good1.png", b"resource fork")
        zf.writestr("README.txt", b"not an image, ignored")
        zf.writestr("points.csv", HOSTILE_POINTS)


def test_hostile_zip_good_members_in_bad_ones_quarantined(tmp_path):
    limit = 2_000_000
    archive = tmp_path / "hostile.zip"
    hostile_zip(archive, member_limit=limit)
    survey = {
        "id": "hostile",
        "images": str(archive),
        "points": {"format": "coralnet", "member": "points.csv"},
        "labelset": {"format": "list", "labels": ["Porit", "CCA"]},
    }
    path = catalog_file(
        tmp_path, [survey], ingest={"max_pixels": 10_000_000, "max_member_bytes": limit}
    )
    catalog = load_catalog(path)
    report = ingest_survey(catalog, "hostile")
    root = catalog.storage.root
    images = read_images(root, "hostile")
    assert sorted(images["name"]) == ["good1.png", "sub/good2.jpg"]
    points = read_points(root, "hostile")
    assert len(points) == 3
    reasons = {(r.item, r.row): r.reason for r in report.rejections}
    assert "escapes" in reasons[("../escape.png", None)]
    assert "absolute path" in reasons[("/abs/root.png", None)]
    assert "symbolic link" in reasons[("link.png", None)]
    assert "device" in reasons[("dev.png", None)]
    assert "too many pixels" in reasons[("bomb.png", None)]
    assert "exceeds limit" in reasons[("zipbomb.png", None)]
    assert "truncated" in reasons[("cut.jpg", None)]
    assert "not a readable image" in reasons[("junk.jpg", None)]
    assert "missing" in reasons[("good1.png", 5)]
    assert "non-numeric" in reasons[("good1.png", 6)]
    assert "out of image" in reasons[("good1.png", 7)]
    assert "unknown label" in reasons[("good1.png", 8)]
    assert "duplicate" in reasons[("good1.png", 9)]
    assert "not in the survey" in reasons[("missing.png", 10)]
    assert "not in the survey" in reasons[("cut.jpg", 11)]
    assert len(report.rejections) == 15
    quarantine = read_quarantine(root, "hostile")
    assert len(quarantine) == 15 and set(quarantine.columns) >= {"source", "item", "row", "reason"}
    assert not (tmp_path / "escape.png").exists() and not Path("/abs").exists()

    again = ingest_survey(catalog, "hostile")
    assert (again.images_added, again.points_added, again.newly_quarantined) == (0, 0, 0)
    assert len(read_quarantine(root, "hostile")) == 15


def test_hostile_tar_and_cli_summary(tmp_path, capsys):
    archive = tmp_path / "survey.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        for name, data in (("a.png", _png((5, 5, 5))), ("../up.png", _png((6, 6, 6)))):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        link = tarfile.TarInfo("l.png")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tar.addfile(link)
        device = tarfile.TarInfo("d.png")
        device.type = tarfile.CHRTYPE
        tar.addfile(device)
    points = tmp_path / "points.csv"
    points.write_text("image,row,column,label\na.png,3,4,CCA\n")
    survey = {
        "id": "tarred",
        "images": str(archive),
        "points": {"format": "csv", "path": str(points)},
        "labelset": {"format": "list", "labels": ["CCA"]},
    }
    path = catalog_file(tmp_path, [survey])
    assert plas_main(["ingest", str(path)]) == 0
    out = capsys.readouterr().out
    assert "1 images added" in out and "1 points added" in out and "3 rejected" in out
    assert "../up.png" in out
    assert plas_main(["ingest", str(path), "--strict"]) == 1  # the rejections are still reported
    assert plas_main(["ingest", str(path), "--survey", "nope"]) == 2
    images = read_images(tmp_path / "var", "tarred")
    assert images["uri"].iloc[0].startswith("tar://a.png::")


def test_mlc_points_beside_images(tmp_path):
    folder = tmp_path / "mlc"
    folder.mkdir()
    (folder / "q1.png").write_bytes(_png((9, 9, 9)))
    (folder / "q1.txt").write_text("# Row; Col; Label\n1; 2; CCA\n3; 4; Porit\n99; 1; CCA\n")
    survey = {
        "id": "mlc",
        "images": str(folder),
        "points": {"format": "mlc"},
        "labelset": {"format": "list", "labels": ["Porit", "CCA"]},
    }
    catalog = load_catalog(catalog_file(tmp_path, [survey]))
    report = ingest_survey(catalog, "mlc")
    assert report.points_added == 2 and [r.row for r in report.rejections] == [4]


def test_folder_symlink_refused(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    (folder / "a.png").write_bytes(_png((1, 2, 3)))
    outside = tmp_path / "secret.png"
    outside.write_bytes(_png((3, 2, 1)))
    (folder / "b.png").symlink_to(outside)
    survey = {"id": "f", "images": str(folder), "labelset": {"format": "list", "labels": ["x"]}}
    report = ingest_survey(load_catalog(catalog_file(tmp_path, [survey])), "f")
    assert report.images_added == 1
    assert [(r.item, "symbolic link" in r.reason) for r in report.rejections] == [("b.png", True)]


def test_changed_labelset_refused(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    (folder / "a.png").write_bytes(_png((1, 2, 3)))
    survey = {
        "id": "f",
        "images": str(folder),
        "labelset": {"format": "list", "labels": ["x", "y"]},
    }
    ingest_survey(load_catalog(catalog_file(tmp_path, [survey])), "f")
    survey["labelset"]["labels"] = ["y", "x"]
    with pytest.raises(ValueError, match="label set changed"):
        ingest_survey(load_catalog(catalog_file(tmp_path, [survey])), "f")


def test_fsspec_urls_for_sources_and_storage():
    import fsspec

    fs = fsspec.filesystem("memory")
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as zf:
        zf.writestr("c.png", _png((9, 9, 9)))
    fs.pipe("/plas-test/imgs/a.png", _png((1, 2, 3)))
    fs.pipe("/plas-test/arch.zip", buffer.getvalue())
    fs.pipe("/plas-test/p.csv", b"Name,Row,Column,Label\na.png,1,1,x\nc.png,2,2,x\n")
    from plas.catalog import parse_catalog

    for images in ("memory://plas-test/imgs", "memory://plas-test/arch.zip"):
        survey = {
            "id": Path(images).stem,
            "images": images,
            "points": {"format": "coralnet", "path": "memory://plas-test/p.csv"},
            "labelset": {"format": "list", "labels": ["x"]},
        }
        catalog = parse_catalog(
            {"storage": {"root": "memory://plas-test/var"}, "surveys": [survey]}, base=Path(".")
        )
        report = ingest_survey(catalog, survey["id"])
        assert (report.images_added, report.points_added, report.rejected) == (1, 1, 1)
    images = read_images("memory://plas-test/var")
    assert sorted(images["name"]) == ["a.png", "c.png"]
    assert all(read_image(uri).shape == (30, 40, 3) for uri in images["uri"])
    fs.rm("/plas-test", recursive=True)


def test_corrupt_and_cut_archives_are_quarantined(tmp_path):
    cut = tmp_path / "cut.tar.gz"
    with tarfile.open(cut, "w:gz") as tar:
        for index in range(3):
            data = _jpeg(index, size=(300, 200))
            info = tarfile.TarInfo(f"img{index}.jpg")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    whole = cut.read_bytes()
    cut.write_bytes(whole[: int(len(whole) * 0.8)])
    broken = tmp_path / "broken.zip"
    broken.write_bytes(b"PK\x03\x04 not really a zip")
    surveys = [
        {"id": i, "images": str(p), "labelset": {"format": "list", "labels": ["x"]}}
        for i, p in (("cut", cut), ("broken", broken))
    ]
    catalog = load_catalog(catalog_file(tmp_path, surveys))
    report = ingest_survey(catalog, "cut")
    assert report.images_added >= 1  # what came before the cut is kept
    assert "unreadable" in report.rejections[-1].reason  # the member or the tar cut short
    report = ingest_survey(catalog, "broken")
    assert report.images_added == 0 and "unreadable zip" in report.rejections[0].reason
    assert len(read_quarantine(catalog.storage.root, "broken")) == 1


YAML_11_CODES = ("Off", "On", "Yes", "No", "NA", "1", "01")


def test_codes_yaml_11_reads_as_booleans_or_numbers_stay_strings(tmp_path, suim_dir):
    """Label codes are written bare in the catalogue, as a user would; they reach the label
    rules, the label set and the stored points as the strings they are."""
    (tmp_path / "images").mkdir()
    stems = sorted(p.stem for p in (suim_dir / "images").glob("*.jpg"))[:2]
    rows = ["image,row,column,label"]
    for stem in stems:
        shutil.copy(suim_dir / "images" / f"{stem}.jpg", tmp_path / "images")
        rows += [f"{stem}.jpg,{10 + 20 * i},{15 + 30 * i},{c}" for i, c in enumerate(YAML_11_CODES)]
    (tmp_path / "points.csv").write_text("\n".join(rows) + "\n")
    catalog_path = tmp_path / "catalog.yaml"
    catalog_path.write_text(
        f"storage: {{root: {tmp_path / 'var'}}}\n"
        "surveys:\n"
        "  - id: codes\n"
        "    images: images\n"
        "    points: {format: csv, path: points.csv}\n"
        "    labelset: {format: list, labels: [Off, On, Yes, No, NA, 1, 01]}\n"
        "    labels: {exclude: [Off], merge: {Yes: On}}\n"
    )
    catalog = load_catalog(catalog_path)
    rules = catalog.survey("codes").labels
    assert rules.exclude == ("Off",) and rules.merge == {"Yes": "On"}
    report = ingest_survey(catalog, "codes")
    assert (report.images_added, report.points_added, report.points_excluded) == (2, 12, 2)
    points = read_points(catalog.storage.root, "codes")
    assert sorted(points["label_code"].unique()) == sorted(["On", "No", "NA", "1", "01"])
    assert list(read_labelset(catalog.storage.root, "codes").codes) == ["On", "No", "NA", "1", "01"]


def test_readme_catalogue_example_ingests_as_written(tmp_path, moorea_dir):
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    example = readme.split("```yaml\n", 1)[1].split("```", 1)[0]
    assert "labels: {exclude: [Off]}" in example
    catalog_path = tmp_path / "catalog.yaml"
    catalog_path.write_text(
        example.replace("../shared/data/moorea-coralnet", str(moorea_dir))
        .replace("../shared/data/eilatmixx", str(moorea_dir.parent / "eilatmixx"))
        .replace("root: ./var", f"root: {tmp_path / 'var'}")
    )
    catalog = load_catalog(catalog_path)
    assert catalog.survey("moorea-2008").labels.exclude == ("Off",)
    report = ingest_survey(catalog, "moorea-2008")
    assert report.images_added == 21 and report.points_excluded > 0
    assert report.points_added + report.points_excluded == 4200
    assert "Off" not in set(read_points(catalog.storage.root, "moorea-2008")["label_code"])
