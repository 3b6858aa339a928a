"""Issue 23: the path's end point against the true bleeding source, in px and in mm."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from app.lab.suction_bench import BENCH_CONFIG
from core.autonomy import Decision
from sim.field import (
    SurgicalField,
    project_world_mm,
    source_error,
    source_world_mm,
    tissue_world_mm,
)
from sim.render import Camera, Intrinsics, View
from sim.scenes import get_scene
from sim.trial import Trial

# A 320x240 pinhole over the field's middle, 100 mm above z = 0, f = 256 px (sim.render's
# 0.96 x min(320 / 120, 240 / 90) x 100).
K = Intrinsics(320, 240, 256.0, 256.0, 159.5, 119.5)
CAMERA = Camera(K, (60.0, 45.0, -100.0))


def _view(depth_mm: np.ndarray) -> View:
    return View(CAMERA, np.zeros(depth_mm.shape + (2,), np.float32), depth_mm.astype(np.float32),
                (K.fx / depth_mm).astype(np.float32))


def _flat_field(height_mm: float) -> SimpleNamespace:
    """The cavity's injection points over tissue flat at `height_mm` (z = -height_mm)."""
    scene = get_scene("cavity")
    terrain = np.full(scene.shape, height_mm)
    view = _view(np.full((K.height, K.width), 100.0 - height_mm))
    return SimpleNamespace(scene=scene, injection_name="top-left", terrain_mm=terrain,
                           endoscope=SimpleNamespace(left=view))


def test_flat_tissue_by_hand():
    field = _flat_field(10.0)
    source = source_world_mm(field)
    np.testing.assert_allclose(source, [22.0, 18.0, -10.0])
    # 90 mm below the camera: col 159.5 + 256 (22 - 60) / 90, row 119.5 + 256 (18 - 45) / 90.
    row, col = 119.5 - 76.8, 159.5 - 256.0 * 38.0 / 90.0
    np.testing.assert_allclose(project_world_mm(field.endoscope.left, source), [row, col])
    # 9 px down and 12 across: 15 px, at 90 / 256 mm a pixel there.
    px, mm = source_error(field, (row + 9.0, col + 12.0))
    assert px == pytest.approx(15.0)
    assert mm == pytest.approx(15.0 * 90.0 / 256.0)
    assert source_error(field, (row, col)) == pytest.approx((0.0, 0.0), abs=1e-9)


def test_a_tilted_plane_by_hand():
    """Tissue z = -0.2 x (rising towards +x): a pixel's ray meets it at depth
    d = (100 - 0.2 x_cam) / (1 + 0.2 ray_x); the lifted point lies on the plane, and the
    distance is 3D (the plane's own rise counted)."""
    rows, cols = np.mgrid[0:K.height, 0:K.width].astype(float)
    ray_x = (cols - K.cx) / K.fx
    depth = (100.0 - 0.2 * 60.0) / (1.0 + 0.2 * ray_x)
    view = _view(depth)
    points = tissue_world_mm(view, [[10.0, 20.0], [200.0, 300.5]])
    np.testing.assert_allclose(points[:, 2], -0.2 * points[:, 0], atol=1e-3)
    # The tissue point at pixel (119.5, 159.5), the optical axis: x = 60, z = -12.
    np.testing.assert_allclose(tissue_world_mm(view, (119.5, 159.5)), [60.0, 45.0, -12.0],
                               atol=1e-3)
    # A source on that plane at x = 70, y = 45, z = -14, seen from 86 mm above: 10 mm along x
    # and 2 mm in z from the axis point, sqrt(104) mm.
    project = project_world_mm(view, [70.0, 45.0, -14.0])
    np.testing.assert_allclose(project, [119.5, 159.5 + 256.0 * 10.0 / 86.0])
    back = tissue_world_mm(view, project)
    np.testing.assert_allclose(back, [70.0, 45.0, -14.0], atol=0.02)
    assert np.linalg.norm(tissue_world_mm(view, (119.5, 159.5)) - back) == \
        pytest.approx(np.sqrt(104.0), abs=0.02)


