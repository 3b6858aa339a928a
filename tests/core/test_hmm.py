import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.hmm import HMMFilter, HMMParams, detect, neighbour_any, predict, update, update_soft

PAPER = HMMParams()
probabilities = st.floats(0.0, 1.0, allow_nan=False)


def inclusion_exclusion(ps):
    """Eq. (10) literally: sum over non-empty subsets J of (-1)^(|J|-1) prod_{i in J} p_i."""
    total = 0.0
    for j in range(1, len(ps) + 1):
        for subset in itertools.combinations(ps, j):
            total += (-1) ** (j - 1) * np.prod(subset)
    return total


def test_predict_hand_computed_single_blood_pixel():
    prob = np.zeros((3, 3), np.float32)
    prob[1, 1] = 1.0
    four = predict(prob, PAPER)
    assert four[1, 1] == pytest.approx(0.98)  # stays blood
    assert four[0, 1] == pytest.approx(0.85)  # spreads to the 4-neighbours
    assert four[0, 0] == pytest.approx(0.01)  # a corner is no 4-neighbour: source rate only
    eight = predict(prob, HMMParams(neighbours=8))
    assert eight[0, 0] == pytest.approx(0.85)


def test_predict_hand_computed_mixed():
    # p = 0.5 with one neighbour at 0.5 (4-neighbourhood): k = 0.5
    prob = np.array([[0.5, 0.5]], np.float32)
    expected = 0.98 * 0.5 + 0.5 * (0.85 * 0.5 + 0.01 * 0.5)
    np.testing.assert_allclose(predict(prob, PAPER), [[expected, expected]], rtol=1e-6)


def test_update_hand_computed():
    prior = np.full((1, 2), 0.1, np.float32)
    post = update(prior, np.array([[True, False]]), PAPER)
    assert post[0, 0] == pytest.approx(0.95 * 0.1 / (0.95 * 0.1 + 0.2 * 0.9))  # 0.34545
    assert post[0, 1] == pytest.approx(0.05 * 0.1 / (0.05 * 0.1 + 0.8 * 0.9))  # 0.00690


def test_hidden_pixels_keep_their_last_posterior():
    hmm = HMMFilter()
    z = np.zeros((3, 4), bool)
    z[:, :2] = True
    first = hmm.step(z).copy()
    observed = np.ones((3, 4), bool)
    observed[:, 2] = False  # hidden, next to blood: the spread model must not fill it
    second = hmm.step(z, observed)
    np.testing.assert_array_equal(second[:, 2], first[:, 2])
    assert (second[:, 0] > first[:, 0]).all() and (second[:, 3] < first[:, 3]).all()


@settings(max_examples=200)
@given(st.lists(probabilities, min_size=1, max_size=8))
def test_closed_form_equals_inclusion_exclusion(ps):
    closed = 1.0 - np.prod([1.0 - p for p in ps])
    assert closed == pytest.approx(inclusion_exclusion(ps), abs=1e-9)


