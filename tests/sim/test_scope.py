import dataclasses

import cv2
import numpy as np
import pytest

from sim.field import SurgicalField
from sim.scope import (
    MOTION_SCENES,
    MovingScope,
    camera_matrix,
    get_motion_scene,
    motion_frames,
    scope_pose,
    view_corners_mm,
)

W, H = 160, 120  # small and fast; the motions scale with the size


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _frames(scope: MovingScope, n: int) -> list:
    return [scope.next_frame() for _ in range(n)]


def _twin(name: str, **changes) -> MovingScope:
    """The same scene and seed with parts of it taken away (no instruments, no haze)."""
    scope = MovingScope(name, seed=3, width=W, height=H)
    scope.spec = dataclasses.replace(scope.spec, **changes)
    return scope


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="pan, roll-zoom"):
        MovingScope("orbit")
    with pytest.raises(ValueError, match="64"):
        MovingScope("pan", width=63, height=120)
    with pytest.raises(ValueError, match="64"):
        MovingScope("pan", width=160, height=48)


def test_frames_are_deterministic_and_well_formed():
    a = _frames(MovingScope("suction-irrigator", seed=5, width=W, height=H), 12)
    b = _frames(MovingScope("suction-irrigator", seed=5, width=W, height=H), 12)
    c = _frames(MovingScope("suction-irrigator", seed=6, width=W, height=H), 12)
    for fa, fb in zip(a, b, strict=True):
        assert np.array_equal(fa.image, fb.image) and np.array_equal(fa.mask, fb.mask)
        assert np.array_equal(fa.camera, fb.camera)
    assert not np.array_equal(a[-1].image, c[-1].image)
    last = a[-1]
    assert [f.index for f in a] == list(range(12))
    assert last.image.shape == (H, W, 3) and last.image.dtype == np.uint8
    assert last.mask.shape == (H, W) and last.mask.dtype == bool
    assert last.instrument_mask.shape == (H, W) and last.instrument_mask.dtype == bool
    assert last.camera.shape == (2, 3) and last.camera.dtype == np.float64


def test_motion_frames_matches_the_scope():
    images, truth = motion_frames("reposition", frames=6, seed=2, width=W, height=H)
    frames = _frames(MovingScope("reposition", seed=2, width=W, height=H), 6)
    assert sorted(truth) == list(range(6)) and len(images) == 6
    assert np.array_equal(images[5], frames[5].image) and np.array_equal(truth[5], frames[5].mask)


@pytest.mark.parametrize("name", MOTION_SCENES)
def test_blood_is_in_view_after_twenty_frames(name):
    frames = _frames(MovingScope(name, seed=1, width=W, height=H), 24)
    assert all(f.mask.mean() > 0.02 for f in frames[20:])
    assert frames[23].mask.sum() > frames[8].mask.sum()  # it spreads


@pytest.mark.parametrize("size", [(640, 480), (1920, 1080), (W, H)])
def test_the_view_stays_on_the_field(size):
    width, height = size
    for name in MOTION_SCENES:
        kind = get_motion_scene(name).scope
        for seed in range(6):
            for t in range(0, 300, 3):
                pose = scope_pose(kind, t / 30.0, seed)
                corners = view_corners_mm(camera_matrix(pose, (120.0, 90.0), width, height),
                                          (120.0, 90.0), width, height)
                assert corners.min() >= 0.0 and (corners <= [120.0, 90.0]).all(), (name, t)


