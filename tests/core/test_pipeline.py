import dataclasses

import cv2
import numpy as np
import pytest

import core
from core import FrameResult, Pipeline, PipelineConfig, iou
from core.egomotion import MotionParams
from core.flow import FLOW_BACKENDS
from core.instruments import InstrumentParams
from tests.mocks.world import BAND, H, W, growing_stream, texture, tint


@pytest.mark.parametrize("flow", FLOW_BACKENDS)
def test_every_backend_sees_the_flowing_band(flow):
    frames, masks = growing_stream()
    pipeline = Pipeline(PipelineConfig().with_flow(flow))
    results = [pipeline.step(f) for f in frames]
    detected = results[-1].mask
    # Most of what is detected is the stream, and most of the stream is detected.
    assert (detected & masks[-1]).sum() > 0.5 * detected.sum()
    assert (detected & masks[-1]).sum() > 0.5 * masks[-1].sum()


def test_flowing_band_is_found_and_a_path_planned_upstream():
    frames, masks = growing_stream()
    pipeline = Pipeline(PipelineConfig(flow="dis"))
    results = [pipeline.step(f) for f in frames]
    last = results[-1]
    assert isinstance(last, FrameResult)
    # The working grid is 160 px wide whatever the input: 320x240 works at 1/2.
    assert last.probability.shape == (120, 160) and last.probability.dtype == np.float32
    assert last.mask.shape == (H, W) and last.mask.dtype == bool
    assert last.age.dtype == np.int32 and last.age.shape == (120, 160)
    assert iou(last.mask, masks[-1]) > 0.8
    # The oldest blood is at the left (where the stream came from): the path runs from
    # the newest, downstream end (right) up to it, along the middle of the band.
    assert last.ready
    assert last.start[1] > 250 and last.end[1] < 60
    assert np.abs(last.trajectory[:, 0] - 130).max() < 25
    steps = np.abs(np.diff(last.trajectory, axis=0))
    assert steps.max() <= 2  # 8-connected at 1/2 resolution: at most 2 input pixels a move


def test_static_scene_detects_nothing():
    still = tint(texture((H, W), 3))
    pipeline = Pipeline()
    for _ in range(10):
        result = pipeline.step(still)
    assert not result.mask.any() and result.start is None and not result.ready
    assert result.trajectory.shape == (0, 2)


def test_first_frame_has_only_the_prior():
    result = Pipeline().step(np.zeros((H, W, 3), np.uint8))
    np.testing.assert_allclose(result.probability, PipelineConfig().hmm.p_initial)
    assert not result.detections.any() and not result.mask.any()


def test_ignored_pixels_get_no_detection():
    frames, _ = growing_stream()
    ignore = np.zeros((H, W), bool)
    ignore[BAND.start - 40: BAND.stop + 40] = True  # the band and the flow's smear around it
    pipeline = Pipeline()
    results = [pipeline.step(f, ignore=ignore) for f in frames]
    assert not any(r.detections.any() for r in results)
    assert not results[-1].mask.any()


def test_reset_starts_over():
    frames, _ = growing_stream(frames=12)
    pipeline = Pipeline()
    for f in frames:
        result = pipeline.step(f)
    assert result.age.max() > 0
    pipeline.reset()
    again = pipeline.step(frames[0])
    assert again.age.max() == 0 and not again.mask.any()


def test_paper_preset_is_the_paper():
    paper = PipelineConfig.paper()
    assert paper.flow_scale == 0.25 and paper.hmm.gamma_o == 0.45
    assert (paper.hmm.p_detect_blood, paper.hmm.p_detect_clear, paper.hmm.p_initial) == \
        (0.95, 0.2, 0.1)
    assert (paper.hmm.p_stay, paper.hmm.p_spread, paper.hmm.p_source) == (0.98, 0.85, 0.01)
    assert paper.hmm.neighbours == 4 and paper.region.gamma_b == 20
    assert (paper.planner.gamma_r, paper.planner.r, paper.planner.gamma_t) == (4, 0.2, 30)


