import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.planner import PlannerParams, clearance_reward, path_cost, plan_path, trajectory_ready

NEIGHBOURS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]


def brute_force_cost(region, start, end, reward):
    """Least cost over every simple 8-connected path inside the region (exhaustive DFS)."""
    best = math.inf
    h, w = region.shape

    def walk(node, seen, cost):
        nonlocal best
        if cost >= best:
            return
        if node == end:
            best = cost
            return
        for dr, dc in NEIGHBOURS:
            q = (node[0] + dr, node[1] + dc)
            if 0 <= q[0] < h and 0 <= q[1] < w and region[q] and q not in seen:
                seen.add(q)
                walk(q, seen, cost + math.hypot(dr, dc) - reward[q])
                seen.remove(q)

    walk(start, {start}, 0.0)
    return best


def test_clearance_reward_known_values():
    region = np.zeros((9, 9), bool)
    region[1:8, 1:8] = True  # 7x7 square: rings of depth 0..3
    reward = clearance_reward(region)
    assert reward[1, 1] == 0.0 and reward[0, 0] == 0.0
    assert reward[2, 2] == pytest.approx(0.2)
    assert reward[3, 3] == pytest.approx(0.4)
    assert reward[4, 4] == pytest.approx(0.6)  # the centre survives 3 erosions
    full = clearance_reward(np.ones((20, 20), bool))
    assert full.max() == pytest.approx(0.8)  # capped at gamma_r = 4 erosions


def test_path_is_drawn_to_the_middle_of_a_band():
    band = np.zeros((5, 9), bool)
    band[1:4, :] = True
    path = plan_path(band, (1, 0), (1, 8))
    assert path[:, 0].tolist() == [1, 2, 2, 2, 2, 2, 2, 2, 1]
    assert path[0].tolist() == [1, 0] and path[-1].tolist() == [1, 8]


def test_without_reward_it_is_a_plain_shortest_path():
    region = np.ones((5, 5), bool)
    path = plan_path(region, (0, 0), (4, 4), PlannerParams(gamma_r=0))
    assert len(path) == 5  # the diagonal
    assert path_cost(path, np.zeros((5, 5))) == pytest.approx(4 * math.sqrt(2))


def test_path_goes_around_an_obstacle():
    region = np.ones((5, 7), bool)
    region[0:4, 3] = False  # a wall with a gap at the bottom
    path = plan_path(region, (0, 0), (0, 6))
    assert region[path[:, 0], path[:, 1]].all()
    assert (path[:, 0] == 4).any()


def test_unreachable_end_gives_an_empty_path():
    region = np.zeros((3, 5), bool)
    region[:, 0] = region[:, 4] = True
    assert plan_path(region, (0, 0), (0, 4)).shape == (0, 2)


def test_start_equals_end():
    assert plan_path(np.ones((3, 3), bool), (1, 1), (1, 1)).tolist() == [[1, 1]]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(arrays(bool, st.sampled_from([(3, 3), (3, 4), (2, 5)]), elements=st.booleans()),
       st.data())
def test_dijkstra_matches_brute_force_on_small_grids(region, data):
    cells = [tuple(int(v) for v in c) for c in np.argwhere(region)]
    if len(cells) < 2:
        return
    start = data.draw(st.sampled_from(cells))
    end = data.draw(st.sampled_from(cells))
    params = PlannerParams(gamma_r=data.draw(st.integers(0, 2)), r=0.3)
    reward = clearance_reward(region, params)
    expected = brute_force_cost(region, start, end, reward)
    path = plan_path(region, start, end, params)
    if math.isinf(expected):
        assert len(path) == 0
        return
    assert path_cost(path, reward) == pytest.approx(expected, abs=1e-6)  # float32 reward
    assert tuple(path[0]) == start and tuple(path[-1]) == end
    assert region[path[:, 0], path[:, 1]].all()


def test_ready_counts_moves():
    params = PlannerParams(gamma_t=3)
    assert not trajectory_ready(np.zeros((4, 2)), params)  # 3 moves, not > 3
    assert trajectory_ready(np.zeros((5, 2)), params)


def test_bad_input():
    with pytest.raises(ValueError, match="below 1"):
        PlannerParams(gamma_r=5, r=0.2)
    region = np.zeros((4, 4), bool)
    region[1:3, 1:3] = True
    with pytest.raises(ValueError, match="outside the blood region"):
        plan_path(region, (0, 0), (2, 2))
    with pytest.raises(ValueError, match="outside the"):
        plan_path(region, (1, 1), (9, 9))
    with pytest.raises(ValueError, match="bool"):
        plan_path(region.astype(np.uint8), (1, 1), (2, 2))
