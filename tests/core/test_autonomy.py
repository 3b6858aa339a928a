"""The autonomy loop against in-memory ports: proposals, decisions, and every hold it makes."""

import dataclasses

import numpy as np
import pytest

from core.autonomy import AutonomyLoop, Decision, LoopConfig, Phase, auto_approve, wait
from core.ports import OperatingState
from tests.mocks.arm import FakeArm
from tests.mocks.world import (
    FakeValve,
    FlatDepth,
    ManualClock,
    ScriptedCamera,
    calibration,
    growing_stream,
)

FRAMES, _ = growing_stream(frames=150, front_px_per_frame=6)


def make_loop(hook=auto_approve, mode="paper", realtime=False, stall_at=None, depth_mm=100.0,
              arm=True, valve=None, registration="fixed", loop_kwargs=(), **arm_kwargs):
    clock = ManualClock(realtime)
    fake_arm = FakeArm(clock=clock.now_s, **arm_kwargs) if arm else None
    loop = AutonomyLoop(ScriptedCamera(clock, FRAMES, stall_at=stall_at), calibration(), clock,
                        arm=fake_arm, depth=FlatDepth(depth_mm), valve=valve or FakeValve(),
                        # A manual clock that calls itself real time: detected inline,
                        # as the steps come faster than any wall clock's.
                        config=LoopConfig(mode=mode, detect_on_thread=False,
                                          registration=registration, **dict(loop_kwargs)),
                        hook=hook)
    return loop, clock, fake_arm


def run(loop, clock, until, max_steps=3000):
    for _ in range(max_steps):
        loop.step()
        if until(loop):
            return
        clock.t_s += 0.01
    raise AssertionError(f"not reached in {max_steps} steps; events: {kinds(loop)}")


def kinds(loop):
    return [e.kind for e in loop.events]


def executing(loop):
    return loop.phase is Phase.EXECUTING and len(loop.arm.servos) >= 5


def test_a_proposal_is_lifted_approved_executed_and_the_tip_rests():
    offered = []

    def approve(proposal):
        offered.append(proposal)
        return Decision.APPROVE

    loop, clock, arm = make_loop(hook=approve)
    run(loop, clock, lambda lp: "rested" in kinds(lp))
    assert kinds(loop)[:4] == ["proposal", "valve", "execute", "executed"]
    assert loop.metrics.executions == 1 and loop.phase is Phase.HOLDING  # the paper's one
    # Goals on the flat tissue 100 mm under the camera: base z = -0.02 - 0.1 m.
    np.testing.assert_allclose(offered[0].waypoints_base_m[:, 2], -0.12, atol=1e-6)
    # The tip probed 5 mm below them (to within the 2 mm reach), never further.
    servos = np.array(arm.servos)
    assert -0.125 - 1e-6 <= servos[:, 2].min() <= -0.123 + 1e-6
    assert loop.valve.is_open  # the tip rests at the source with the suction on


def test_nothing_moves_without_an_approval():
    loop, clock, arm = make_loop(hook=wait)
    run(loop, clock, lambda lp: clock.t_s > 2.0)
    assert loop.phase is Phase.PROPOSED and loop.proposal.executable
    assert arm.servos == [] and not loop.valve.is_open


def test_a_veto_waits_out_the_cooldown_then_proposes_anew():
    seen = []

    def veto(proposal):
        seen.append((proposal.id, proposal.created_s))
        return Decision.VETO

    loop, clock, arm = make_loop(hook=veto)
    run(loop, clock, lambda lp: len(seen) >= 2)
    assert seen[1][0] == seen[0][0] + 1
    assert seen[1][1] - seen[0][1] >= loop.config.veto_cooldown_s
    assert arm.servos == []


def _holds_with(loop, arm, reason_part):
    assert loop.phase is Phase.HOLDING
    assert reason_part in loop.fault
    assert kinds(loop)[-1] == "fault" and reason_part in loop.events[-1].detail["reason"]
    assert arm.calls[-1][0] == "hold"  # nothing was sent after the hold
    assert not loop.valve.is_open