def test_bad_frames_are_refused_with_a_reason():
    pipeline = Pipeline()
    with pytest.raises(ValueError, match="uint8"):
        pipeline.step(np.zeros((H, W, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        pipeline.step(np.zeros((H, W), np.uint8))
    with pytest.raises(ValueError, match="at least 8 px"):
        pipeline.step(np.zeros((20, 640, 3), np.uint8))  # 160 px wide: 5 rows
    pipeline.step(np.zeros((H, W, 3), np.uint8))
    with pytest.raises(ValueError, match="size changed"):
        pipeline.step(np.zeros((H + 4, W, 3), np.uint8))
    with pytest.raises(ValueError, match="ignore"):
        pipeline.step(np.zeros((H, W, 3), np.uint8), ignore=np.zeros((H, W), np.uint8))
    with pytest.raises(ValueError, match="Unknown flow backend"):
        PipelineConfig(flow="raft")
    with pytest.raises(ValueError, match="exactly one of work_width"):
        PipelineConfig(flow_scale=0.5)
    with pytest.raises(ValueError, match="flow_scale must lie"):
        PipelineConfig(work_width=None, flow_scale=0.0)
    with pytest.raises(ValueError, match="work_width must be an integer"):
        PipelineConfig(work_width=4)


def test_public_names():
    assert core.Pipeline is Pipeline and core.PipelineConfig is PipelineConfig
    assert core.FrameResult is FrameResult and core.iou is iou


def test_with_flow_keeps_or_resets_backend_parameters():
    default = PipelineConfig()
    assert default.with_flow("dis") == default
    lk = default.with_flow("lk")
    assert lk.flow == "lk" and lk.flow_params is None and lk.hmm == default.hmm
    assert PipelineConfig.paper().with_flow("farneback").flow == "farneback"
    with pytest.raises(ValueError, match="takes"):
        PipelineConfig(flow="lk", flow_params=default.flow_params)


def test_texture_gate_leaves_flat_regions_unobserved():
    # A flat pink field whose brightness flickers: without texture nothing constrains
    # the flow, so nothing may be detected there, whatever the flow backend says.
    frames = [tint(np.full((H, W), 120 + 10 * (t % 2), np.float32)) for t in range(8)]
    pipeline = Pipeline(PipelineConfig(observation="threshold"))
    for f in frames:
        result = pipeline.step(f)
    assert not result.detections.any()
    np.testing.assert_allclose(result.probability, PipelineConfig().hmm.p_initial)


def test_learned_evidence_is_the_default_and_unknown_evidence_is_refused():
    assert PipelineConfig().observation == "learned"
    assert PipelineConfig.paper().observation == "threshold"
    with pytest.raises(ValueError, match="observation"):
        PipelineConfig(observation="oracle")


def test_learned_evidence_runs_the_stream_with_the_shipped_model():
    frames, _ = growing_stream(frames=6)
    pipeline = Pipeline(PipelineConfig(observation="learned"))
    for f in frames:
        result = pipeline.step(f)
    assert "observation" in result.timings_ms
    p = result.probability
    assert p.shape == (120, 160) and p.dtype == np.float32 and 0.0 <= p.min() <= p.max() <= 1.0
    assert result.detections.dtype == bool and result.detections.shape == (120, 160)


def test_texture_gate_applies_to_learned_evidence_only_when_asked():
    from core.observation import ObservationParams

    frames = [tint(np.full((H, W), 120 + 10 * (t % 2), np.float32)) for t in range(4)]
    free = Pipeline(PipelineConfig(observation="learned"))
    gated = Pipeline(PipelineConfig(observation="learned",
                                    observation_params=ObservationParams(texture_gate=True)))
    for f in frames:
        a, b = free.step(f), gated.step(f)
    # Gated, a flat field is never observed: the prior map stays; ungated it is observed.
    np.testing.assert_allclose(b.probability, PipelineConfig().hmm.p_initial)
    assert not np.allclose(a.probability, PipelineConfig().hmm.p_initial)


def panned(frames, masks, px_per_frame=3, margin=60):
    """The stream seen by a scope panning right to left: every frame shifted left by
    px_per_frame more than the last (the tissue moves left in the image), as a crop of a
    wider picture; returns (frames, masks) of the same size as the inputs."""
    out, out_masks = [], []
    for t, (frame, mask) in enumerate(zip(frames, masks, strict=True)):
        wide = cv2.copyMakeBorder(frame, 0, 0, 0, margin, cv2.BORDER_REFLECT_101)
        wide_mask = np.pad(mask, ((0, 0), (0, margin)))
        shift = min(t * px_per_frame, margin)
        out.append(np.ascontiguousarray(wide[:, shift:shift + W]))
        out_masks.append(wide_mask[:, shift:shift + W])
    return out, out_masks


def test_a_panning_scope_is_not_blood_and_the_posterior_moves_with_the_tissue():
    frames, masks = growing_stream(frames=20)
    frames, masks = panned(frames, masks)
    moving = Pipeline()
    still = Pipeline(dataclasses.replace(PipelineConfig(), motion=MotionParams(enabled=False)))
    for frame in frames:
        a, b = moving.step(frame), still.step(frame)
    # The pan is found: the tissue moves 3 px a frame at the input, 1.5 on the 160 px grid.
    assert a.background.reliable and a.background.moving
    assert a.background.M[0, 2] == pytest.approx(-1.5, abs=0.15)
    # Without it everything that moves reads as blood; with it, only the stream.
    outside = ~masks[-1]
    assert b.mask[outside].mean() > 0.5
    assert a.mask[outside].mean() < 0.05 and iou(a.mask, masks[-1]) > 0.7
    # The posterior is carried with the tissue: it lies on the band's rows where the band
    # is now, not where it was when the pan began.
    cols = np.flatnonzero(a.probability.max(axis=0) > 0.5)
    assert cols.size and cols.max() * 2 < W - 20


def test_a_grey_instrument_crossing_the_view_is_unobserved_not_blood():
    frames, masks = growing_stream(frames=24)
    shaft = np.zeros((H, W), bool)
    for t, frame in enumerate(frames):
        shaft[:] = False
        col = 20 + 10 * t  # a grey shaft sweeps across the band and the tissue
        shaft[:, col:col + 16] = True
        frame[shaft] = (150, 152, 155)
        masks[t] = masks[t] & ~shaft
    # The paper's evidence reads any motion as blood, the shaft's too.
    threshold = PipelineConfig(observation="threshold")
    found, blind = Pipeline(threshold), Pipeline(dataclasses.replace(
        threshold, instruments=InstrumentParams(enabled=False)))
    default = Pipeline()
    for frame in frames:
        result, unaware, learned = found.step(frame), blind.step(frame), default.step(frame)
    hidden = cv2.resize(result.hidden.view(np.uint8), (W, H),
                        interpolation=cv2.INTER_NEAREST).view(bool)
    assert hidden[shaft].all()  # found from its colour, with its margin
    # Blind to it, the sweep leaves a blood-shaped trail over the tissue (8,000 px when
    # measured); found, next to nothing (28 px) away from the band's edges.
    tissue = np.ones((H, W), bool)
    tissue[BAND.start - 10:BAND.stop + 10] = False
    assert unaware.mask[tissue].sum() > 3000
    assert result.mask[tissue & ~hidden].sum() < 150
    assert iou(result.mask, masks[-1]) > 0.7 > iou(unaware.mask, masks[-1])
    assert learned.mask[tissue & ~hidden].sum() < 150 and iou(learned.mask, masks[-1]) > 0.7
    # The path never runs over the instrument.
    assert not shaft[tuple(result.trajectory.T)].any()


def test_a_view_that_keeps_jumping_forgets_the_state():
    """MotionParams.forget_after: after that many frames in a row the motion fit cannot
    follow, the filter is back at its prior and no age is left; before, or with 0, the
    state is held as it was."""
    import dataclasses

    from core.egomotion import MotionParams
    from core.pipeline import Pipeline, PipelineConfig

    rng = np.random.default_rng(3)

    def pink(seed_shape):  # textured tissue, saturated enough not to read as metal
        grain = cv2.GaussianBlur(rng.normal(0, 1, seed_shape).astype(np.float32), (0, 0), 2)
        grain /= grain.std()
        bgr = np.stack([90 + 25 * grain, 80 + 25 * grain, 200 + 30 * grain], axis=-1)
        return np.clip(bgr, 0, 255).astype(np.uint8)

    tissue, elsewhere = pink((240, 320)), pink((240, 320))
    for forget in (0, 3):
        config = dataclasses.replace(PipelineConfig(observation="threshold"),
                                     motion=MotionParams(forget_after=forget))
        pipeline = Pipeline(config)
        for k in range(12):  # a band whose texture runs 2 px a frame: something to believe
            frame = tissue.copy()
            frame[100:140] = np.roll(elsewhere[100:140], 2 * k, axis=1)
            before = pipeline.step(frame)
        assert before.probability.max() > 0.5
        for k in range(3):  # the view jumps three frames running
            jumped = pipeline.step(elsewhere if k % 2 == 0 else tissue)
            assert jumped.background is not None and not jumped.background.reliable
            if k < 2:  # an instrument crossing the view, or a jet: held through
                assert np.array_equal(jumped.probability, before.probability)
        if forget:
            assert np.allclose(jumped.probability, config.hmm.p_initial)
        else:
            assert np.array_equal(jumped.probability, before.probability)


def test_a_preset_is_named_once():
    from core.pipeline import PRESETS

    assert PipelineConfig.preset("default") == PipelineConfig()
    assert PipelineConfig.preset("paper") == PipelineConfig.paper()
    assert PRESETS == ("default", "paper")
    with pytest.raises(ValueError, match="unknown preset"):
        PipelineConfig.preset("fast")
