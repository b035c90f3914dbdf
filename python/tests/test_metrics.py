"""ConfusionMatrix / IoU against hand-computed values (numpy only)."""

import math

import numpy as np
import pytest

from batnet.metrics import ConfusionMatrix


def test_iou_hand_computed():
    gt = np.array([[0, 0, 1, 1], [2, 2, 3, 3]])
    pred = np.array([[0, 1, 1, 1], [2, 0, 3, 3]])
    cm = ConfusionMatrix(4, ignore_id=11)
    cm.update(gt, pred)
    # class 0: tp 1, fp 1, fn 1 -> 1/3; class 1: tp 2, fp 1 -> 2/3; class 2: tp 1, fn 1 -> 1/2
    np.testing.assert_allclose(cm.iou(), [1 / 3, 2 / 3, 1 / 2, 1.0])
    assert math.isclose(cm.miou(), (1 / 3 + 2 / 3 + 1 / 2 + 1) / 4)
    assert math.isclose(cm.pixel_accuracy(), 6 / 8)


def test_ignore_label_is_left_out():
    gt = np.array([11, 11, 0, 1])
    pred = np.array([0, 1, 0, 1])
    cm = ConfusionMatrix(2, ignore_id=11)
    cm.update(gt, pred)
    assert cm.mat.sum() == 2
    assert cm.miou() == 1.0


def test_absent_class_is_nan_not_zero():
    cm = ConfusionMatrix(3, ignore_id=11)
    cm.update(np.array([0, 1]), np.array([0, 1]))
    iou = cm.iou()
    assert math.isnan(iou[2])
    assert cm.miou() == 1.0


def test_shape_mismatch_is_an_error():
    cm = ConfusionMatrix(3, ignore_id=11)
    with pytest.raises(ValueError):
        cm.update(np.zeros((2, 2)), np.zeros((2, 3)))
