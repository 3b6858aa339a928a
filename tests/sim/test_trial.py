"""The suction trial end to end, and its hook, abort and bookkeeping."""

import dataclasses

import numpy as np
import pytest

from app.lab.suction_bench import BENCH_CONFIG
from core.autonomy import LoopConfig, Phase
from sim.trial import Decision, Trial, TrialConfig, auto_approve


@pytest.fixture
def make_trial():
    """Trials made through this are closed (their PyBullet client released) afterwards."""
    trials = []

    def make(config, hook=auto_approve):
        trials.append(Trial(config, hook))
        return trials[-1]

    yield make
    for trial in trials:
        trial.close()


SHORT = dataclasses.replace(BENCH_CONFIG, injected_ml=8.0, injection_rate_ml_s=2.0,
                            max_duration_s=25.0, injection="bottom-left",
                            loop=LoopConfig(mode="closed-loop"))


@pytest.mark.slow
def test_a_short_closed_loop_trial_removes_most_of_the_blood(make_trial):
    trial = make_trial(SHORT)
    metrics = trial.run()
    assert metrics.injected_ml == pytest.approx(8.0)
    assert metrics.liquid_suctioned_pct > 60.0, metrics.as_dict()
    assert metrics.executions >= 1 and metrics.time_to_react_s is not None
    assert metrics.max_penetration_mm <= 2.0
    fluid = trial.field.fluid
    # Suction volume accounting: what was injected is in the cavity or was suctioned.
    assert fluid.injected_ml == pytest.approx(fluid.present_ml + fluid.removed_ml, rel=1e-6)
    assert metrics.removed_ml == pytest.approx(fluid.removed_ml)


@pytest.mark.slow
def test_the_tip_rests_where_rest_world_mm_says_after_its_trajectory(make_trial):
    rest_mm = (30.0, 60.0, -8.0)
    config = dataclasses.replace(SHORT, loop=LoopConfig(mode="paper"), injected_ml=4.0,
                                 rest_world_mm=rest_mm, arm_lag_s=0.02)
    trial = make_trial(config)
    trial.run()
    assert trial.metrics.executions == 1
    assert np.linalg.norm(trial.tip_world_mm() - rest_mm) <= 2.0  # the controller's reach


@pytest.mark.slow
def test_online_registration_corrects_a_lab_sized_error_before_the_tool_digs(make_trial):
    """Issue 20's trial: the registration 5 deg / 10 mm off (a lab's). Online, the estimate
    comes within 1.5 mm of the truth within 10 s of the first execution, the tool presses
    at most 3 mm into the tissue, and the cavity is cleared; every accepted update and the
    hold it caused are events with their residual and correction."""
    config = dataclasses.replace(BENCH_CONFIG, loop=LoopConfig(mode="closed-loop"),
                                 injection="top-left", seed=23, calibration_error_deg=5.0,
                                 calibration_error_mm=10.0, max_duration_s=60.0)
    trial = make_trial(config)
    metrics = trial.run()
    assert metrics.registration_within_s is not None and metrics.registration_within_s <= 10.0
    assert metrics.registration_error_mm < 1.5, metrics.as_dict()
    assert metrics.max_penetration_mm <= 3.0, metrics.as_dict()
    assert metrics.liquid_suctioned_pct >= 97.0, metrics.as_dict()
    updates = [e for e in trial.loop.events if e.kind == "registration"]
    assert updates and all({"rms_mm", "correction_mm", "correction_deg"} <= set(e.detail)
                           for e in updates)
    assert any(e.detail["accepted"] and e.detail["correction_mm"] > 5.0 for e in updates)


@pytest.mark.slow
def test_blood_that_stopped_flowing_is_still_planned_on_after_the_proposals_went_unseen(
        make_trial):
    """Issue 20: the first proposals were not approved (vetoed here; in the app, left to
    expire) until the bleed had stopped. The closed loop plans over the blood still lying
    there, and the trial does not end "settled" with the cavity full."""
    bleed_s = SHORT.injected_ml / SHORT.injection_rate_ml_s

    def late_surgeon(proposal):
        return Decision.APPROVE if proposal.created_s > bleed_s + 3.0 else Decision.VETO

    trial = make_trial(dataclasses.replace(SHORT, max_duration_s=40.0), late_surgeon)
    metrics = trial.run()
    assert metrics.end_reason != "settled"
    assert metrics.executions >= 1 and metrics.execute_start_s > bleed_s + 3.0
    assert metrics.liquid_suctioned_pct > 60.0, metrics.as_dict()


