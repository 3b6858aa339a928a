"""core.kinematics: the DH chain, its closed form, and the IK's refusals."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.kinematics import (
    JOINT_LIMITS,
    MIN_TIP_DISTANCE_M,
    TOOL_LENGTH_M,
    IKError,
    fk,
    fk_tip,
    ik_tip,
    within_limits,
)

INSERTION_OFFSET_M = 0.4318
Q3_MIN_REACHABLE = MIN_TIP_DISTANCE_M + INSERTION_OFFSET_M - TOOL_LENGTH_M  # 0.0626 m

# Joint positions anywhere inside the limits (q3 over its whole stroke, even behind the RCM).
any_q = st.tuples(*(st.floats(float(lo), float(hi)) for lo, hi in JOINT_LIMITS))
# Strictly inside the limits and at least 47 mm out, with a margin for rounding.
reachable_q = st.tuples(st.floats(-1.588 + 1e-9, 1.588 - 1e-9),
                        st.floats(-0.925 + 1e-9, 0.925 - 1e-9),
                        st.floats(Q3_MIN_REACHABLE + 1e-9, 0.24 - 1e-9))


def test_known_value():
    # L = 0.1 - 0.4318 + 0.4162 = 0.0844 m straight down the -z axis.
    np.testing.assert_allclose(fk_tip(np.array([0.0, 0.0, 0.1])), [0.0, 0.0, -0.0844],
                               atol=1e-12)
    T = fk(np.array([0.0, 0.0, 0.1]))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, -0.0844], atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)  # z along the shaft


def test_yaw_and_pitch_directions():
    L = 0.1 - INSERTION_OFFSET_M + TOOL_LENGTH_M
    np.testing.assert_allclose(fk_tip(np.array([math.pi / 2, 0.0, 0.1])), [L, 0, 0], atol=1e-12)
    np.testing.assert_allclose(fk_tip(np.array([0.0, math.pi / 2, 0.1])), [0, -L, 0], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(any_q)
def test_fk_chain_equals_closed_form(q):
    T = fk(np.array(q))
    np.testing.assert_allclose(T[:3, 3], fk_tip(np.array(q)), atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    # The shaft runs from the RCM through the tip: the tip frame's z is the shaft's direction.
    L = q[2] - INSERTION_OFFSET_M + TOOL_LENGTH_M
    np.testing.assert_allclose(L * T[:3, 2], T[:3, 3], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(reachable_q)
def test_ik_round_trip(q):
    q = np.array(q)
    p = fk_tip(q)
    np.testing.assert_allclose(ik_tip(p), q, atol=1e-9)
    np.testing.assert_allclose(fk_tip(ik_tip(p)), p, atol=1e-12)


@pytest.mark.parametrize("q", [(1.588, 0.0, 0.12), (-1.588, 0.0, 0.12), (0.0, 0.925, 0.12),
                               (0.0, -0.925, 0.12), (0.3, 0.2, 0.24), (0.0, 0.0, 0.24)])
def test_exactly_at_a_limit_is_allowed(q):
    np.testing.assert_allclose(ik_tip(fk_tip(np.array(q))), q, atol=1e-12)


def test_exactly_at_the_minimum_distance_is_allowed():
    np.testing.assert_allclose(ik_tip(np.array([0.0, 0.0, -MIN_TIP_DISTANCE_M])),
                               [0.0, 0.0, Q3_MIN_REACHABLE], atol=1e-12)


def test_the_yaw_pitch_insertion_corner_round_trips():
    # fk_tip of this corner comes back an ulp past the pitch limit; rounding is absorbed.
    q = np.array([1.588, 0.925, 0.24])
    np.testing.assert_allclose(ik_tip(fk_tip(q)), q, atol=1e-12)


@pytest.mark.parametrize("q, joint", [((1.588 + 1e-6, 0.0, 0.12), "outer yaw"),
                                      ((-1.588 - 1e-6, 0.0, 0.12), "outer yaw"),
                                      ((0.0, 0.925 + 1e-6, 0.12), "outer pitch"),
                                      ((0.0, -0.925 - 1e-6, 0.12), "outer pitch"),
                                      ((0.0, 0.0, 0.24 + 1e-6), "insertion")])
def test_just_beyond_a_limit_is_refused(q, joint):
    with pytest.raises(IKError, match=joint):
        ik_tip(fk_tip(np.array(q)))


@pytest.mark.parametrize("r_m", [0.0, 0.001, 0.03, MIN_TIP_DISTANCE_M - 1e-6])
def test_within_47_mm_of_the_rcm_is_refused(r_m):
    with pytest.raises(IKError, match="from the RCM"):
        ik_tip(np.array([0.0, 0.0, -r_m]))


@pytest.mark.parametrize("p", [np.array([0.0, 0.1]), np.array([np.nan, 0.0, -0.1]),
                               np.array([0.0, 0.0, -np.inf])])
def test_malformed_targets_are_refused(p):
    with pytest.raises(IKError, match="finite"):
        ik_tip(p)


def test_within_limits_at_the_corners():
    for corner in itertools.product(*JOINT_LIMITS):
        assert within_limits(np.array(corner))
    assert not within_limits(np.array([0.0, 0.0, -1e-9]))
    assert not within_limits(np.array([1.6, 0.0, 0.1]))


def test_fk_rejects_a_wrong_shape():
    with pytest.raises(ValueError, match="shape"):
        fk(np.zeros(2))