@settings(max_examples=50)
@given(arrays(np.float32, (4, 5), elements=st.floats(0, 1, width=32)), st.sampled_from([4, 8]))
def test_neighbour_any_matches_inclusion_exclusion_per_pixel(prob, neighbours):
    got = neighbour_any(prob, neighbours)
    offsets = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    if neighbours == 8:
        offsets += [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    for r, c in itertools.product(range(4), range(5)):
        ps = [float(prob[r + dr, c + dc]) for dr, dc in offsets
              if 0 <= r + dr < 4 and 0 <= c + dc < 5]
        assert got[r, c] == pytest.approx(inclusion_exclusion(ps), abs=1e-5)


params_strategy = st.builds(
    HMMParams, gamma_o=st.floats(0, 5), p_detect_blood=probabilities,
    p_detect_clear=probabilities, p_initial=probabilities, p_stay=probabilities,
    p_spread=probabilities, p_source=probabilities, neighbours=st.sampled_from([4, 8]))


@settings(max_examples=200)
@given(arrays(np.float32, (5, 6), elements=st.floats(0, 1, width=32)),
       arrays(bool, (5, 6)), params_strategy)
def test_probabilities_stay_in_unit_interval(prob, z, params):
    prior = predict(prob, params)
    post = update(prior, z, params)
    for p in (prior, post):
        assert p.dtype == np.float32
        assert np.all(np.isfinite(p)) and p.min() >= 0.0 and p.max() <= 1.0


@settings(max_examples=30)
@given(st.lists(arrays(bool, (4, 4)), min_size=1, max_size=20), params_strategy)
def test_filter_stays_in_unit_interval_over_a_stream(zs, params):
    hmm = HMMFilter(params)
    for z in zs:
        p = hmm.step(z)
        assert np.all(np.isfinite(p)) and 0.0 <= p.min() and p.max() <= 1.0


def test_filter_first_step_predicts_from_the_initial_map():
    hmm = HMMFilter()
    z = np.array([[True, False, False]])
    p0 = np.full((1, 3), PAPER.p_initial, np.float32)
    np.testing.assert_allclose(hmm.step(z), update(predict(p0, PAPER), z, PAPER))


def test_steady_detections_converge_to_blood_and_clear():
    hmm = HMMFilter()
    z = np.zeros((6, 6), bool)
    z[:, :3] = True
    for _ in range(10):
        p = hmm.step(z)
    assert p[:, :2].min() > 0.95 and p[:, 4:].max() < 0.05


def test_filter_rejects_shape_change_and_reset_allows_it():
    hmm = HMMFilter()
    hmm.step(np.zeros((4, 4), bool))
    with pytest.raises(ValueError, match="reset"):
        hmm.step(np.zeros((5, 4), bool))
    hmm.reset()
    assert hmm.step(np.zeros((5, 4), bool)).shape == (5, 4)


def test_detect_threshold_is_strict_and_nan_is_no_detection():
    mag = np.array([[0.44, 0.45, 0.46, np.nan]], np.float32)
    assert detect(mag, 0.45).tolist() == [[False, False, True, False]]
    with pytest.raises(ValueError, match="2-D"):
        detect(np.zeros((2, 2, 2)), 0.45)


@pytest.mark.parametrize("kwargs", [dict(p_stay=1.2), dict(p_detect_clear=-0.1),
                                    dict(neighbours=6), dict(gamma_o=-1.0),
                                    dict(gamma_o=float("nan"))])
def test_bad_parameters_are_refused(kwargs):
    with pytest.raises(ValueError):
        HMMParams(**kwargs)


@settings(max_examples=200)
@given(arrays(np.float32, (5, 6), elements=st.floats(0, 1, width=32)),
       arrays(bool, (5, 6)), params_strategy)
def test_soft_update_with_the_two_constants_is_the_binary_update(prior, z, params):
    like_blood = np.where(z, params.p_detect_blood, 1.0 - params.p_detect_blood)
    like_clear = np.where(z, params.p_detect_clear, 1.0 - params.p_detect_clear)
    np.testing.assert_array_equal(update_soft(prior, like_blood, like_clear),
                                  update(prior, z, params))


def test_soft_update_hand_computed_and_common_factor_free():
    prior = np.array([[0.1, 0.5, 0.5]], np.float32)
    post = update_soft(prior, np.array([[3.0, 1.0, 0.0]]), np.array([[1.0, 1.0, 2.0]]))
    np.testing.assert_allclose(post, [[0.3 / (0.3 + 0.9), 0.5, 0.0]], rtol=1e-6)
    # Only the ratio counts: P(o) may be left in both.
    np.testing.assert_allclose(update_soft(prior, 7.0 * 3.0, 7.0 * 1.0),
                               update_soft(prior, 3.0, 1.0), rtol=1e-6)
    # Both likelihoods zero: no information, the prior stands.
    np.testing.assert_array_equal(update_soft(prior, 0.0, 0.0), prior)


likelihood_maps = arrays(np.float32, (4, 4), elements=st.floats(0, 1e3, width=32))


@settings(max_examples=100)
@given(arrays(np.float32, (4, 4), elements=st.floats(0, 1, width=32)), likelihood_maps,
       likelihood_maps)
def test_soft_update_stays_in_unit_interval(prior, like_blood, like_clear):
    post = update_soft(prior, like_blood, like_clear)
    assert post.dtype == np.float32
    assert np.all(np.isfinite(post)) and post.min() >= 0.0 and post.max() <= 1.0


@settings(max_examples=30)
@given(st.lists(arrays(bool, (4, 4)), min_size=1, max_size=10), params_strategy)
def test_step_soft_with_the_constants_follows_step(zs, params):
    hard, soft = HMMFilter(params), HMMFilter(params)
    observed = np.ones((4, 4), bool)
    observed[0] = False
    for z in zs:
        like_blood = np.where(z, params.p_detect_blood, 1.0 - params.p_detect_blood)
        like_clear = np.where(z, params.p_detect_clear, 1.0 - params.p_detect_clear)
        np.testing.assert_array_equal(soft.step_soft(like_blood, like_clear, observed),
                                      hard.step(z, observed))


def test_step_soft_refuses_bad_likelihoods():
    hmm = HMMFilter()
    with pytest.raises(ValueError, match="differ in shape"):
        hmm.step_soft(np.ones((3, 3)), np.ones((3, 4)))
    with pytest.raises(ValueError, match=">= 0"):
        hmm.step_soft(-np.ones((3, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="2-D"):
        hmm.step_soft(np.ones(3), np.ones(3))
