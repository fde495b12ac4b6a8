import numpy as np
import pytest

from plas.metrics import confusion_matrix, scores


def test_scores_match_hand_computation():
    gt = np.array([[0, 0, 1, 1], [0, 0, 1, 255]], dtype=np.uint8)
    pred = np.array([[0, 1, 1, 1], [0, 0, 0, 0]], dtype=np.uint8)
    result = scores(confusion_matrix(pred, gt, num_classes=3))
    # class 0: 3 of 4 right, predicted 4 times; class 1: 2 of 3 right, predicted 3 times
    assert result.classes == (0, 1)
    assert result.pa == pytest.approx(5 / 7)
    assert result.mpa == pytest.approx((3 / 4 + 2 / 3) / 2)
    assert result.miou == pytest.approx((3 / 5 + 2 / 4) / 2)


def test_class_never_predicted_scores_zero_and_is_kept():
    # The authors' mIoU dropped classes with IoU 0; that would give 1.0 here.
    gt = np.array([0, 0, 1, 1])
    pred = np.array([0, 0, 0, 0])
    result = scores(confusion_matrix(pred, gt, num_classes=2))
    assert result.per_class_iou[1] == 0.0
    assert result.miou == pytest.approx((2 / 4 + 0) / 2)


def test_unlabelled_prediction_counts_as_wrong():
    gt = np.array([0, 0, 1, 1])
    pred = np.array([0, 255, 1, 1])
    result = scores(confusion_matrix(pred, gt, num_classes=2))
    assert result.pa == pytest.approx(3 / 4)
    assert result.per_class_iou[0] == pytest.approx(1 / 2)


def test_pooling_is_summing():
    rng = np.random.default_rng(0)
    gts = [rng.integers(0, 3, (5, 7)) for _ in range(3)]
    preds = [rng.integers(0, 3, (5, 7)) for _ in range(3)]
    pooled = sum(confusion_matrix(p, g, 3) for p, g in zip(preds, gts))
    whole = confusion_matrix(np.concatenate(preds), np.concatenate(gts), 3)
    assert np.array_equal(pooled, whole)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="shape"):
        confusion_matrix(np.zeros((2, 2)), np.zeros((2, 3)), 2)
    with pytest.raises(ValueError, match="class 5"):
        confusion_matrix(np.zeros(3), np.array([0, 5, 1]), 2)
    with pytest.raises(ValueError, match="no labelled pixel"):
        scores(confusion_matrix(np.zeros(2), np.full(2, 255), 2))
