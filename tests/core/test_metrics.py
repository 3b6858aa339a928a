import numpy as np
import pytest
from hypothesis import given
from hypothesis.extra.numpy import arrays

from core.metrics import iou


def test_known_value():
    a = np.zeros((4, 4), bool)
    a[:2] = True
    b = np.zeros((4, 4), bool)
    b[1:3] = True
    assert iou(a, b) == pytest.approx(4 / 12)
    assert iou(a, a) == 1.0


def test_empty_masks():
    empty = np.zeros((3, 3), bool)
    full = np.ones((3, 3), bool)
    assert iou(empty, empty) == 1.0
    assert iou(empty, full) == 0.0


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        iou(np.zeros((2, 2), bool), np.zeros((2, 3), bool))
    with pytest.raises(ValueError, match="bool"):
        iou(np.zeros((2, 2)), np.zeros((2, 2), bool))


@given(arrays(bool, (5, 6)), arrays(bool, (5, 6)))
def test_iou_is_symmetric_bounded_and_one_only_for_equal_masks(a, b):
    value = iou(a, b)
    assert 0.0 <= value <= 1.0 and value == iou(b, a)
    assert (value == 1.0) == bool(np.array_equal(a, b))
