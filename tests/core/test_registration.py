"""core.registration: T_base_camera from tip pairs, robustly, with the calibration as prior."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.geometry import apply, make_transform, perturb
from core.registration import (
    OnlineRegistration,
    RegistrationParams,
    ScopeWatch,
    correction,
    solve_registration,
)

T_TRUE = make_transform(np.eye(3), [0.0, 0.055, -0.01])  # the trials' camera over the field


def _path_camera_m(n: int, rng: np.random.Generator) -> np.ndarray:
    """Tip positions a suction path sweeps, camera frame, m: 40 mm across, 6 mm of depth."""
    s = np.linspace(0.0, 1.0, n)
    return np.stack([-0.02 + 0.035 * s + 0.004 * np.sin(9 * s),
                     -0.012 + 0.03 * s ** 1.5, 0.094 + 0.006 * rng.random(n)], axis=1)


def _noisy(reg: OnlineRegistration, camera_m: np.ndarray, rng) -> np.ndarray:
    return camera_m + rng.normal(size=camera_m.shape) * np.array(
        [reg.sigma_camera_m(c) for c in camera_m])


def test_exact_pairs_recover_the_transform_from_a_lab_sized_error():
    rng = np.random.default_rng(0)
    prior = perturb(T_TRUE, 5.0, 10.0, rng, length_unit="m")
    camera = _path_camera_m(40, rng)
    base = apply(T_TRUE, camera)
    sigma = np.full_like(camera, 0.0004)
    fit = solve_registration(camera, base, sigma, prior)
    moved_mm, turned_deg = correction(T_TRUE, fit.T_base_camera, base)
    # At the pairs, to a twentieth of a millimetre; the camera's turn about the sweep's own
    # line is held by the prior too, so its angle comes back to within a degree.
    assert moved_mm < 0.05 and turned_deg < 1.0
    assert fit.rms_mm < 0.05 and fit.inlier_count == 40


def test_noise_and_outliers():
    """Sightings with their stated noise and a fifth of them wrong by 20-40 mm (another
    instrument's end): the wrong ones are dropped, the estimate is within a millimetre of
    the truth where the tool worked, and its stated 1-sigma there is honest."""
    rng = np.random.default_rng(1)
    reg = OnlineRegistration(perturb(T_TRUE, 5.0, 10.0, rng, length_unit="m"))
    camera = _path_camera_m(80, rng)
    base = apply(T_TRUE, camera)
    seen = _noisy(reg, camera, rng)
    wrong = rng.random(80) < 0.2
    seen[wrong] += rng.normal(size=(wrong.sum(), 3)) * 0.03 / math.sqrt(3)
    sigma = np.array([reg.sigma_camera_m(c) for c in seen])
    fit = solve_registration(seen, base, sigma, reg.prior)
    assert not np.any(fit.inliers[wrong] & (fit.residuals_mm[wrong] > 10.0))
    assert fit.inliers[~wrong].mean() > 0.95
    moved_mm, _ = correction(T_TRUE, fit.T_base_camera, base)
    assert moved_mm < 1.0
    assert fit.sigma_mm(base) < 1.0


def test_a_straight_sweep_leaves_the_rotation_about_it_to_the_prior():
    """Collinear pairs cannot say how the camera turns about their line: the estimate's
    1-sigma stays small on the line and large off it (not well conditioned there)."""
    rng = np.random.default_rng(2)
    prior = perturb(T_TRUE, 3.0, 5.0, rng, length_unit="m")
    s = np.linspace(0, 1, 30)[:, None]
    camera = np.array([-0.02, 0.0, 0.095]) + s * np.array([0.04, 0.0, 0.0])
    base = apply(T_TRUE, camera)
    fit = solve_registration(camera, base, np.full_like(camera, 0.0004), prior)
    on_line = fit.sigma_mm(base)
    off_line = fit.sigma_mm(apply(T_TRUE, np.array([[0.0, 0.03, 0.095]])))
    assert on_line < 0.5
    assert off_line > 2.0 * on_line


def test_online_estimate_is_accepted_once_conditioned_and_skips_redundant_pairs():
    rng = np.random.default_rng(3)
    prior = perturb(T_TRUE, 5.0, 10.0, rng, length_unit="m")
    reg = OnlineRegistration(prior)
    # A resting tool: the same point again and again adds a pair every min_interval_s.
    rest = np.array([0.0, 0.0, 0.095])
    kept = [reg.add(rest, apply(T_TRUE, rest), 0.0625 * k) for k in range(16)]  # 16 Hz, 1 s
    assert kept == [True, False] * 8  # min_interval_s 0.1: every other
    camera = _path_camera_m(60, rng)
    updates = []
    for i, (c, b) in enumerate(zip(_noisy(reg, camera, rng), apply(T_TRUE, camera),
                                   strict=True)):
        reg.add(c, b, 2.0 + 0.1 * i)
        update = reg.update(2.0 + 0.1 * i)
        if update is not None:
            updates.append(update)
    accepted = [u for u in updates if u.accepted]
    assert accepted and reg.estimated and reg.confirmed
    assert accepted[0].correction_mm > 5.0  # the first accepted estimate corrects the prior
    # Once the calibration is shown wrong, every well-conditioned estimate refines it.
    assert updates[-1].accepted
    moved_mm, _ = correction(T_TRUE, reg.T_base_camera, apply(T_TRUE, camera))
    assert moved_mm < 1.5
    assert set(updates[-1].as_dict()) >= {"rms_mm", "correction_mm", "correction_deg", "pairs"}


def _confirmed_along_a_path(rng: np.random.Generator):
    """An exact prior and 6 s of exact sightings along a path: (registration, the path)."""
    reg = OnlineRegistration(T_TRUE)
    camera = _path_camera_m(60, rng)
    for i, c in enumerate(camera):
        reg.add(c, apply(T_TRUE, c), 0.1 * i)
        reg.update(0.1 * i)
    return reg, camera


def test_the_estimate_follows_a_scope_that_moves():
    rng = np.random.default_rng(4)
    reg, camera = _confirmed_along_a_path(rng)
    # An exact prior is confirmed, not replaced.
    assert reg.confirmed and not reg.estimated
    assert np.array_equal(reg.T_base_camera, T_TRUE)
    # The scope slides 8 mm sideways and 4 mm in (unannounced): the newest pairs disagree.
    T_moved = T_TRUE @ make_transform(np.eye(3), [0.008, 0.0, 0.004])
    moved_seen = False
    for i, c in enumerate(_path_camera_m(60, rng)[::-1]):
        reg.add(c, apply(T_moved, c), 10.0 + 0.1 * i)
        update = reg.update(10.0 + 0.1 * i)
        moved_seen |= bool(update is not None and update.scope_moved)
    assert moved_seen
    error_mm, _ = correction(T_moved, reg.T_base_camera, apply(T_moved, camera))
    assert error_mm < 1.5
    # A known move (the ECM's measured_cp) is followed at once, pairs and all.
    step = make_transform(np.eye(3), [0.0, -0.005, 0.0])
    reg.camera_moved(step)
    error_mm, _ = correction(T_moved @ step, reg.T_base_camera, apply(T_moved, camera))
    assert error_mm < 1.5


def test_a_sighting_off_at_one_resting_spot_for_a_moment_is_not_a_scope_move():
    """A resting tool the tracker sees 4 mm off for 0.8 s (blood on its tip): 8 pairs all
    off, but over less than moved_span_s: the scope stays where it was. Off for 1.5 s it
    counts as a move (a resting tool cannot tell the two apart for longer)."""
    reg, camera = _confirmed_along_a_path(np.random.default_rng(5))
    assert reg.confirmed
    rest = camera[-1]
    off = rest + np.array([0.004, 0.0, 0.0])  # seen 4 mm off, the tool still
    updates = []
    for k in range(8):  # 0.8 s of pairs, about 10 a second
        reg.add(off, apply(T_TRUE, rest), 6.0 + 0.11 * k)
        updates.append(reg.update(6.0 + 0.11 * k, min_new=1))
    assert not any(u is not None and u.scope_moved for u in updates)
    assert np.array_equal(reg.T_base_camera, T_TRUE) or correction(
        T_TRUE, reg.T_base_camera, apply(T_TRUE, camera))[0] < 1.0
    for k in range(8, 15):  # on to 1.5 s
        reg.add(off, apply(T_TRUE, rest), 6.0 + 0.11 * k)
        updates.append(reg.update(6.0 + 0.11 * k, min_new=1))
    assert any(u is not None and u.scope_moved for u in updates)


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 8.0), st.floats(0.0, 15.0), st.integers(0, 10_000))
def test_property_the_fit_is_never_worse_than_the_prior_at_the_pairs(deg, mm, seed):
    rng = np.random.default_rng(seed)
    prior = perturb(T_TRUE, deg, mm, rng, length_unit="m")
    reg = OnlineRegistration(prior)
    camera = _path_camera_m(30, rng)
    base = apply(T_TRUE, camera)
    seen = _noisy(reg, camera, rng)
    fit = solve_registration(seen, base, np.array([reg.sigma_camera_m(c) for c in seen]), prior)
    before, _ = correction(T_TRUE, prior, base)
    after, _ = correction(T_TRUE, fit.T_base_camera, base)
    assert after <= max(before, 2.0)  # noise allows up to 2 mm where the prior was exact
    assert np.isfinite(fit.covariance).all()


def test_bad_input():
    with pytest.raises(ValueError, match="as many"):
        solve_registration(np.zeros((3, 3)), np.zeros((2, 3)), np.ones((3, 3)), T_TRUE)
    with pytest.raises(ValueError, match="finite"):
        solve_registration(np.full((3, 3), np.nan), np.zeros((3, 3)), np.ones((3, 3)), T_TRUE)
    with pytest.raises(ValueError, match="min_pairs"):
        RegistrationParams(min_pairs=2)
    reg = OnlineRegistration(T_TRUE)
    with pytest.raises(ValueError, match="in front"):
        reg.add(np.array([0.0, 0.0, -0.1]), np.zeros(3), 0.0)
    assert reg.update(0.0) is None  # no pairs: nothing to solve
    fit = solve_registration(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), T_TRUE)
    assert np.allclose(fit.T_base_camera, T_TRUE) and fit.pairs == 0


def _scope(x_mm: float, turn_deg: float = 0.0) -> np.ndarray:
    """The scope's pose on its arm: x_mm along the cart's x, turned about its own axis."""
    c, s = math.cos(math.radians(turn_deg)), math.sin(math.radians(turn_deg))
    return make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
                          [x_mm / 1000.0, 0.02, 0.1])


def test_a_scope_move_is_given_once_when_the_scope_has_come_to_rest():
    watch = ScopeWatch(settle_s=0.3)
    rng = np.random.default_rng(3)
    t = 0.0
    for _ in range(100):  # at rest, with the arm's own noise (20 um): no move
        watch.add(perturb(_scope(0.0), 0.01, 0.02, rng, length_unit="m"), t)
        t += 0.01
        assert watch.settled_move() is None
    for i in range(1, 51):  # travelling 5 mm and turning 2 deg over 0.5 s: not yet
        watch.add(_scope(0.1 * i, 0.04 * i), t)
        t += 0.01
        assert watch.settled_move() is None
        assert watch.moving or i < 3  # (under 0.2 mm and 0.1 deg: the noise)
    arrived_s, given = t - 0.01, []  # (the last of those readings was there already)
    for _ in range(60):  # at rest again
        watch.add(_scope(5.0, 2.0), t)
        move = watch.settled_move()
        if move is not None:
            given.append((t, move))
        t += 0.01
    assert len(given) == 1, "one move, given once"
    at_s, move = given[0]
    assert 0.3 - 1e-6 <= at_s - arrived_s <= 0.31  # once at rest for settle_s
    # The move is the new camera in the old one's frame: the truth, within the noise kept.
    expected = np.linalg.inv(_scope(0.0)) @ _scope(5.0, 2.0)
    mm, deg = correction(expected, move)
    assert mm < 0.1 and deg < 0.05, (mm, deg)
    assert not watch.moving


def test_a_scope_watch_ignores_readings_out_of_order_and_not_finite():
    watch = ScopeWatch(settle_s=0.2)
    watch.add(_scope(0.0), 1.0)
    watch.add(_scope(9.0), 0.5)  # older than the newest: dropped
    bad = _scope(9.0)
    bad[0, 3] = math.nan
    watch.add(bad, 1.1)
    assert not watch.moving
    for i in range(40):
        watch.add(_scope(3.0), 1.2 + 0.01 * i)
    move = watch.settled_move()
    assert move is not None and abs(1000 * move[0, 3] - 3.0) < 1e-9
    with pytest.raises(ValueError):
        ScopeWatch(settle_s=0.0)
