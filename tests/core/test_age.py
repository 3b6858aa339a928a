import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.age import AgeParams, accumulate, pick_points


def test_accumulate_counts_frames_in_region():
    counts = np.zeros((2, 2), np.int32)
    region = np.array([[True, False], [True, True]])
    counts = accumulate(accumulate(counts, region), region & np.eye(2, dtype=bool))
    assert counts.tolist() == [[2, 0], [1, 2]] and counts.dtype == np.int32


def test_points_follow_the_age_gradient_of_a_stream():
    # A stream 5 px wide that grew from the left: older blood on the left.
    region = np.zeros((7, 20), bool)
    region[1:6, :] = True
    counts = np.zeros((7, 20), np.int32)
    counts[1:6, :] = np.arange(20, 0, -1)  # col 0 is oldest (20 frames)
    start, end = pick_points(counts, region)
    # The eroded stream spans rows 2-4 and cols 0-19 (the image edge does not erode).
    assert end == (3, 0)  # oldest column, deepest row of the eroded region
    assert start == (3, 19)  # newest column, middle of the stream


def test_the_end_is_the_middle_of_the_oldest_blob_not_its_edge_nearest_the_widest_part():
    # A pool (a disc of radius 18 about (20, 30)) whose oldest pixels are a 7x7 patch in its
    # left half: the source blob. Its own middle is (20, 18); the patch's pixel deepest in
    # the pool is on its right edge, (20, 21), towards the pool's middle.
    rows, cols = np.indices((41, 61))
    region = (rows - 20) ** 2 + (cols - 30) ** 2 <= 18 ** 2
    counts = region.astype(np.int32)
    counts[17:24, 15:22] = 9
    assert region[17:24, 15:22].all()
    start, end = pick_points(counts, region)
    assert end == (20, 18)
    assert counts[start] == 1


def test_eroded_region_keeps_points_off_the_edge():
    region = np.zeros((9, 9), bool)
    region[1:8, 1:8] = True
    counts = region.astype(np.int32)
    counts[1, 1] = 50  # the oldest pixel sits on the edge
    start, end = pick_points(counts, region)
    for r, c in (start, end):
        assert 2 <= r <= 6 and 2 <= c <= 6


def test_thin_region_falls_back_to_the_region_itself():
    region = np.zeros((5, 9), bool)
    region[2, 1:8] = True  # one pixel wide: the erosion empties it
    counts = np.zeros((5, 9), np.int32)
    counts[2, 1:8] = np.arange(7)
    assert pick_points(counts, region) == ((2, 1), (2, 7))


def test_deterministic_ties_and_empty_region():
    region = np.ones((6, 6), bool)
    counts = np.ones((6, 6), np.int32)
    first = pick_points(counts, region)
    assert first == pick_points(counts.copy(), region.copy())
    assert pick_points(counts, np.zeros((6, 6), bool)) is None


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        pick_points(np.zeros((3, 3), np.int32), np.zeros((3, 4), bool))
    with pytest.raises(ValueError):
        AgeParams(erosions=-1)


@settings(max_examples=100, deadline=None)
@given(arrays(bool, (8, 9)), arrays(np.int32, (8, 9), elements=st.integers(0, 50)))
def test_points_lie_in_the_region_and_end_is_no_younger_than_start(region, counts):
    points = pick_points(counts * region, region)
    if not region.any():
        assert points is None
        return
    (sr, sc), (er, ec) = points
    assert region[sr, sc] and region[er, ec]
    assert counts[er, ec] * region[er, ec] >= counts[sr, sc] * region[sr, sc]
