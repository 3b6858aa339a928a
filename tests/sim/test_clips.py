"""Tests for the procedural bleeding clips (sim.clips)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim.clips import CLIP_NAMES, Clip, ClipSpec, make_clip, write_clip

H, W, T = 240, 320, 61
_KERNEL = np.ones((5, 5), np.uint8)


@pytest.fixture(scope="module")
def clips() -> dict[str, Clip]:
    return {name: make_clip(ClipSpec(name, frames=T, height=H, width=W)) for name in CLIP_NAMES}


def _grow(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), _KERNEL, iterations=iterations).astype(bool)


def _shrink(mask: np.ndarray) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), _KERNEL).astype(bool)


def _static_tissue(clip: Clip) -> np.ndarray:
    """(H, W) bool: never blood (with a margin), never near saturation, reddish (not grey metal)."""
    never_blood = ~_grow(clip.masks[-1], 2)
    unsaturated = clip.frames.max(axis=(0, 3)) < 230
    sat = cv2.cvtColor(clip.frames[0], cv2.COLOR_BGR2HSV)[..., 1]
    return never_blood & unsaturated & (sat > 60)


def _gain_corrected_diff(clip: Clip, t: int, ref: np.ndarray) -> np.ndarray:
    """(H, W) grey frame t+1 minus frame t scaled by the global gain ratio measured on `ref`."""
    a = clip.frames[t].astype(np.float32).mean(-1)
    b = clip.frames[t + 1].astype(np.float32).mean(-1)
    ratio = np.median(b[ref] / np.maximum(a[ref], 1.0))
    return b - ratio * a


@pytest.mark.parametrize("name", CLIP_NAMES)
def test_shapes_and_dtypes(clips, name):
    clip = clips[name]
    assert clip.frames.shape == (T, H, W, 3) and clip.frames.dtype == np.uint8
    assert clip.masks.shape == (T, H, W) and clip.masks.dtype == np.bool_
    assert clip.spec.name == name


def test_deterministic_and_seeded():
    spec = ClipSpec("pool", frames=6, height=96, width=128, seed=3)
    a, b = make_clip(spec), make_clip(spec)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.masks, b.masks)
    c = make_clip(ClipSpec("pool", frames=6, height=96, width=128, seed=4))
    assert not np.array_equal(a.frames, c.frames)


@pytest.mark.parametrize("name", CLIP_NAMES)
def test_mask_grows_from_a_source_to_a_sizeable_region(clips, name):
    masks = clips[name].masks
    assert masks[6].any(), "blood should appear within the first few frames"
    assert masks[0].mean() < 0.01
    assert all((masks[t] <= masks[t + 1]).all() for t in range(T - 1)), "mask must only grow"
    assert 0.03 < masks[-1].mean() < 0.40


def _chroma(frame: np.ndarray) -> np.ndarray:
    """(H, W, 2) float hue and saturation; red moved from the 0/180 hue wrap to the middle."""
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV).astype(np.float32)
    return np.stack([(hsv[..., 0] + 90) % 180, hsv[..., 1]], axis=-1)


@pytest.mark.parametrize("name", CLIP_NAMES)
def test_static_stains_share_the_blood_colour(clips, name):
    """Colour alone cannot separate fresh blood: static pixels never in any mask look like it."""
    clip = clips[name]
    chroma = _chroma(clip.frames[-1])
    lo, hi = np.percentile(chroma[_shrink(clip.masks[-1])], [25, 75], axis=0)  # typical blood
    outside = ~_grow(clip.masks[-1])  # the masks only grow: never blood in any frame
    blood_like = np.all((chroma >= lo) & (chroma <= hi), axis=-1)
    stains, fresh = (blood_like & outside).mean(), (blood_like & ~outside).mean()
    assert stains > 0.002, f"only {stains:.2%} of the image is blood-coloured static stain"
    assert stains > 0.1 * fresh, f"stains {stains:.2%} vs fresh blood {fresh:.2%} of the image"
    # They are static: the same places look like blood in the first frame already.
    first = _chroma(clip.frames[0])
    first_like = np.all((first >= lo) & (first <= hi), axis=-1)
    assert (_grow(first_like) & blood_like & outside).sum() > 0.8 * (blood_like & outside).sum()


@pytest.mark.parametrize("name", CLIP_NAMES)
def test_lighting_flickers(clips, name):
    clip = clips[name]
    region = _static_tissue(clip)
    means = clip.frames[:, region].astype(np.float32).mean(axis=(1, 2))
    assert (means.max() - means.min()) / means.mean() > 0.02
    assert (means.max() - means.min()) / means.mean() < 0.30


@pytest.mark.parametrize("name", CLIP_NAMES)
def test_static_tissue_changes_only_by_noise_and_flicker(clips, name):
    clip = clips[name]
    region = _static_tissue(clip)
    assert region.mean() > 0.3
    for t in range(5, T - 1, 5):
        d = np.abs(_gain_corrected_diff(clip, t, region))[region]
        # Grey-level noise of a channel mean: sigma ~2.5-3 / sqrt(3) per frame, x sqrt(2) diff.
        assert np.median(d) < 2.5, f"frame {t}: median residual {np.median(d):.2f}"
        assert np.percentile(d, 99) < 10.0, f"frame {t}: p99 residual {np.percentile(d, 99):.2f}"


@pytest.mark.parametrize("name", CLIP_NAMES)
def test_blood_surface_texture_moves(clips, name):
    clip = clips[name]
    region = _static_tissue(clip)
    ratios = []
    for t in range(30, T - 1, 3):
        d = np.abs(cv2.blur(_gain_corrected_diff(clip, t, region), (3, 3)))
        old_blood = _shrink(clip.masks[t - 15])
        ratios.append(np.median(d[old_blood]) / np.median(d[region]))
    assert np.median(ratios) > 1.8, f"inside/outside frame difference ratio {np.median(ratios):.2f}"


@pytest.mark.parametrize("name", CLIP_NAMES)
def test_geometry_scales_with_image_size(clips, name):
    small = make_clip(ClipSpec(name, frames=T, height=H // 2, width=W // 2))
    big = clips[name].masks
    assert small.masks[-1].mean() == pytest.approx(big[-1].mean(), rel=0.15)
    overlap = small.masks[-1] & big[-1, ::2, ::2]
    assert overlap.sum() > 0.8 * small.masks[-1].sum()


def test_write_clip_round_trip(tmp_path):
    clip = make_clip(ClipSpec("branching", frames=5, height=64, width=80, fps=12.0))
    out = tmp_path / "clip"
    write_clip(clip, out)
    pngs = sorted((out / "frames").glob("*.png"))
    assert [p.name for p in pngs] == [f"{t:06d}.png" for t in range(5)]
    np.testing.assert_array_equal(cv2.imread(str(pngs[3])), clip.frames[3])
    with np.load(out / "truth.npz") as truth:
        assert set(truth.files) == {"masks", "frames"}
        assert truth["masks"].dtype == np.bool_ and truth["masks"].shape == (5, 64, 80)
        assert truth["frames"].dtype == np.int64
        np.testing.assert_array_equal(truth["frames"], np.arange(5))
        np.testing.assert_array_equal(truth["masks"], clip.masks)
    cap = cv2.VideoCapture(str(out / "preview.mp4"))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (64, 80, 3)
    with pytest.raises(ValueError):
        write_clip(clip, out)


@pytest.mark.parametrize(
    "kwargs",
    [{"name": "nope"}, {"name": "pool", "frames": 1}, {"name": "pool", "height": 32},
     {"name": "pool", "width": 63}, {"name": "pool", "fps": 0.0},
     {"name": "pool", "frames": 2.5}],
)
def test_bad_spec_raises(kwargs):
    with pytest.raises(ValueError):
        ClipSpec(**kwargs)