def test_a_camera_that_stalls_mid_path_holds_the_arm():
    loop, clock, arm = make_loop(stall_at=40)
    frames_at, servos_at = [], []
    read, servo = loop.frames.read, arm.servo_cp

    def timed_read():
        frame = read()
        if frame is not None:
            frames_at.append(clock.t_s)
        return frame

    def timed_servo(position_m):
        servos_at.append(clock.t_s)
        servo(position_m)

    loop.frames.read, arm.servo_cp = timed_read, timed_servo
    run(loop, clock, lambda lp: lp.fault is not None)
    _holds_with(loop, arm, "no camera frame")
    # No step on a view older than the limit, not even in the tick that holds.
    assert servos_at and max(servos_at) - frames_at[-1] <= loop.config.frame_stall_s
    before = len(arm.calls)
    for _ in range(20):
        clock.t_s += 0.01
        loop.step()
    assert len(arm.calls) == before


def test_an_arm_that_faults_mid_path_is_held_and_the_reason_recorded():
    loop, clock, arm = make_loop(fail_after=10)
    run(loop, clock, lambda lp: lp.fault is not None)
    _holds_with(loop, arm, "FAULT")
    assert arm.state is OperatingState.FAULT and len(arm.servos) == 10


def test_depth_that_is_nan_proposes_nothing_and_says_why():
    loop, clock, arm = make_loop(depth_mm=np.nan)
    run(loop, clock, lambda lp: "skipped" in kinds(lp))
    run(loop, clock, lambda lp: clock.t_s > 2.0)
    assert loop.proposal is None and loop.phase is Phase.DETECTING
    assert kinds(loop).count("skipped") == 1  # recorded once, not every frame
    assert "no valid depth" in loop.events[0].detail["reason"]
    assert arm.servos == []


def test_a_valve_that_fails_keeps_the_arm_still():
    loop, clock, arm = make_loop(valve=FakeValve(fail=True))
    run(loop, clock, lambda lp: lp.fault is not None)
    assert "valve" in loop.fault and arm.servos == []
    assert [e.detail.get("ok") for e in loop.events if e.kind == "valve"] == [False]


def test_an_unconfirmed_online_registration_lifts_the_path_higher():
    """Until the tool seen confirms the calibration (here it never can: the scripted camera
    has no right eye), every path is followed unconfirmed_clearance_mm higher: a lab's
    wrong calibration cannot press the tool into the tissue."""
    waypoints = {}
    for registration in ("fixed", "online"):
        loop, clock, arm = make_loop(hook=wait, registration=registration,
                                     loop_kwargs={"registration_wait_s": 0.0})
        run(loop, clock, lambda lp: lp.phase is Phase.PROPOSED)
        waypoints[registration] = loop.proposal.waypoints_base_m
        assert (loop.registration is None) is (registration == "fixed")
    lift = waypoints["online"] - waypoints["fixed"]
    up = -np.asarray(loop.control_params.gravity_base)
    np.testing.assert_allclose(lift, np.tile(up * LoopConfig().unconfirmed_clearance_mm / 1000,
                                             (len(lift), 1)), atol=1e-9)


def test_online_the_first_proposal_waits_for_the_resting_tool_then_goes_higher():
    """The first trajectory waits registration_wait_s for the tool at rest to check the
    calibration (it never can here: the scripted camera has no right eye), recorded once;
    then it is proposed all the same, followed higher."""
    fixed, fixed_clock, _ = make_loop(hook=wait)
    run(fixed, fixed_clock, lambda lp: lp.phase is Phase.PROPOSED)
    loop, clock, arm = make_loop(hook=wait, registration="online")
    run(loop, clock, lambda lp: lp.phase is Phase.PROPOSED)
    waited = [e for e in loop.events if e.kind == "skipped"]
    assert [e.detail["reason"] for e in waited] == ["the resting tool is checking the calibration"]
    assert loop.proposal.created_s - waited[0].time_s == pytest.approx(
        LoopConfig().registration_wait_s, abs=0.05)
    assert loop.proposal.created_s > fixed.proposal.created_s + 1.0
    assert arm.servos == []


