"""Tests for core.flow: the optical-flow backends behind FlowEstimator."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.flow import (
    FLOW_BACKENDS,
    DISFlow,
    DISParams,
    FarnebackFlow,
    FarnebackParams,
    FlowEstimator,
    LucasKanadeFlow,
    LucasKanadeParams,
    flow_magnitude,
    make_flow,
)
from tests.samples import missing

SAMPLES = Path(__file__).resolve().parents[2].parent / "shared" / "flow-samples"
CHAIRS = ("0000000", "0000002", "0000004", "0000006")
MARGIN = 16  # px of border excluded when checking a global translation
# The classical two-frame backends; the learned one (three frames) has tests/core/test_flow_cnn.py.
CLASSICAL = ("dis", "farneback", "lk")


def textured(h: int = 120, w: int = 160, seed: int = 0, sigma: float = 2.0) -> np.ndarray:
    """Smoothed uniform noise stretched to 0..255, uint8 (h, w)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0.0, 255.0, (h, w)).astype(np.float32), (0, 0), sigma)
    lo, hi = float(img.min()), float(img.max())
    return np.round((img - lo) * (255.0 / max(hi - lo, 1e-6))).astype(np.uint8)


def shifted(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``img`` translated by (dx, dy) px: content at (x, y) moves to (x + dx, y + dy)."""
    m = np.float32([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    # Bilinear: OpenCV's bicubic warp has a measurable phase error at quarter pixels.
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


@pytest.fixture(scope="module", params=CLASSICAL)
def estimator(request: pytest.FixtureRequest) -> FlowEstimator:
    return make_flow(request.param)


def test_backends_registry() -> None:
    classes = {"dis": DISFlow, "farneback": FarnebackFlow, "lk": LucasKanadeFlow}
    assert FLOW_BACKENDS == (*classes, "cnn") and CLASSICAL == tuple(classes)
    for name in classes:
        est = make_flow(name)
        assert isinstance(est, classes[name])
        assert est.name == name
        assert est.num_frames == 2


def test_imports_no_heavy_or_app_modules() -> None:
    code = ("import sys, core.flow; bad = {'sim', 'app', 'pybullet', 'fastapi', 'viser', 'torch'}"
            " & {m.split('.')[0] for m in sys.modules}; assert not bad, bad")
    root = Path(__file__).resolve().parents[2]
    subprocess.run([sys.executable, "-c", code], cwd=root, check=True, timeout=60)


def test_make_flow_unknown_lists_known_names() -> None:
    with pytest.raises(ValueError, match="dis, farneback, lk"):
        make_flow("horn-schunck")


def test_output_shape_dtype_contiguous(estimator: FlowEstimator) -> None:
    a = textured(96, 128, seed=1)
    flow = estimator.estimate([a, shifted(a, 1.0, 0.5)])
    assert flow.shape == (96, 128, 2)
    assert flow.dtype == np.float32
    assert flow.flags.c_contiguous
    assert np.isfinite(flow).all()


def test_accepts_non_contiguous_frames(estimator: FlowEstimator) -> None:
    big = textured(240, 320, seed=2)
    a, b = big[::2, ::2], shifted(big, 2.0, -2.0)[::2, ::2]
    assert not a.flags.c_contiguous
    flow = estimator.estimate((a, b))
    np.testing.assert_array_equal(flow, estimator.estimate([a.copy(), b.copy()]))


# Per backend: (median interior end-point error, error of the median flow) allowed, in px,
# about twice what was measured. DIS ultrafast stops at 1/4 resolution without variational
# refinement: median EPE 0.10-0.16 px and a bias of up to ~0.13 px; Farneback and LK
# measure <= 0.05 px and <= 0.01 px.
TRANSLATION_TOL = {"dis": (0.3, 0.25), "farneback": (0.1, 0.03), "lk": (0.1, 0.03)}


@pytest.mark.parametrize("shift", [(1.5, -0.75), (-2.0, 1.0), (0.25, 0.5)])
def test_recovers_translation(estimator: FlowEstimator, shift: tuple[float, float]) -> None:
    a = textured(seed=3)
    flow = estimator.estimate([a, shifted(a, *shift)])
    inner = flow[MARGIN:-MARGIN, MARGIN:-MARGIN]
    err = np.linalg.norm(inner - np.float32(shift), axis=2)
    epe_tol, bias_tol = TRANSLATION_TOL[estimator.name]
    assert np.median(err) < epe_tol
    np.testing.assert_allclose(np.median(inner.reshape(-1, 2), axis=0), shift, atol=bias_tol)


def test_identical_frames_give_zero_flow(estimator: FlowEstimator) -> None:
    a = textured(seed=4)
    mag = flow_magnitude(estimator.estimate([a, a.copy()]))
    assert np.median(mag) < 0.01
    assert np.percentile(mag[MARGIN:-MARGIN, MARGIN:-MARGIN], 99) < 0.05


@pytest.mark.parametrize("levels", [(128, 128), (0, 255), (100, 140)])
def test_constant_images_are_finite(estimator: FlowEstimator, levels: tuple[int, int]) -> None:
    a, b = (np.full((60, 80), v, np.uint8) for v in levels)
    flow = estimator.estimate([a, b])
    assert np.isfinite(flow).all()
    assert flow.shape == (60, 80, 2)


def test_partly_flat_image_is_finite(estimator: FlowEstimator) -> None:
    a = textured(seed=5)
    a[30:90, 40:120] = 77
    flow = estimator.estimate([a, shifted(a, 1.0, 1.0)])
    assert np.isfinite(flow).all()


def test_lk_ill_conditioned_pixels_keep_coarser_flow() -> None:
    a = textured(seed=9)
    a[40:80, 50:110] = 90  # flat block: zero structure tensor well inside it
    one_level = LucasKanadeFlow(LucasKanadeParams(levels=1))
    flow = one_level.estimate([a, shifted(a, 1.0, 0.5)])
    assert np.all(flow[50:70, 60:100] == 0.0)  # coarsest level: 0
    assert np.median(flow[:30, :, 0]) == pytest.approx(1.0, abs=0.05)
    # Vertical stripes: the aperture problem makes every tensor singular.
    stripes = np.tile(textured(1, 160, seed=10, sigma=1.5), (120, 1))
    flow = make_flow("lk").estimate([stripes, np.roll(stripes, 1, axis=1)])
    assert np.all(flow == 0.0)


_OK = textured(64, 64, seed=6)
BAD_INPUTS = {
    "one frame": [_OK],
    "three frames": [_OK, _OK, _OK],
    "colour": [np.dstack([_OK] * 3)] * 2,
    "float dtype": [_OK.astype(np.float32)] * 2,
    "uint16 dtype": [_OK.astype(np.uint16)] * 2,
    "mismatched shapes": [_OK, _OK[:, :60]],
    "tiny": [_OK[:4, :4]] * 2,
    "one tiny side": [_OK[:5, :]] * 2,
    "not arrays": [_OK.tolist(), _OK.tolist()],
    "single 2-D array": _OK,
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_raises_value_error(estimator: FlowEstimator, case: str) -> None:
    with pytest.raises(ValueError):
        estimator.estimate(BAD_INPUTS[case])


def test_smallest_accepted_size() -> None:
    a = textured(12, 12, seed=7)
    for est in (make_flow("lk"), make_flow("farneback"), make_flow("dis")):
        assert est.estimate([a, a]).shape == (12, 12, 2)
    b = textured(8, 8, seed=7)
    for est in (make_flow("lk"), make_flow("farneback")):
        assert np.isfinite(est.estimate([b, b])).all()
    with pytest.raises(ValueError, match="too small"):
        make_flow("dis").estimate([b, b])  # DIS needs 1.5 * patch_size = 12 px


def test_params_validation() -> None:
    for bad in (dict(preset="slow"), dict(patch_size=1), dict(patch_size=8, patch_stride=9),
                dict(finest_scale=-1), dict(gradient_descent_iterations=0),
                dict(variational_refinement_iterations=-1), dict(patch_size=8.0)):
        with pytest.raises(ValueError):
            DISParams(**bad)
    for bad in (dict(pyr_scale=1.0), dict(levels=0), dict(winsize=0), dict(iterations=0),
                dict(poly_n=6), dict(poly_sigma=0.0)):
        with pytest.raises(ValueError):
            FarnebackParams(**bad)
    for bad in (dict(window=4), dict(window=0), dict(levels=0), dict(iterations=0),
                dict(min_eigenvalue=0.0), dict(min_eigenvalue=float("nan"))):
        with pytest.raises(ValueError):
            LucasKanadeParams(**bad)


def test_dis_overrides_and_presets() -> None:
    a = textured(seed=8)
    b = shifted(a, 1.0, -1.0)
    for preset in ("ultrafast", "fast", "medium"):
        flow = DISFlow(DISParams(preset=preset)).estimate([a, b])
        inner = flow[MARGIN:-MARGIN, MARGIN:-MARGIN].reshape(-1, 2)
        np.testing.assert_allclose(np.median(inner, axis=0), (1.0, -1.0), atol=0.15)
    est = DISFlow(DISParams(patch_size=12, patch_stride=6, finest_scale=1))
    dis = est._dis
    assert (dis.getPatchSize(), dis.getPatchStride(), dis.getFinestScale()) == (12, 6, 1)
    with pytest.raises(ValueError, match="at least 18"):
        est.estimate([a[:16, :16], b[:16, :16]])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**16),
    h=st.integers(8, 48),
    w=st.integers(8, 48),
    sigma=st.floats(0.5, 4.0),
    dx=st.floats(-3.0, 3.0),
    dy=st.floats(-3.0, 3.0),
    window=st.sampled_from([3, 5, 9, 15]),
    levels=st.integers(1, 4),
    iterations=st.integers(1, 3),
    flat=st.booleans(),
)
def test_lk_property_finite(seed: int, h: int, w: int, sigma: float, dx: float, dy: float,
                            window: int, levels: int, iterations: int, flat: bool) -> None:
    a = textured(h, w, seed=seed, sigma=sigma)
    if flat:  # a textureless block: ill-conditioned structure tensors
        a[: h // 2, : w // 2] = a[0, 0]
    est = LucasKanadeFlow(LucasKanadeParams(window=window, levels=levels, iterations=iterations))
    flow = est.estimate([a, shifted(a, dx, dy)])
    assert flow.shape == (h, w, 2) and flow.dtype == np.float32
    assert np.isfinite(flow).all()


# The chairs frames are 512x384: LK needs 5 levels there to reach the coarse resolution
# that its default 3 levels reach at ClearField's 160x120 (its 3 levels miss the 25 px
# motion of pair 0000004 and score about 9.5 px).
CHAIRS_ESTIMATORS = {
    "dis": lambda: make_flow("dis"),
    "farneback": lambda: make_flow("farneback"),
    "lk": lambda: LucasKanadeFlow(LucasKanadeParams(levels=5)),
}


@pytest.fixture(scope="module")
def chairs() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    if not SAMPLES.is_dir():
        missing(f"flow samples not found at {SAMPLES}")
    pairs = []
    for n in CHAIRS:
        img0 = cv2.imread(str(SAMPLES / f"chairs-{n}-img0.png"), cv2.IMREAD_GRAYSCALE)
        img1 = cv2.imread(str(SAMPLES / f"chairs-{n}-img1.png"), cv2.IMREAD_GRAYSCALE)
        with np.load(SAMPLES / f"chairs-{n}-flow.npz") as data:
            gt = data["flow"]
        assert img0 is not None and img1 is not None and gt.shape == (*img0.shape, 2)
        pairs.append((img0, img1, gt))
    return pairs


@pytest.mark.parametrize("name", CLASSICAL)
def test_chairs_epe_beats_zero_flow(chairs: list, name: str) -> None:
    est = CHAIRS_ESTIMATORS[name]()
    epe = np.mean([flow_magnitude(est.estimate([a, b]) - gt).mean() for a, b, gt in chairs])
    zero = np.mean([flow_magnitude(gt).mean() for _, _, gt in chairs])
    assert zero == pytest.approx(9.74, abs=0.01)  # README value
    assert epe < 0.8 * zero, f"{name}: mean EPE {epe:.2f} px vs zero flow {zero:.2f} px"


def test_flow_magnitude_known_value() -> None:
    flow = np.zeros((2, 3, 2), np.float32)
    flow[0, 1] = (3.0, 4.0)
    flow[1, 2] = (-6.0, 8.0)
    mag = flow_magnitude(flow)
    assert mag.shape == (2, 3) and mag.dtype == np.float32
    np.testing.assert_allclose(mag, [[0, 5, 0], [0, 0, 10]])
    assert flow_magnitude(flow.astype(np.float64)).dtype == np.float32


@pytest.mark.parametrize("bad", [np.zeros((4, 4)), np.zeros((4, 4, 3)), np.zeros((2, 4, 4, 2))])
def test_flow_magnitude_rejects_bad_shape(bad: np.ndarray) -> None:
    with pytest.raises(ValueError):
        flow_magnitude(bad)


def test_texture_strength_separates_flat_from_textured():
    from core.flow import texture_strength

    flat = np.full((40, 40), 128, np.uint8)
    assert texture_strength(flat).max() == pytest.approx(0.0, abs=1e-9)
    rng = np.random.default_rng(0)
    textured = rng.integers(0, 256, (40, 40), dtype=np.uint8)
    strength = texture_strength(textured)
    assert strength.dtype == np.float32 and strength.shape == (40, 40)
    assert np.median(strength) > 1e-3
    stripes = np.tile((np.arange(40) % 4 < 2).astype(np.uint8) * 255, (40, 1))
    assert np.median(texture_strength(stripes)) < 1e-6  # one direction: aperture problem
    with pytest.raises(ValueError, match="grayscale uint8"):
        texture_strength(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="odd"):
        texture_strength(flat, block_px=4)
