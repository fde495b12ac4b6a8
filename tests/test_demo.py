import numpy as np
from PIL import Image

from plas.demo import DEMO_CLASSES, demo_survey_exists, write_demo_survey
from plas.labels.coralnet import read_point_csv
from plas.labels.labelset import read_labelset


def test_demo_survey_is_deterministic_and_points_agree_with_masks(tmp_path):
    first = write_demo_survey(tmp_path / "a", n_images=2, seed=3, size=(60, 80))
    second = write_demo_survey(tmp_path / "b", n_images=2, seed=3, size=(60, 80))
    assert demo_survey_exists(first)
    for name in ("demo_000.png", "demo_001.png"):
        image_a = np.array(Image.open(first / "images" / name))
        assert image_a.shape == (60, 80, 3)
        assert np.array_equal(image_a, np.array(Image.open(second / "images" / name)))
    labelset = read_labelset(first / "labelset.csv", "coralnet")
    assert labelset.codes == tuple(c.code for c in DEMO_CLASSES)
    table, rejected = read_point_csv(first / "points.csv", labelset)
    assert not rejected and len(table) == 2 * 100
    for name, group in table.groupby("image"):
        mask = np.array(Image.open(first / "masks" / name))
        assert np.array_equal(mask[group["row"], group["column"]], group["class_index"])