def test_camera_maps_the_still_view_onto_the_frame():
    # A still scope's own render of the whole field at the output size, warped by `camera`,
    # is the moving scope's truth; with another frame's camera it is not.
    scope = MovingScope("pan", seed=4, width=2 * W, height=2 * H)
    still = SurgicalField(scope.field.scene, seed=4, width=2 * W,
                          height=2 * H)
    for _ in range(40):
        frame, base = scope.next_frame(), still.next_frame()
    warped = cv2.warpAffine(base.mask.view(np.uint8), frame.camera, (2 * W, 2 * H),
                            flags=cv2.INTER_NEAREST) > 0
    wrong = cv2.warpAffine(base.mask.view(np.uint8), scope.camera_at(0), (2 * W, 2 * H),
                           flags=cv2.INTER_NEAREST) > 0
    assert frame.mask.mean() > 0.1
    assert _iou(warped, frame.mask) > 0.95
    assert _iou(wrong, frame.mask) < 0.85
    shift = frame.camera[:, 2] - scope.camera_at(0)[:, 2]
    assert np.hypot(*shift) > 0.1 * W  # it did pan


def test_roll_zoom_is_a_rolling_zooming_similarity():
    scope = MovingScope("roll-zoom", width=W, height=H)
    linear = np.array([scope.camera_at(t)[:, :2] for t in range(61)])
    scale = np.sqrt(np.abs(np.linalg.det(linear)))
    roll = np.degrees(np.arctan2(linear[:, 1, 0], linear[:, 0, 0]))
    assert np.allclose(linear[:, 0, 0], linear[:, 1, 1]) and np.allclose(
        linear[:, 0, 1], -linear[:, 1, 0])
    assert scale.max() / scale.min() == pytest.approx(1.44, abs=0.03)  # 1.2 in, 1/1.2 out
    assert 17.0 < np.abs(roll).max() <= 18.0


def test_reposition_jumps_then_holds():
    scope = MovingScope("reposition", width=640, height=480)
    centres = np.array([scope.camera_at(t)[:, 2] for t in range(61)])
    steps = np.hypot(*np.diff(centres, axis=0).T)
    moving = np.nonzero(steps > 1e-6)[0]
    assert 3 <= len(moving) <= 5 and moving.max() - moving.min() <= 4
    assert 0.10 * 640 < np.hypot(*(centres[-1] - centres[0])) < 0.15 * 640


def test_opaque_instruments_are_cut_out_of_the_truth_and_touch_nothing_else():
    frames = _frames(_twin("grasper"), 40)
    bare = _frames(_twin("grasper", instruments=()), 40)
    covered_blood = 0
    for f, b in zip(frames, bare, strict=True):
        assert not (f.mask & f.instrument_mask).any()
        assert np.array_equal(f.mask, b.mask & ~f.instrument_mask)
        assert np.array_equal(f.image[~f.instrument_mask], b.image[~f.instrument_mask])
        covered_blood += (b.mask & f.instrument_mask).sum()
    assert sum(f.instrument_mask.any() for f in frames) > 25
    assert covered_blood > 100  # the grasper did cross blood


def test_the_water_jet_changes_the_image_not_the_truth():
    frames = _frames(_twin("suction-irrigator", instruments=("irrigator",)), 40)
    bare = _frames(_twin("suction-irrigator", instruments=()), 40)
    blood_under_water = 0
    for f, b in zip(frames, bare, strict=True):
        lost = b.mask & ~f.mask
        assert not (lost & ~f.instrument_mask).any()  # only the nozzle hides blood
        wet = f.instrument_mask & f.mask
        blood_under_water += wet.sum()
        if wet.sum() > 20:
            change = np.abs(f.image[wet].astype(int) - b.image[wet].astype(int)).mean()
            assert change > 15
    assert blood_under_water > 100


@pytest.mark.parametrize("name", ["smoke", "fog"])
def test_haze_changes_the_image_not_the_truth(name):
    frames = _frames(_twin(name), 40)
    bare = _frames(_twin(name, haze=None), 40)
    assert all(np.array_equal(f.mask, b.mask) for f, b in zip(frames, bare, strict=True))
    assert not frames[-1].instrument_mask.any()
    before = np.abs(frames[3].image.astype(int) - bare[3].image.astype(int)).mean()
    during = np.abs(frames[38].image.astype(int) - bare[38].image.astype(int)).mean()
    assert before < 1.0 and during > 8.0