def _steps(loop, clock, n: int) -> None:
    for _ in range(n):
        clock.t_s += 0.01
        loop.step()


def test_a_valve_that_will_not_close_holds_the_arm_for_good():
    """Aborted mid-path, the valve refuses to close: the arm is held (first), the loop holds
    on a VALVE fault that no resume clears, and the closed loop never executes again, though
    its hook approves everything."""
    loop, clock, arm = make_loop(mode="closed-loop", valve=FakeValve(fail_close=True))
    run(loop, clock, executing)
    loop.abort("aborted by a test")
    assert arm.calls[-1][0] == "hold"
    assert loop.phase is Phase.HOLDING and "did not close" in loop.fault
    assert "needs a person" in loop.resume("surgeon")
    sent = len(arm.servos)
    _steps(loop, clock, 300)
    assert len(arm.servos) == sent and loop.phase is Phase.HOLDING
    assert "execute" not in kinds(loop)[kinds(loop).index("abort"):]


def test_a_valve_that_will_not_close_at_a_fault_is_named_in_it():
    loop, clock, arm = make_loop(fail_after=10, valve=FakeValve(fail_close=True))
    run(loop, clock, lambda lp: lp.fault is not None)
    assert "FAULT" in loop.fault and "did not close" in loop.fault
    assert "needs a person" in loop.resume("surgeon")


def test_an_arm_that_does_not_answer_at_approval_declines_the_proposal():
    """A CRTK timeout (a RuntimeError) while the trajectory is checked: step() does not
    raise; the proposal is declined with why, the arm told to hold, nothing streamed."""
    loop, clock, arm = make_loop(hook=wait)
    run(loop, clock, lambda lp: lp.phase is Phase.PROPOSED)

    def timeout():
        raise TimeoutError("no operating_state from /PSM1 within 1.0 s")
    arm.operating_state = timeout
    loop.hook = auto_approve
    loop.step()
    declined = [e for e in loop.events if e.kind == "declined"]
    assert declined and "did not answer" in declined[-1].detail["reason"]
    assert "TimeoutError" in declined[-1].detail["reason"]
    assert loop.phase is Phase.DETECTING and arm.servos == [] and arm.holds >= 1


def _raises(message: str):
    def call(*_args):
        raise RuntimeError(message)
    return call


@pytest.mark.parametrize(("break_it", "cause", "words"), [
    (lambda arm: setattr(arm, "measured_cp", _raises("CRTK timeout")), "arm", "CRTK timeout"),
    (lambda arm: setattr(arm, "servo_cp", _raises("connection lost")), "arm", "connection"),
    (lambda arm: setattr(arm, "state", OperatingState.FAULT), "control", "FAULT"),
])  # (a goal not reached in time: tests/core/test_control.py, a stuck arm)
def test_each_way_the_arm_fails_mid_path_holds_with_its_cause(break_it, cause, words):
    """Every branch of the loop's control tick that holds, with the cause the dashboard
    shows and whether a surgeon may resume it (both resumable once the arm answers)."""
    loop, clock, arm = make_loop()
    run(loop, clock, executing)
    break_it(arm)
    run(loop, clock, lambda lp: lp.fault is not None, max_steps=1000)
    assert str(loop.fault_cause) == cause and words in loop.fault, loop.fault
    assert loop.phase is Phase.HOLDING and not loop.valve.is_open
    assert kinds(loop)[-1] == "fault"


def test_an_abort_the_arm_refuses_to_hold_for_holds_the_loop():
    loop, clock, arm = make_loop(mode="closed-loop", hook=wait)
    run(loop, clock, lambda lp: lp.phase is Phase.PROPOSED)

    def refuse():
        raise RuntimeError("hold refused: no answer")
    arm.hold = refuse
    loop.abort("aborted by a test")
    assert loop.phase is Phase.HOLDING and "hold() refused" in loop.fault
    assert loop.proposal is None and kinds(loop)[-1] == "fault"


