import numpy as np
import pytest

from sim.scenes import DETECTION_SCENES, SCENES, build_terrain, get_scene


@pytest.mark.parametrize("name", list(SCENES))
def test_every_scene_builds_a_closed_deterministic_terrain(name):
    scene = get_scene(name)
    terrain = build_terrain(scene, seed=3)
    assert terrain.shape == scene.shape and terrain.dtype == np.float64
    assert np.isfinite(terrain).all()
    np.testing.assert_array_equal(terrain, build_terrain(scene, seed=3))
    assert not np.array_equal(terrain, build_terrain(scene, seed=4))
    border = np.concatenate([terrain[0], terrain[-1], terrain[:, 0], terrain[:, -1]])
    assert border.min() > np.percentile(terrain, 50)  # walls: a closed cavity
    for injection in scene.injections.values():
        x, y = injection.xy_mm
        assert 0 < x < scene.size_mm[0] and 0 < y < scene.size_mm[1]


def test_the_cavity_is_lowest_near_its_bottom_left_injection_point():
    scene = get_scene("cavity")
    terrain = build_terrain(scene)
    assert list(scene.injections) == ["top-left", "top-right", "bottom-left", "bottom-right"]
    height_at = {}
    for name, injection in scene.injections.items():
        x, y = injection.xy_mm
        height_at[name] = terrain[int(y / scene.cell_mm), int(x / scene.cell_mm)]
    assert min(height_at, key=height_at.get) == "bottom-left"
    low_row, low_col = np.unravel_index(np.argmin(terrain), terrain.shape)
    assert low_row > terrain.shape[0] / 2 and low_col < terrain.shape[1] / 2


def test_six_detection_scenes():
    assert len(DETECTION_SCENES) == 6 and set(DETECTION_SCENES) <= set(SCENES)


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match="cavity, channel"):
        get_scene("kidney")
    with pytest.raises(ValueError, match="top-left, top-right, bottom-left, bottom-right"):
        get_scene("cavity").injection("middle")
