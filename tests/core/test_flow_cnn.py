"""Tests for core.flow_cnn: the learned flow backend and its shipped weights."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.flow import flow_magnitude, make_flow
from core.flow_cnn import (
    ARCHITECTURE,
    SHIPPED_WEIGHTS,
    CNNFlow,
    CNNParams,
    init_params,
    load_weights,
    save_weights,
)
from tests.core.test_flow import shifted, textured
from tests.samples import missing

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT.parent / "shared" / "flow-samples"
CHAIRS = ("0000000", "0000002", "0000004", "0000006")
MARGIN = 16


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("weights") / "random.pt"
    save_weights(init_params(3), path, {"command": "test", "seed": 3, "commit": "none"})
    return path


@pytest.fixture(scope="module")
def shipped() -> CNNFlow:
    return CNNFlow()


def test_registry_and_lazy_torch() -> None:
    est = make_flow("cnn")
    assert isinstance(est, CNNFlow) and est.name == "cnn" and est.num_frames == 3
    code = ("import sys, core.flow; core.flow.make_flow('cnn', core.flow_cnn.CNNParams()); "
            "assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", "import core.flow_cnn; " + code], cwd=ROOT,
                   check=True, timeout=60)


def test_wrong_params_kind_is_refused() -> None:
    from core.flow import DISParams

    with pytest.raises(ValueError, match="CNNParams"):
        make_flow("cnn", DISParams())
    with pytest.raises(ValueError, match="threads"):
        CNNParams(threads=0)


@pytest.mark.parametrize("shape", [(120, 160), (61, 83), (8, 8)])
def test_output_shape_dtype_any_size(random_weights: Path, shape: tuple[int, int]) -> None:
    est = CNNFlow(CNNParams(weights=str(random_weights), threads=1))
    frames = [textured(*shape, seed=s) for s in range(3)]
    flow = est.estimate(frames)
    assert flow.shape == (*shape, 2) and flow.dtype == np.float32
    assert flow.flags.c_contiguous and np.isfinite(flow).all()


def test_feature_memo_does_not_change_the_flow(random_weights: Path) -> None:
    frames = [textured(48, 64, seed=s) for s in range(5)]
    stream = CNNFlow(CNNParams(weights=str(random_weights)))
    in_turn = [stream.estimate(frames[i:i + 3]) for i in range(3)]
    for i, flow in enumerate(in_turn):
        fresh = CNNFlow(CNNParams(weights=str(random_weights))).estimate(frames[i:i + 3])
        np.testing.assert_allclose(flow, fresh, atol=1e-5)


_OK = textured(64, 64, seed=6)


BAD_INPUTS = {
    "two frames": [_OK, _OK],
    "four frames": [_OK] * 4,
    "colour": [np.dstack([_OK] * 3)] * 3,
    "float dtype": [_OK.astype(np.float32)] * 3,
    "mismatched shapes": [_OK, _OK, _OK[:, :60]],
    "tiny": [_OK[:4, :4]] * 3,
    "single 2-D array": _OK,
}


@pytest.mark.parametrize("frames", list(BAD_INPUTS.values()), ids=list(BAD_INPUTS))
def test_bad_input_raises_value_error(random_weights: Path, frames) -> None:
    with pytest.raises(ValueError):
        CNNFlow(CNNParams(weights=str(random_weights))).estimate(frames)


def test_correlation_matches_brute_force() -> None:
    import torch

    from core.flow_cnn import _correlation

    gen = torch.Generator().manual_seed(0)
    for h, w, r in ((5, 7, 2), (40, 30, 1)):  # the matrix-product path and the loop
        a, b = torch.rand((2, 3, h, w), generator=gen), torch.rand((2, 3, h, w), generator=gen)
        out = _correlation(a, b, r)
        k = 2 * r + 1
        assert out.shape == (2, k * k, h, w)
        for y, x, dy, dx in ((0, 0, -1, -1), (2, 3, 1, -2 if r > 1 else 1), (h - 1, w - 1, 1, 0)):
            want = 0.0
            if 0 <= y + dy < h and 0 <= x + dx < w:
                want = float((a[1, :, y, x] * b[1, :, y + dy, x + dx]).mean())
            assert float(out[1, (dy + r) * k + dx + r, y, x]) == pytest.approx(want, abs=1e-6)


def test_weights_file_checks(tmp_path: Path, random_weights: Path) -> None:
    with pytest.raises(ValueError, match="no flow CNN weights"):
        load_weights(tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    other.write_bytes(random_weights.read_bytes())
    other.with_suffix(".json").write_text(json.dumps({"architecture": "something-else"}))
    with pytest.raises(ValueError, match="something-else"):
        load_weights(other)


# The shipped weights.

def test_shipped_weights_are_small_and_documented() -> None:
    assert SHIPPED_WEIGHTS.is_file(), "core/weights/flow_cnn.pt is part of the package"
    assert SHIPPED_WEIGHTS.stat().st_size < 3 * 2**20
    meta = json.loads(SHIPPED_WEIGHTS.with_suffix(".json").read_text())
    assert meta["architecture"] == ARCHITECTURE
    assert meta["command"].startswith("clearfield train flow")
    assert {"seed", "commit", "steps", "validation_epe_px"} <= set(meta)


# (shift, median end-point error allowed, error of the median flow allowed), px: about
# twice what the shipped weights measure. The network underestimates motion by 7-14 %
# (0.86 for 1 px, 2.8 for 3 px, 5.5 for 6 px): median EPE 0.22, 0.52, 0.98 px.
TRANSLATIONS = [((1.0, 0.5), 0.45, 0.3), ((-0.4, 0.2), 0.3, 0.2), ((3.0, -2.0), 1.0, 0.45)]


@pytest.mark.parametrize(("shift", "epe_tol", "bias_tol"), TRANSLATIONS)
def test_shipped_recovers_translation(shipped: CNNFlow, shift: tuple[float, float],
                                      epe_tol: float, bias_tol: float) -> None:
    a = textured(seed=3)
    b = shifted(a, *shift)
    back = shifted(a, -shift[0], -shift[1])
    flow = shipped.estimate([back, a, b])
    inner = flow[MARGIN:-MARGIN, MARGIN:-MARGIN]
    err = np.linalg.norm(inner - np.float32(shift), axis=2)
    assert np.median(err) < epe_tol
    np.testing.assert_allclose(np.median(inner.reshape(-1, 2), axis=0), shift, atol=bias_tol)


def test_shipped_still_frames_give_no_motion(shipped: CNNFlow) -> None:
    rng = np.random.default_rng(1)
    a = textured(seed=4)
    noisy = [np.clip(a + rng.normal(0, 1.5, a.shape), 0, 255).astype(np.uint8) for _ in range(3)]
    noisy[2] = np.clip(noisy[2] * 1.06, 0, 255).astype(np.uint8)  # an exposure flicker
    mag = flow_magnitude(shipped.estimate(noisy))
    assert np.percentile(mag[MARGIN:-MARGIN, MARGIN:-MARGIN], 95) < 0.2  # gamma_o


def test_shipped_chairs_epe_beats_zero_flow(shipped: CNNFlow) -> None:
    if not SAMPLES.is_dir():
        missing(f"flow samples not found at {SAMPLES}")
    errors, zeros = [], []
    for n in CHAIRS:
        a = cv2.imread(str(SAMPLES / f"chairs-{n}-img0.png"), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(SAMPLES / f"chairs-{n}-img1.png"), cv2.IMREAD_GRAYSCALE)
        with np.load(SAMPLES / f"chairs-{n}-flow.npz") as data:
            gt = data["flow"]
        errors.append(flow_magnitude(shipped.estimate([a, a, b]) - gt).mean())
        zeros.append(flow_magnitude(gt).mean())
    # Measured 8.86 px against 9.74 for zero flow (DIS 4.07): chairs move up to 112 px, far
    # beyond the +-32 px the network searches and what it was trained on; it beats zero
    # flow on every pair but is no match for DIS there.
    assert np.mean(errors) < 0.95 * np.mean(zeros)
    assert all(e < z for e, z in zip(errors, zeros, strict=True))