def test_an_arm_that_faults_while_the_tool_rests_is_held_and_recorded():
    loop, clock, arm = make_loop(mode="closed-loop", hook=wait)
    loop.hook = auto_approve
    run(loop, clock, lambda lp: lp.resting)
    loop.hook = wait
    arm.state = OperatingState.FAULT
    run(loop, clock, lambda lp: lp.fault is not None, max_steps=50)
    assert loop.phase is Phase.HOLDING and not loop.resting
    assert kinds(loop)[-1] == "fault" and not loop.valve.is_open


def test_a_late_tick_on_the_wall_clock_holds():
    loop, clock, arm = make_loop(realtime=True)
    run(loop, clock, executing)
    clock.t_s += 0.3  # the process was stalled longer than hold_tick_gap_s
    loop.step()
    _holds_with(loop, arm, "control tick 300 ms after the last (limit 200 ms")


def _stop_reports(loop, clock, arm) -> None:
    """The arm's reports stop coming (measured_cp keeps its stamp) for 120 ms of ticks."""
    measured_at = clock.t_s
    arm.clock = lambda: measured_at
    for _ in range(12):
        clock.t_s += 0.01
        loop.step()


def test_a_short_gap_pauses_the_execution_and_it_goes_on():
    """A tick 100 ms late (under hold_tick_gap_s, 200 ms) pauses the servo stream; the same
    approved execution goes on, recorded; nothing holds."""
    loop, clock, arm = make_loop(realtime=True)
    run(loop, clock, executing)
    sent = len(arm.servos)
    clock.t_s += 0.1
    loop.step()
    assert loop.phase is Phase.EXECUTING and loop.fault is None
    assert kinds(loop)[-1] == "paused" and loop.events[-1].detail["gap_ms"] == pytest.approx(
        100.0, abs=1.0)
    for _ in range(5):
        clock.t_s += 0.01
        loop.step()
    assert len(arm.servos) > sent and loop.phase is Phase.EXECUTING


def test_a_hold_is_resumed_only_once_its_cause_has_cleared():
    loop, clock, arm = make_loop()
    assert "not holding" in loop.resume("surgeon")
    run(loop, clock, executing)
    _stop_reports(loop, clock, arm)
    assert loop.fault is not None and str(loop.fault_cause) == "stale pose"
    refusal = loop.resume("surgeon")
    assert refusal is not None and "still" in refusal and loop.phase is Phase.HOLDING
    arm.clock = clock.now_s  # the reports come again
    servos = len(arm.servos)
    assert loop.resume_refusal() is None
    assert loop.resume("surgeon") is None
    assert loop.phase is Phase.DETECTING and loop.fault is None
    event = loop.events[-1]
    assert event.kind == "resume" and event.detail["by"] == "surgeon"
    assert "measured_cp" in event.detail["fault"] and len(arm.servos) == servos


def test_a_stalled_camera_or_a_failed_valve_cannot_be_resumed_until_fixed():
    loop, clock, arm = make_loop(stall_at=40)
    run(loop, clock, lambda lp: lp.fault is not None)
    assert "no frames" in loop.resume("surgeon")
    loop, clock, arm = make_loop(valve=FakeValve(fail=True))
    run(loop, clock, lambda lp: lp.fault is not None)
    assert "needs a person" in loop.resume("surgeon")


def test_a_stale_pose_holds():
    loop, clock, arm = make_loop()
    run(loop, clock, executing)
    _stop_reports(loop, clock, arm)
    _holds_with(loop, arm, "measured_cp is")


def test_abort_holds_at_once_and_nothing_follows():
    loop, clock, arm = make_loop(mode="closed-loop")
    run(loop, clock, executing)
    assert loop.abort("aborted by a test")
    assert arm.calls[-1][0] == "hold" and loop.metrics.aborted
    assert loop.phase is Phase.DETECTING and not loop.valve.is_open
    sent = len(arm.servos)
    loop.hook = wait
    for _ in range(50):
        clock.t_s += 0.01
        loop.step()
    assert len(arm.servos) == sent
    assert [e.kind for e in loop.events if e.kind == "abort"] == ["abort"]


