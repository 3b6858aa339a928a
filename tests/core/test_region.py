import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.region import RegionParams, blood_region, largest_component


def test_square_region_known_size():
    p = np.zeros((10, 10), np.float32)
    p[2:8, 2:8] = 0.9
    region = blood_region(p)
    assert region.dtype == bool and region.sum() == 36 and region[2:8, 2:8].all()


def test_largest_of_two_regions_is_kept():
    p = np.zeros((20, 20), np.float32)
    p[1:6, 1:6] = 0.9  # 25 px
    p[10:18, 10:18] = 0.9  # 64 px
    region = blood_region(p)
    assert region.sum() == 64 and not region[1:6, 1:6].any()


def test_region_below_gamma_b_is_rejected():
    p = np.zeros((10, 10), np.float32)
    p[0:4, 0:4] = 0.9  # 16 px < 20
    assert blood_region(p) is None
    assert blood_region(p, RegionParams(gamma_b=16)).sum() == 16


def test_threshold_is_strict_and_closing_fills_a_pinhole():
    p = np.full((9, 9), 0.5, np.float32)
    assert blood_region(p) is None  # 0.5 is not > 0.5
    p[:] = 0.8
    p[4, 4] = 0.1  # a one-pixel hole is closed by the dilation and erosion
    assert blood_region(p).sum() == 81


def test_largest_component_empty_and_connectivity():
    assert not largest_component(np.zeros((3, 3), bool)).any()
    diagonal = np.eye(3, dtype=bool)
    assert largest_component(diagonal, 8).sum() == 3
    assert largest_component(diagonal, 4).sum() == 1


@settings(max_examples=50)
@given(arrays(np.float32, (12, 12), elements=st.floats(0, 1, width=32)))
def test_region_is_connected_and_large_enough(prob):
    region = blood_region(prob)
    if region is not None:
        assert region.sum() >= 20
        assert largest_component(region).sum() == region.sum()


def test_bad_input():
    with pytest.raises(ValueError, match="2-D"):
        blood_region(np.zeros((4, 4, 3)))
    with pytest.raises(ValueError):
        RegionParams(gamma_b=0)
    with pytest.raises(ValueError):
        RegionParams(threshold=1.0)
