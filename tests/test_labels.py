"""Point-label, label-set and mask readers on the real sample data and on crafted bad input."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from plas.labels.coralnet import (
    points_by_image,
    read_point_csv,
    write_coralnet_points,
)
from plas.labels.labelset import LabelSet, read_labelset
from plas.labels.masks import read_colour_mask, read_index_mask, sample_points
from plas.labels.mlc import read_mlc_points
from plas.labels.points import Points
from plas.quarantine import Rejection
from plas.report.overlay import colour_mask, palette_for

SUIM_PALETTE = [(0, 0, 0), (0, 0, 255), (0, 255, 0), (0, 255, 255),
                (255, 0, 0), (255, 0, 255), (255, 255, 0), (255, 255, 255)]  # fmt: skip


@pytest.fixture(scope="module")
def moorea_labelset(moorea_dir):
    return read_labelset(moorea_dir / "labelset.csv", "coralnet")


def test_moorea_export_reads_all_points(moorea_dir, moorea_labelset):
    df, rejected = read_point_csv(moorea_dir / "all_annotations.csv", moorea_labelset)
    assert rejected == []
    assert len(df) == 4200
    assert df["image"].nunique() == 21
    assert df["label_code"].nunique() == 9
    assert {"Porit", "CCA", "Off", "Sand"} <= set(df["label_code"])
    assert list(df.columns) == [
        "image",
        "row",
        "column",
        "label_code",
        "class_index",
        "annotator",
        "date",
    ]
    first = df.iloc[0]
    assert (first["image"], first["row"], first["column"], first["label_code"]) == (
        "mcr_lter1_fringingreef_pole1-2_qu1_20080415.jpg",
        671,
        217,
        "Sand",
    )
    assert first["class_index"] == moorea_labelset.codes.index("Sand")
    assert first["annotator"] == "Imported" and first["date"].startswith("2023-05-01")
    by_image = points_by_image(df)
    assert len(by_image) == 21 and all(len(p) == 200 for p in by_image.values())
    assert by_image[first["image"]].rows.dtype == np.int32


def test_labelset_coralnet_order_and_lookup(moorea_labelset):
    assert len(moorea_labelset) == 20
    assert moorea_labelset.codes[:2] == ("Acrop", "Astreo")
    assert moorea_labelset.names[17] == "CCA (crustose coralline algae)"
    assert moorea_labelset.index_of("Turf") == 19
    with pytest.raises(KeyError, match="'Nope'.*Acrop"):
        moorea_labelset.index_of("Nope")
    assert len(set(moorea_labelset.colours)) == 20


def test_labelset_header_spellings(tmp_path):
    path = tmp_path / "ls.csv"
    path.write_text("short code,NAME,extra\nA,Alpha,x\nB,,y\n")
    labelset = read_labelset(path, "coralnet")
    assert labelset.codes == ("A", "B") and labelset.names == ("Alpha", "B")
    path.write_text("Name\nA\n")
    with pytest.raises(ValueError, match="Short Code"):
        read_labelset(path, "coralnet")


def test_index_names_skips_ignore_line(eilat_dir, tmp_path):
    labelset = read_labelset(eilat_dir / "legend.txt", "index_names")
    assert len(labelset) == 10
    assert labelset.names[0] == "Faviidae" and labelset.names[9] == "Other Inv."
    gap = tmp_path / "gap.txt"
    gap.write_text("0: a\n2: b\n")
    with pytest.raises(ValueError, match="without gaps"):
        read_labelset(gap, "index_names")


def test_labelset_rejects_duplicates_and_from_codes():
    with pytest.raises(ValueError, match="repeats"):
        LabelSet.from_codes(["a", "a"])
    labelset = LabelSet.from_entries(["a", {"code": "b", "name": "Bee"}])
    assert labelset.index_of("b") == 1 and labelset.names == ("a", "Bee")
    assert labelset.without(["a"]).codes == ("b",)
    with pytest.raises(ValueError, match="colour for every label"):
        LabelSet.from_entries(["a", {"code": "b", "colour": [1, 2, 3]}])


def test_bad_csv_rows_are_rejected_and_rest_kept(tmp_path):
    labelset = LabelSet.from_codes(["Porit", "CCA", "Off"])
    path = tmp_path / "points.csv"
    path.write_text(
        ",NAME,row,Column,label,Extra\n"
        "0,a.jpg,10,20,Porit,x\n"  # line 2: good
        "1,a.jpg,,20,CCA,x\n"  # 3: missing row
        "2,a.jpg,ten,20,CCA,x\n"  # 4: non-numeric
        "3,a.jpg,-1,20,CCA,x\n"  # 5: negative
        "4,a.jpg,11,21,Zzz,x\n"  # 6: unknown label
        "5,a.jpg,10,20,Porit,x\n"  # 7: duplicate
        "6,b.jpg,99,5,CCA,x\n"  # 8: out of image b (50x50)
        "7,c.jpg,1,1,CCA,x\n"  # 9: no such image
        "8,a.jpg,12.0,3,Off\n"  # 10: good, float spelling of a whole number
    )
    df, rejected = read_point_csv(
        path, labelset, image_sizes={"a.jpg": (100, 100), "b.jpg": (50, 50)}
    )
    assert len(df) == 2 and df["row"].tolist() == [10, 12]
    reasons = {r.row: r.reason for r in rejected}
    assert set(reasons) == {3, 4, 5, 6, 7, 8, 9}
    assert "missing" in reasons[3] and "row" in reasons[3]
    assert "non-numeric" in reasons[4]
    assert "out of image" in reasons[5] and "out of image" in reasons[8]
    assert "unknown label 'Zzz'" in reasons[6]
    assert "duplicate" in reasons[7] and "line 2" in reasons[7]
    assert "not in the survey" in reasons[9]
    assert str(rejected[0]) == f"{path}[a.jpg] row 3: missing field(s): row"


def test_label_map_merges_and_excludes(tmp_path):
    labelset = LabelSet.from_codes(["Porit", "CCA"])
    path = tmp_path / "p.csv"
    path.write_text("Name,Row,Column,Label\na,1,1,Off\na,2,2,Monti\na,3,3,CCA\n")
    df, rejected = read_point_csv(path, labelset, label_map={"Off": None, "Monti": "Porit"})
    assert rejected == [] and df["label_code"].tolist() == ["Porit", "CCA"]
    assert df.attrs["excluded"] == 1


def test_missing_required_column_names_the_file(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("Name,Row,Label\na,1,x\n")
    with pytest.raises(ValueError, match=r"p\.csv.*column"):
        read_point_csv(path, LabelSet.from_codes(["x"]))


def test_write_then_read_round_trip(tmp_path, moorea_dir, moorea_labelset):
    df, _ = read_point_csv(moorea_dir / "all_annotations.csv", moorea_labelset)
    out = tmp_path / "out.csv"
    write_coralnet_points(df.head(50), out)
    assert out.read_text().splitlines()[0] == "Name,Row,Column,Label"
    again, rejected = read_point_csv(out, moorea_labelset)
    assert not rejected
    pd.testing.assert_frame_equal(
        again[["image", "row", "column", "label_code", "class_index"]],
        df.head(50)[["image", "row", "column", "label_code", "class_index"]],
    )


def test_mlc_and_plain_readers(tmp_path):
    labelset = LabelSet.from_codes(["Porit", "CCA"])
    mlc = "# Row; Col; Label\n10; 20; Porit\n11; 21; CCA\n12; x; CCA\n"
    df, rejected = read_mlc_points(
        [("img1.txt", mlc.encode())], labelset, image_names={"img1": "img1.jpg"}
    )
    assert df["image"].tolist() == ["img1.jpg", "img1.jpg"] and df["class_index"].tolist() == [0, 1]
    assert [r.row for r in rejected] == [4]
    plain = tmp_path / "plain.csv"
    plain.write_text("image,row,column,label,date\nq.png,5,6,CCA,2020-01-02\n")
    df, rejected = read_point_csv(plain, labelset)
    assert not rejected and df.iloc[0]["date"] == "2020-01-02" and df.iloc[0]["annotator"] is None


def test_index_mask_and_sampling(eilat_dir):
    mask = read_index_mask(eilat_dir / "labels" / "1v6kubz3rj00.png")
    assert mask.shape == (920, 1380) and mask.dtype == np.uint8
    points = sample_points(mask, 300, seed=0)
    assert len(points) == 300
    assert np.all(mask[points.rows, points.cols] == points.classes)
    assert np.all(points.classes != 255)
    assert len(set(zip(points.rows.tolist(), points.cols.tolist()))) == 300
    assert sample_points(mask, 300, seed=0) == points
    assert sample_points(mask, 300, seed=1) != points


def test_sampling_skips_ignore_and_caps_at_available():
    mask = np.full((4, 5), 255, np.uint8)
    mask[1, 2], mask[3, 4] = 7, 2
    points = sample_points(mask, 10, seed=3)
    assert points.rows.tolist() == [1, 3] and points.cols.tolist() == [2, 4]
    assert points.classes.tolist() == [7, 2]
    assert len(sample_points(mask, 0, seed=3)) == 0


def test_suim_colour_mask_thresholds_noisy_edges(suim_dir):
    mask = read_colour_mask(suim_dir / "masks" / "d_r_47_.bmp", SUIM_PALETTE)
    assert mask.shape == (448, 480)
    assert mask.max() <= 7  # every pixel matches after thresholding at 128
    rgb = np.asarray(Image.open(suim_dir / "masks" / "d_r_47_.bmp").convert("RGB"))
    exact = read_colour_mask(suim_dir / "masks" / "d_r_47_.bmp", SUIM_PALETTE, threshold=None)
    edge = ~np.isin(rgb, (0, 255)).all(axis=2)
    if edge.any():
        assert np.all(exact[edge] == 255)
    solid = ~edge
    assert np.array_equal(exact[solid], mask[solid])


def test_colour_round_trip_and_index_rgb_refused(tmp_path):
    labelset = LabelSet.from_entries(
        [{"code": "a", "colour": [10, 20, 30]}, {"code": "b", "colour": [200, 0, 0]}]
    )
    mask = np.array([[0, 1], [255, 1]], np.uint8)
    rgb = colour_mask(mask, palette_for(labelset))
    path = tmp_path / "c.png"
    Image.fromarray(rgb).save(path)
    assert read_colour_mask(path, labelset).tolist() == [[0, 1], [255, 1]]
    from plas.images import ImageError

    with pytest.raises(ImageError, match="colour mask"):
        read_index_mask(path)


def test_points_validation():
    with pytest.raises(ValueError, match="one length"):
        Points(np.zeros(2), np.zeros(3), np.zeros(2))
    assert len(Points.empty()) == 0


def test_rejection_str():
    assert str(Rejection("a.zip", "x.jpg", None, "bad")) == "a.zip[x.jpg]: bad"
    assert str(Rejection("p.csv", "x.jpg", 4, "bad")) == "p.csv[x.jpg] row 4: bad"


def test_spreadsheet_encodings(tmp_path):
    labelset = LabelSet.from_codes(["Porit"])
    for encoding in ("utf-8-sig", "cp1252"):
        path = tmp_path / f"{encoding}.csv"
        path.write_bytes("Name,Row,Column,Label\ncaf\u00e9.jpg,1,2,Porit\n".encode(encoding))
        df, rejected = read_point_csv(path, labelset)
        assert not rejected and df["image"].tolist() == ["caf\u00e9.jpg"]