def test_without_an_arm_proposals_are_advice_and_approval_is_declined():
    loop, clock, _ = make_loop(arm=False)
    assert loop.advisory
    run(loop, clock, lambda lp: "declined" in kinds(lp))
    declined = next(e for e in loop.events if e.kind == "declined")
    assert declined.detail["reason"] == "no arm is connected"
    assert "execute" not in kinds(loop)


def test_closed_loop_takes_its_reference_from_the_first_frame():
    loop, clock, _ = make_loop(mode="closed-loop", hook=wait)
    loop.step()
    assert kinds(loop)[0] == "reference"
    np.testing.assert_allclose(loop.reference.depth_mm, 100.0, rtol=1e-5)
    np.testing.assert_array_equal(loop.reference.image, FRAMES[0])


def test_frames_of_the_wrong_size_are_a_fault_not_a_crash():
    clock = ManualClock()
    small = [f[:120, :160] for f in FRAMES]
    arm = FakeArm(clock=clock.now_s)
    loop = AutonomyLoop(ScriptedCamera(clock, small), calibration(), clock, arm=arm,
                        depth=FlatDepth())
    loop.step()
    assert loop.phase is Phase.HOLDING and "160x120" in loop.fault


def test_bad_loop_configs():
    with pytest.raises(ValueError, match="mode"):
        LoopConfig(mode="fast")
    with pytest.raises(ValueError, match="frame_stall_s"):
        LoopConfig(frame_stall_s=-1.0)


def test_the_descent_is_learnt_where_passed_blood_is_seen_and_waits_where_the_tool_hides_it():
    """Closed loop: blood still seen where the tool passed lowers the goals there by a step;
    passed pixels the resting tool hides keep waiting for a view (its shaft often lies over
    its own path), then are judged like the rest."""
    loop, clock, arm = make_loop(mode="closed-loop", hook=wait)
    run(loop, clock, lambda lp: lp.reference is not None)
    h, w = loop.camera.shape
    passed = np.zeros((h, w), bool)
    passed[:, : w // 2] = True
    loop._passed = passed.copy()
    covered = np.ones((h, w), bool)  # blood seen everywhere...
    hidden = np.zeros((h, w), bool)
    hidden[:, : w // 4] = True  # ...but the tool hides the first quarter
    loop._descend(covered, hidden)
    step = LoopConfig().descent_step_mm
    assert np.all(loop._descent_mm[:, w // 4: w // 2] == step)
    assert not loop._descent_mm[:, : w // 4].any() and not loop._descent_mm[:, w // 2:].any()
    assert loop._passed is not None and loop._passed[:, : w // 4].all()
    loop._descend(covered, np.zeros((h, w), bool))  # the tool has moved away
    assert np.all(loop._descent_mm[:, : w // 4] == step)
    assert np.all(loop._descent_mm[:, w // 4: w // 2] == step)  # judged once per pass
    assert loop._passed is None


def _scripted_readiness(loop, allow):
    """Each detected frame's `ready` as the pipeline says, and'ed with allow(index); the
    readiness of every detection, in order."""
    history = []
    step = loop.perception.pipeline.step

    def scripted(image, ignore=None):
        result = step(image, ignore=ignore)
        result = dataclasses.replace(result, ready=result.ready and allow(len(history)))
        history.append(result.ready)
        return result

    loop.perception.pipeline.step = scripted
    return history


def test_a_trajectory_is_proposed_once_ready_in_confirm_frames_detections_in_a_row():
    n = LoopConfig().confirm_frames
    assert n > 1
    loop, clock, arm = make_loop(hook=wait)
    history = _scripted_readiness(loop, lambda i: True)
    run(loop, clock, lambda lp: "proposal" in kinds(lp))
    assert history[-n:] == [True] * n  # proposed at the n-th ready detection in a row
    assert True not in history[:-n]
    # A trajectory ready in n - 1 detections at a time, never n, is never proposed.
    loop, clock, arm = make_loop(hook=wait)
    history = _scripted_readiness(loop, lambda i: i % n != 0)
    run(loop, clock, lambda lp: history.count(True) >= 30)
    assert "proposal" not in kinds(loop) and arm.servos == []
    with pytest.raises(ValueError, match="confirm_frames"):
        LoopConfig(confirm_frames=0)
