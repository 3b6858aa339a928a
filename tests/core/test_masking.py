import numpy as np
import pytest

from core.masking import project_points, shaft_silhouette

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def test_project_points_known_values():
    pixels = project_points(np.array([[0.0, 0.0, 100.0], [10.0, -20.0, 100.0]]), K)
    np.testing.assert_allclose(pixels, [[239.5, 319.5], [139.5, 369.5]])
    with pytest.raises(ValueError, match="behind"):
        project_points(np.array([[0.0, 0.0, -1.0]]), K)


def test_a_vertical_shaft_covers_its_column_with_the_margin():
    mask = shaft_silhouette(np.array([0.0, -50.0, 100.0]), np.array([0.0, 50.0, 100.0]), 2.0,
                            K, (480, 640), margin_px=5.0)
    half = 2.0 * 500.0 / 100.0 + 5.0  # 15 px each side
    row = mask[239]
    cols = np.flatnonzero(row)
    assert abs(cols.min() - (319.5 - half)) <= 1.5 and abs(cols.max() - (319.5 + half)) <= 1.5
    assert mask[:, 319].all() and not mask[:, :290].any()  # it spans the whole height


def test_the_part_behind_the_camera_is_clipped():
    mask = shaft_silhouette(np.array([0.0, 0.0, -50.0]), np.array([0.0, 40.0, 100.0]), 2.0, K,
                            (480, 640))
    assert mask.any() and not mask[:239].any()
    assert not shaft_silhouette(np.array([0.0, 0, -5.0]), np.array([1.0, 0, -1.0]), 2.0, K,
                                (480, 640)).any()
