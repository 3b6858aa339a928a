"""sim.composite: a simulated bleed laid over (real) frames, fixed to the tissue, with exact
truth. Synthetic frames (a tissue texture seen through a window moving by a known translation)
need nothing beside the project; one test runs on a real clip from ../shared/data/real/."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim.appearance import tissue_colour
from sim.composite import (
    CompositeConfig,
    border_mask,
    composite_bleed,
    estimate_motion,
    measure_motion,
)
from tests.samples import missing

SHAPE = (120, 160)
FRAMES = 24
STEP_RC = (0.5, 1.5)  # the view's translation, (row, col) px a frame
CONFIG = CompositeConfig(start_fraction=0.25, instruments=False)


def _canvas() -> np.ndarray:
    rng, tex = np.random.default_rng(5), np.random.default_rng(6)
    colour = tissue_colour(rng, tex, (220, 260), 0.5)
    return np.clip(230.0 * colour, 0, 255).astype(np.uint8)


def _frames(step_rc=STEP_RC, border: bool = False) -> list[np.ndarray]:
    """FRAMES views of the canvas; frame t shows canvas point p at p - (40, 40) - t step."""
    canvas, out = _canvas(), []
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    circle = np.hypot(rows - SHAPE[0] / 2, cols - SHAPE[1] / 2) > 0.46 * SHAPE[1]
    for t in range(FRAMES):
        shift = np.float64([[1, 0, -40 - t * step_rc[1]], [0, 1, -40 - t * step_rc[0]]])
        frame = cv2.warpAffine(canvas, shift, SHAPE[::-1], flags=cv2.INTER_LINEAR)
        if border:
            frame[circle] = 5
        out.append(frame)
    return out


@pytest.fixture(scope="module")
def still():
    return composite_bleed(_frames((0.0, 0.0)), seed=3, config=CONFIG)


@pytest.fixture(scope="module")
def moving():
    return composite_bleed(_frames(), seed=3, config=CONFIG)


def test_truth_empty_before_the_bleed_then_grows(still):
    share = still.masks.reshape(FRAMES, -1).mean(axis=1)
    assert still.start_frame == round(0.25 * FRAMES)
    assert not still.masks[:still.start_frame].any()
    assert share[still.start_frame] > 0
    assert share[-1] > 2 * share[still.start_frame] and share[-1] > 0.02
    # The front spreads: never a frame with much less blood than the one before.
    assert np.all(np.diff(share[still.start_frame:]) > -0.002)


def test_composite_is_the_real_frame_outside_the_blood(moving):
    real = _frames()
    for t in range(FRAMES):
        outside = ~moving.masks[t]
        np.testing.assert_array_equal(moving.frames[t][outside], real[t][outside])
    inside = moving.masks[-1]
    # Where blood lies the picture changes: darker, redder.
    blood, tissue = moving.frames[-1][inside].astype(float), real[-1][inside].astype(float)
    assert blood.mean() < tissue.mean() - 20
    assert (blood[:, 2] - blood[:, 1]).mean() > (tissue[:, 2] - tissue[:, 1]).mean()


def test_never_blood_on_the_scope_border():
    frames = _frames(border=True)
    border = border_mask(frames)
    circle = frames[0].max(axis=2) < 24
    assert border[circle].all() and border.mean() < circle.mean() + 0.05
    composite = composite_bleed(frames, seed=3, config=CONFIG)
    assert composite.masks[-1].mean() > 0.01
    assert not (composite.masks & border).any()
    assert composite.hidden[:, border].all()


def test_motion_is_estimated_within_half_a_pixel():
    camera = estimate_motion(_frames())
    for t in range(FRAMES):
        np.testing.assert_allclose(camera[t, :, :2], np.eye(2), atol=0.01)
        np.testing.assert_allclose(camera[t, :, 2], [-t * STEP_RC[1], -t * STEP_RC[0]],
                                   atol=0.5)


def test_blood_moves_with_the_view(still, moving):
    """The bleed on the moving view is the bleed on the still one, carried by the view's
    motion: its truth, shifted back, matches within a pixel."""
    for t in range(still.start_frame + 2, FRAMES):
        shift = np.float64([[1, 0, t * STEP_RC[1]], [0, 1, t * STEP_RC[0]]])
        back = cv2.warpAffine(moving.masks[t].view(np.uint8), shift, SHAPE[::-1],
                              flags=cv2.INTER_NEAREST, borderValue=255)
        seen = back != 255  # the part of the still view the moving one shows
        a, b = back.astype(bool) & seen, still.masks[t] & seen
        grow = np.ones((3, 3), np.uint8)
        for one, other in ((a, b), (b, a)):
            near = cv2.dilate(other.view(np.uint8), grow).view(bool)
            assert not (one & seen & ~near)[1:-1, 1:-1].any(), t  # within a pixel
        if (a | b).sum() < 300:
            continue
        ra, ca = np.nonzero(a)
        rb, cb = np.nonzero(b)
        assert abs(ra.mean() - rb.mean()) < 1.0 and abs(ca.mean() - cb.mean()) < 1.0, t


def _with_a_cut(at: int) -> list[np.ndarray]:
    """_frames(), from frame `at` on of another tissue: a cut no motion connects."""
    frames = _frames()
    other = cv2.flip(_canvas(), -1)[70:70 + SHAPE[0], 90:90 + SHAPE[1]]
    return frames[:at] + [np.ascontiguousarray(other)] * (FRAMES - at)


def test_a_cut_ends_the_composite():
    """Blood is fixed to the tissue: where the next view cannot be connected to the last,
    the composite ends, and says where; carried on (end_at_cut off) it would be pasted
    onto tissue it never ran over."""
    frames = _with_a_cut(16)
    _, measured = measure_motion(frames)
    assert measured[:16].all() and not measured[16]
    cut = composite_bleed(frames, seed=3, config=CONFIG)
    assert cut.cut_at == 16 and cut.clip_frames == FRAMES
    assert cut.frames.shape[0] == cut.masks.shape[0] == cut.camera.shape[0] == 16
    assert cut.start_frame == round(0.25 * 16) and cut.masks[-1].any()
    whole = composite_bleed(_frames(), seed=3, config=CONFIG)
    assert whole.cut_at is None and whole.clip_frames == FRAMES == len(whole.frames)
    pasted = composite_bleed(frames, seed=3, config=CompositeConfig(
        start_fraction=0.25, instruments=False, end_at_cut=False))
    assert pasted.cut_at is None and len(pasted.frames) == FRAMES
    assert pasted.masks[FRAMES - 1].any()  # the stream drawn on the unrelated view


def test_a_known_camera_is_used_as_given(still):
    frames = _frames()
    camera = estimate_motion(frames)
    again = composite_bleed(frames, seed=3, config=CONFIG, camera=camera)
    np.testing.assert_array_equal(again.camera, camera)
    with pytest.raises(ValueError, match="camera must be"):
        composite_bleed(frames, seed=3, camera=camera[:3])


def test_bad_input():
    frames = _frames()
    with pytest.raises(ValueError, match="at least 2 frames"):
        composite_bleed(frames[:1])
    with pytest.raises(ValueError, match="uint8"):
        composite_bleed([frames[0], frames[1].astype(np.float32)])
    with pytest.raises(ValueError, match="start_fraction"):
        CompositeConfig(start_fraction=1.0)


REAL_CLIP = "lap_blood_oozing_desmoke-lap_input16.avi"  # 25 connected frames, then a jump
STILLS_CLIP = "lap_smoke_nobleed_desmoke-lap_input9.avi"  # sampled stills: no two connected


@pytest.mark.slow  # over 2.4 s: the full suite only (make check keeps the quick ones)
def test_on_a_real_clip(tmp_path):
    """A real clip (instruments, haze, a moving view, 256x256): truth and picture agree,
    the bleed is scored, and `clearfield sim composite` writes it; a clip of sampled stills
    gets no composite that is scored, and says why."""
    from app.cli import main
    from app.lab.composite_bench import (
        MIN_COMPOSITE_FRAMES,
        composite_clip,
        score_composite,
        unscored,
    )
    from app.lab.real_bench import SHARED_REAL

    path, stills = SHARED_REAL / REAL_CLIP, SHARED_REAL / STILLS_CLIP
    for clip in (path, stills):
        if not clip.is_file():
            missing(f"real clip not found: {clip}")
    composite, fps = composite_clip(path, frames=20)
    assert composite.frames.shape == (20, 256, 256, 3) and fps > 0
    assert composite.cut_at is None and unscored(composite) is None
    assert not composite.masks[:composite.start_frame].any()
    assert composite.masks[-1].mean() > 0.02
    assert not (composite.masks & composite.hidden).any()
    scored = score_composite(composite)
    assert 0.0 <= scored["composite_iou"] <= 1.0 and 0.0 <= scored["composite_outside"] <= 1.0
    assert scored["composite_frames"] == 20 and len(scored["per_frame"]["iou"]) == 20
    sampled, _ = composite_clip(stills, frames=30)
    assert sampled.cut_at is not None and len(sampled.frames) < MIN_COMPOSITE_FRAMES
    assert "not video" in unscored(sampled)
    out = tmp_path / "composite"
    assert main(["sim", "composite", str(path), "--out", str(out), "--frames", "12"]) == 0
    with np.load(out / "truth.npz") as truth:
        assert truth["masks"].shape == (12, 256, 256)
        np.testing.assert_array_equal(truth["frames"], np.arange(12))
    capture = cv2.VideoCapture(str(out / "composite.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
