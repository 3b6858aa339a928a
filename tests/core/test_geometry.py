import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.geometry import (
    CameraModel,
    apply,
    invert,
    lift_path,
    lift_pixels,
    make_transform,
    perturb,
    project,
    stereo_depth,
)

K = np.array([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
CAMERA = CameraModel.from_matrix(K, 640, 480)

finite = st.floats(-100.0, 100.0, allow_nan=False)
vectors = st.tuples(finite, finite, finite).map(np.array)
rotvecs = st.tuples(*[st.floats(-3.0, 3.0)] * 3).map(np.array)


def rotation(rotvec):
    return cv2.Rodrigues(np.asarray(rotvec, float).reshape(3, 1))[0]


def angle_deg(R):
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def test_camera_model_validates_and_is_read_only():
    assert CAMERA.shape == (480, 640)
    with pytest.raises(ValueError):
        CAMERA.K[0, 0] = 1.0
    for bad in (np.eye(2), np.diag([0.0, 1.0, 1.0]), K * 2, np.full((3, 3), np.nan)):
        with pytest.raises(ValueError):
            CameraModel.from_matrix(bad, 640, 480)
    with pytest.raises(ValueError):
        CameraModel.from_matrix(K, 0, 480)


def test_lift_known_pixels():
    depth = np.full((480, 640), 100.0)
    depth[40, 420] = 50.0
    points, kept = lift_pixels(np.array([[240, 320], [40, 420], [480 - 1, 0]]), depth, CAMERA)
    assert kept.all()
    np.testing.assert_allclose(points[0], [0.0, 0.0, 100.0])
    # x = (420 - 320) / 500 * 50 = 10, y = (40 - 240) / 400 * 50 = -25
    np.testing.assert_allclose(points[1], [10.0, -25.0, 50.0])
    # x = (0 - 320) / 500 * 100 = -64, y = (479 - 240) / 400 * 100 = 59.75
    np.testing.assert_allclose(points[2], [-64.0, 59.75, 100.0])


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 479), st.integers(0, 639), st.floats(1.0, 500.0)),
                min_size=1, max_size=20))
def test_lift_then_project_round_trip(samples):
    pixels = np.array([s[:2] for s in samples])
    depth = np.full((480, 640), np.nan)
    depth[pixels[:, 0], pixels[:, 1]] = [s[2] for s in samples]
    points, kept = lift_pixels(pixels, depth, CAMERA)
    assert kept.all()
    np.testing.assert_allclose(project(points, CAMERA), pixels, atol=1e-9)
    np.testing.assert_allclose(points[:, 2], depth[pixels[:, 0], pixels[:, 1]])


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 479.0), st.floats(0.0, 639.0), st.floats(10.0, 300.0))
def test_project_then_lift_lands_within_half_a_pixel(row, col, z):
    x, y = (col - 320) / 500 * z, (row - 240) / 400 * z  # a point that projects to (row, col)
    point = np.array([[x, y, z]])
    np.testing.assert_allclose(project(point, CAMERA), [[row, col]], atol=1e-9)
    pixel = np.round(project(point, CAMERA)).astype(int)
    depth = np.full((480, 640), z)
    lifted, _ = lift_pixels(pixel, depth, CAMERA)
    assert abs(lifted[0, 2] - z) < 1e-9
    assert abs(lifted[0, 0] - x) <= 0.5 * z / 500 + 1e-9
    assert abs(lifted[0, 1] - y) <= 0.5 * z / 400 + 1e-9


def test_project_marks_points_behind_the_camera():
    assert np.isnan(project(np.array([[0.0, 0.0, -1.0]]), CAMERA)).all()


