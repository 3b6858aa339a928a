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


def test_the_paper_phantom_is_lowest_slightly_at_its_bottom_left_point():
    # Sec. V-B: the liquid "pooled near the bottom left injection point since it was
    # slightly lower with respect to gravity than the rest of the cavity".
    scene = get_scene("paper-phantom")
    terrain = build_terrain(scene, seed=0)
    assert list(scene.injections) == ["top-left", "top-right", "bottom-left", "bottom-right"]
    height = {name: terrain[int(i.xy_mm[1] / scene.cell_mm), int(i.xy_mm[0] / scene.cell_mm)]
              for name, i in scene.injections.items()}
    assert min(height, key=height.get) == "bottom-left"
    assert max(height.values()) - min(height.values()) < 5.0  # slightly: millimetres
    floor_low = np.unravel_index(np.argmin(terrain), terrain.shape)
    assert floor_low[0] > terrain.shape[0] / 2 and floor_low[1] < terrain.shape[1] / 2
    assert scene.liquid.viscosity_mm2_s == 1.0  # dyed water, not blood


def test_the_paper_phantoms_water_runs_from_each_point_towards_the_bottom_left():
    # Each point's "direction of flow" (Fig. 4's arrows) is the floor's downhill, towards the
    # lowest corner; the liquid's centre of mass after 3 s lies on that side of the inlet.
    from sim.field import SurgicalField

    scene = get_scene("paper-phantom")
    low = np.array([0.0, scene.size_mm[1]])  # the field's bottom-left corner (x, y) mm
    for name in ("top-left", "top-right", "bottom-right"):
        field = SurgicalField(scene, name, width=160, height=120)
        field.advance(3.0)
        depth = field.fluid.depth_mm
        rows, cols = np.indices(depth.shape)
        centre = (np.array([(cols * depth).sum(), (rows * depth).sum()]) / depth.sum()
                  + 0.5) * scene.cell_mm
        inlet = np.array(scene.injection(name).xy_mm)
        downhill = (low - inlet) / np.linalg.norm(low - inlet)
        assert np.dot(centre - inlet, downhill) > 2.0, name  # mm towards the low corner