@pytest.mark.parametrize("scene, injection", [("cavity", "bottom-right"), ("channel", None)])
def test_the_renderer_sees_the_source_where_it_is_projected(scene, injection):
    """The simulator's own picture: the projected source lies in its ray cast's footprint
    (the point lifted back is the source), and the blood the field renders after a while
    covers that pixel."""
    field = SurgicalField(scene, injection, width=320, height=240)
    view = field.endoscope.left
    source = source_world_mm(field)
    cell = field.scene.cell_mm
    assert source[2] == pytest.approx(-field.terrain_mm[int(source[1] / cell),
                                                        int(source[0] / cell)], abs=0.5)
    rc = project_world_mm(view, source)
    assert 0 <= rc[0] < 240 and 0 <= rc[1] < 320
    np.testing.assert_allclose(tissue_world_mm(view, rc), source, atol=0.05)
    for _ in range(8):
        frame = field.next_frame()
    r, c = np.round(rc).astype(int)
    assert frame.mask[r, c]


@pytest.fixture
def make_trial():
    trials = []

    def make(config, hook):
        trials.append(Trial(config, hook))
        return trials[-1]

    yield make
    for trial in trials:
        trial.close()


def test_no_proposal_no_source_error(make_trial):
    trial = make_trial(dataclasses.replace(BENCH_CONFIG, max_duration_s=0.1),
                       lambda proposal: Decision.WAIT)
    metrics = trial.run()
    assert trial.loop.metrics.proposals == 0
    assert metrics.source_error_px is None and metrics.source_error_mm is None
    d = metrics.as_dict()
    assert d["source_error_px"] is None and d["source_error_mm"] is None


def test_the_first_proposal_s_end_point_is_measured_even_when_vetoed(make_trial):
    """A vetoed proposal is gone from the loop in the step that made it: its end point still
    counts (the hook saw it), and no later proposal replaces it."""
    seen = []

    def veto(proposal):
        seen.append(proposal)
        return Decision.VETO

    trial = make_trial(dataclasses.replace(BENCH_CONFIG, max_duration_s=3.0), veto)
    metrics = trial.run()
    assert len(seen) >= 2, "the trial should have proposed again after the veto"
    first_end = seen[0].trajectory_px[-1]
    assert metrics.source_end_px == pytest.approx(tuple(float(v) for v in first_end))
    # Physically plausible: inside the image and the field, and px and mm agree to the
    # scale at the tissue (256 px focal length over 80-100 mm of depth: 2.6-3.2 px/mm).
    size_x, size_y = trial.field.scene.size_mm
    assert 0.0 <= metrics.source_error_px < np.hypot(320, 240)
    assert 0.0 <= metrics.source_error_mm < np.hypot(size_x, size_y)
    if metrics.source_error_mm > 2.0:  # the lift's 3D distance is near the image's there
        assert 2.0 < metrics.source_error_px / metrics.source_error_mm < 3.6


def test_a_waiting_proposal_is_measured_from_its_own_path(make_trial):
    trial = make_trial(dataclasses.replace(BENCH_CONFIG, injection="top-right",
                                           max_duration_s=3.0), lambda proposal: Decision.WAIT)
    while trial.loop.proposal is None and not trial.done:
        trial.tick()
    for _ in range(10):  # waiting: the same proposal, measured once
        trial.tick()
    metrics, proposal = trial.metrics, trial.loop.proposal
    assert proposal is not None and proposal.id == 1
    end = proposal.trajectory_px[-1]
    assert metrics.source_end_px == pytest.approx(tuple(float(v) for v in end))
    # The injection point's pixel, by hand: the scope 100 mm above z = 0 over the field's
    # middle (60, 45), f = 256 px, the source (98, 18) on the tissue at z = -h.
    h = -source_world_mm(trial.field)[2]
    row = 119.5 + 256.0 * (18.0 - 45.0) / (100.0 - h)
    col = 159.5 + 256.0 * (98.0 - 60.0) / (100.0 - h)
    assert metrics.source_error_px == pytest.approx(np.hypot(end[0] - row, end[1] - col))
    assert 0.0 <= metrics.source_error_mm < 150.0