@settings(max_examples=60, deadline=None)
@given(rotvecs, vectors, rotvecs, vectors, st.lists(vectors, min_size=1, max_size=5))
def test_transform_identities(r1, t1, r2, t2, points):
    T1, T2 = make_transform(rotation(r1), t1), make_transform(rotation(r2), t2)
    p = np.array(points)
    np.testing.assert_allclose(invert(invert(T1)), T1, atol=1e-9)
    np.testing.assert_allclose(T1 @ invert(T1), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(apply(invert(T1), apply(T1, p)), p, atol=1e-9)
    np.testing.assert_allclose(apply(T1 @ T2, p), apply(T1, apply(T2, p)), atol=1e-9)
    # One point and a batch may round differently (seen: -1e-40 against 0).
    np.testing.assert_allclose(apply(T1, p[0]), apply(T1, p)[0], atol=1e-12)


def test_make_transform_rejects_non_rotations():
    for bad in (np.diag([1.0, 1.0, -1.0]), 2 * np.eye(3), np.ones((3, 3))):
        with pytest.raises(ValueError):
            make_transform(bad, np.zeros(3))
    with pytest.raises(ValueError):
        apply(np.eye(4), np.zeros((4, 2)))


@settings(max_examples=60, deadline=None)
@given(rotvecs, vectors, st.floats(0.0, 20.0), st.floats(0.0, 50.0), st.integers(0, 2**31))
def test_perturb_gives_the_asked_error(r, t, rotation_deg, translation_mm, seed):
    T = make_transform(rotation(r), t)
    spoilt = perturb(T, rotation_deg, translation_mm, rng=seed)
    assert angle_deg(spoilt[:3, :3] @ T[:3, :3].T) == pytest.approx(rotation_deg, abs=1e-4)
    assert np.linalg.norm(spoilt[:3, 3] - T[:3, 3]) == pytest.approx(translation_mm, abs=1e-9)
    in_metres = perturb(T, rotation_deg, translation_mm, rng=seed, length_unit="m")
    assert np.linalg.norm(in_metres[:3, 3] - T[:3, 3]) == pytest.approx(1e-3 * translation_mm)


def test_perturb_along_a_given_axis_and_direction():
    spoilt = perturb(np.eye(4), 90.0, 3.0, axis=[0, 0, 2], direction=[1, 0, 0])
    np.testing.assert_allclose(spoilt[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(spoilt[:3, 3], [3.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        perturb(np.eye(4), 1.0, 1.0)  # neither an rng nor an axis
    with pytest.raises(ValueError):
        perturb(np.eye(4), -1.0, 0.0, rng=0)
    np.testing.assert_array_equal(perturb(np.eye(4), 0.0, 0.0), np.eye(4))


def path_depth(values):
    """A path along row 100 with the given depths at its pixels."""
    pixels = np.array([[100, 300 + i] for i in range(len(values))])
    depth = np.full((480, 640), 80.0)
    depth[pixels[:, 0], pixels[:, 1]] = values
    return pixels, depth


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 0.0, -5.0, 1e4, 1.0])
def test_invalid_depth_inside_a_path_is_interpolated(bad):
    pixels, depth = path_depth([50.0, bad, bad, 80.0, 90.0])
    points, kept = lift_path(pixels, depth, CAMERA, min_depth=10.0, max_depth=1000.0)
    assert kept.all()
    np.testing.assert_allclose(points[:, 2], [50.0, 60.0, 70.0, 80.0, 90.0])
    np.testing.assert_allclose(project(points, CAMERA), pixels, atol=1e-9)  # on its own ray
    points, kept = lift_path(pixels, depth, CAMERA, 10.0, 1000.0, interpolate=False)
    assert kept.tolist() == [True, False, False, True, True]
    np.testing.assert_allclose(points[:, 2], [50.0, 80.0, 90.0])


def test_invalid_depth_at_the_ends_is_dropped():
    pixels, depth = path_depth([np.nan, 0.0, 50.0, np.inf, 70.0, np.nan])
    points, kept = lift_path(pixels, depth, CAMERA, 1.0, 500.0)
    assert kept.tolist() == [False, False, True, True, True, False]
    np.testing.assert_allclose(points[:, 2], [50.0, 60.0, 70.0])
    points, kept = lift_pixels(pixels, depth, CAMERA)
    assert kept.tolist() == [False, False, True, False, True, False] and len(points) == 2


def test_a_path_without_valid_depth_is_empty():
    pixels, depth = path_depth([np.nan, 0.0, np.inf, 2000.0])
    points, kept = lift_path(pixels, depth, CAMERA, 1.0, 500.0)
    assert points.shape == (0, 3) and not kept.any()


def test_lift_rejects_bad_input():
    depth = np.full((480, 640), 80.0)
    for pixels in (np.array([[480, 0]]), np.array([[0, -1]]), np.zeros((2, 3), int),
                   np.array([[1.5, 2.0]])):
        with pytest.raises(ValueError):
            lift_path(pixels, depth, CAMERA)
    with pytest.raises(ValueError):
        lift_pixels(np.array([[0, 0]]), np.zeros((240, 320)), CAMERA)


def test_stereo_depth_recovers_a_textured_plane():
    f, baseline_mm, depth_mm = 300.0, 5.0, 57.0
    camera = CameraModel.from_matrix([[f, 0, 160], [0, f, 120], [0, 0, 1]], 320, 240)
    disparity = f * baseline_mm / depth_mm  # 26.3 px
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (240, 400)).astype(np.float32), (0, 0), 1.0)
    cols, rows = np.meshgrid(np.arange(320, dtype=np.float32), np.arange(240, dtype=np.float32))
    # A point at left column u appears at u - disparity on the right: right(u) = left(u + d).
    left = cv2.remap(texture, cols + 40, rows, cv2.INTER_LINEAR)
    right = cv2.remap(texture, cols + 40 + np.float32(disparity), rows, cv2.INTER_LINEAR)
    left, right = (cv2.cvtColor(np.clip(i, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
                   for i in (left, right))
    depth = stereo_depth(left, right, camera, baseline_mm, num_disparities=48, block_size=5)
    assert depth.shape == (240, 320) and depth.dtype == np.float32
    assert np.isnan(depth[:, :48]).all()  # the right camera cannot see the left margin
    interior = depth[10:-10, 60:-10]
    assert np.isfinite(interior).mean() > 0.95
    error = np.abs(interior[np.isfinite(interior)] - depth_mm) / depth_mm
    assert np.median(error) < 0.02 and np.mean(error < 0.04) > 0.95


def test_stereo_depth_rejects_bad_input():
    image = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(ValueError):
        stereo_depth(image, image, CAMERA, 0.0)
    with pytest.raises(ValueError):
        stereo_depth(image, image, CAMERA, 5.0, num_disparities=40)
    with pytest.raises(ValueError):
        stereo_depth(image, image[:240], CAMERA, 5.0)


def test_a_resized_camera_sees_each_point_where_the_resized_image_shows_it():
    """cv2.resize's pixel centres: the centre of input pixel c lands at (c + 0.5) s - 0.5."""
    from core.geometry import CameraModel

    big = CameraModel(np.array([[1400.0, 0.0, 959.5], [0.0, 1400.0, 539.5], [0, 0, 1]]),
                      1920, 1080)
    small = big.resized(640, 480)
    assert (small.width, small.height) == (640, 480)
    point = np.array([12.0, -7.0, 90.0])
    col_big = big.K[0, 0] * point[0] / point[2] + big.K[0, 2]
    row_big = big.K[1, 1] * point[1] / point[2] + big.K[1, 2]
    col = small.K[0, 0] * point[0] / point[2] + small.K[0, 2]
    row = small.K[1, 1] * point[1] / point[2] + small.K[1, 2]
    assert col == pytest.approx((col_big + 0.5) / 3 - 0.5)
    assert row == pytest.approx((row_big + 0.5) * 480 / 1080 - 0.5)
    assert small.K[0, 2] == pytest.approx(319.5) and small.K[1, 2] == pytest.approx(239.5)