def test_nothing_moves_the_arm_without_an_approval(make_trial):
    seen = []

    def veto(proposal):
        seen.append(proposal.id)
        return Decision.VETO

    trial = make_trial(dataclasses.replace(SHORT, max_duration_s=3.0), hook=veto)
    start = trial.psm.measured_js().copy()
    trial.run()
    assert seen, "a trajectory should have been proposed"
    assert len(seen) == len(set(seen))  # a new proposal after each veto
    np.testing.assert_allclose(trial.psm.measured_js(), start, atol=1e-9)
    assert trial.metrics.executions == 0 and trial.metrics.removed_ml == 0.0


def test_waiting_keeps_the_proposal_open_and_the_arm_still(make_trial):
    trial = make_trial(dataclasses.replace(SHORT, max_duration_s=2.0),
                       hook=lambda proposal: Decision.WAIT)
    start = trial.psm.measured_js().copy()
    while not trial.done:
        trial.tick()
    assert trial.phase is Phase.DONE and trial.metrics.ready_s is not None
    np.testing.assert_allclose(trial.psm.measured_js(), start, atol=1e-9)


def test_abort_holds_the_arm_within_one_tick(make_trial):
    trial = make_trial(dataclasses.replace(SHORT, max_duration_s=6.0))
    while trial.phase is not Phase.EXECUTING:
        trial.tick()
    for _ in range(20):
        trial.tick()
    trial.abort()
    held = trial.psm.measured_js().copy()
    for _ in range(50):
        trial.tick()
        if trial.phase is Phase.EXECUTING:  # a later proposal, approved again: stop looking
            break
        np.testing.assert_allclose(trial.psm.measured_js(), held, atol=1e-9)
    assert trial.metrics.aborted


def test_the_tool_mask_covers_the_drawn_tool(make_trial):
    trial = make_trial(dataclasses.replace(SHORT, max_duration_s=1.0))
    trial.run()
    frame = trial.last_frame
    assert frame.tool_mask.any()
    predicted = trial.tool_ignore_mask()
    covered = (predicted & frame.tool_mask).sum() / frame.tool_mask.sum()
    assert covered > 0.95


def test_bad_trial_configs():
    with pytest.raises(ValueError, match="mode must be one of"):
        TrialConfig(loop=LoopConfig(mode="fast"))
    with pytest.raises(ValueError, match="depth"):
        TrialConfig(depth="lidar")
    with pytest.raises(ValueError, match="rest_world_mm"):
        TrialConfig(rest_world_mm=(1.0, 2.0))
    with pytest.raises(ValueError, match="not both"):
        TrialConfig(rest_world_mm=(1.0, 2.0, 3.0), loop=LoopConfig(rest_base_m=(0.0, 0.0, 0.1)))
    with pytest.raises(TypeError, match="LoopConfig"):
        TrialConfig(loop="closed-loop")


@pytest.mark.parametrize("registration", ["online", "fixed"])
def test_a_scope_move_told_as_it_happens_moves_the_registration_with_it(make_trial,
                                                                        registration):
    """The ECM's measured_cp over ROS, in the simulator: told the move, the loop lifts with
    the camera where it now is at once (fixed or online); not told, it is the move's size off
    until the tool seen finds it."""
    from core.registration import correction

    errors = {}
    for known in (False, True):
        config = dataclasses.replace(SHORT, loop=dataclasses.replace(SHORT.loop,
                                                                     registration=registration),
                                     scope_move_s=0.5, scope_move_mm=(4.0, -3.0, 3.0),
                                     scope_move_known=known)
        trial = make_trial(config)
        while trial.time_s < 0.6:
            trial.tick()
        errors[known] = correction(trial.world.T_base_camera_true, trial.loop.T_base_camera)
        moves = [e for e in trial.loop.events if e.kind == "scope_moved"]
        assert bool(moves) is known
        if known:
            assert moves[0].detail["source"] == "ecm"
            assert abs(moves[0].detail["moved_mm"] - float(np.linalg.norm([4, -3, 3]))) < 0.01
            assert trial.loop.reference is not None  # carried to the new view
    assert errors[True][0] < 0.01 and errors[True][1] < 0.01, errors
    assert abs(errors[False][0] - float(np.linalg.norm([4, -3, 3]))) < 0.01, errors
