"""Tests for the virtual-pipe blood model (sim.fluid)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim.fluid import ML_PER_MM3, FluidParams, FluidSim, Sink, Source

FPS_DT = 1.0 / 30.0


def _run(sim: FluidSim, seconds: float, sinks: tuple[Sink, ...] = (), dt: float = FPS_DT) -> None:
    for _ in range(round(seconds / dt)):
        sim.step(dt, sinks)


def _assert_balanced(sim: FluidSim, rel: float = 1e-6) -> None:
    scale = max(sim.injected_ml, 1e-9)
    assert abs(sim.volume_error_ml()) <= rel * scale, (sim.volume_error_ml(), scale)


def _bowl(h: int, w: int, curvature: float = 0.01) -> np.ndarray:
    rr, cc = np.mgrid[0:h, 0:w]
    return curvature * ((rr - (h - 1) / 2) ** 2 + (cc - (w - 1) / 2) ** 2)


# --- volume bookkeeping, non-negativity (property test) ------------------------------------


@st.composite
def scenarios(draw):
    h, w = draw(st.integers(3, 14)), draw(st.integers(3, 14))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    roughness = draw(st.sampled_from([0.0, 0.5, 5.0, 50.0]))
    tilt = draw(st.floats(-2.0, 2.0))
    terrain = roughness * rng.random((h, w)) + tilt * np.arange(w)[None, :]
    cell = st.tuples(st.integers(0, h - 1), st.integers(0, w - 1))
    sources = draw(st.lists(st.builds(
        Source, cell=cell, rate_ml_s=st.floats(0.0, 20.0), total_ml=st.floats(0.0, 5.0),
        radius_cells=st.floats(0.0, 3.0), start_s=st.floats(0.0, 1.0)), min_size=1, max_size=3))
    sinks = draw(st.lists(st.builds(
        Sink, cell=cell, radius_cells=st.floats(0.0, 3.0), max_rate_ml_s=st.floats(0.0, 10.0)),
        max_size=2))
    dts = draw(st.lists(st.floats(1e-4, 0.4), min_size=5, max_size=25))
    cell_mm = draw(st.sampled_from([0.5, 1.0, 2.0]))
    damping = draw(st.sampled_from([0.0, 5.0, 50.0]))
    viscosity = draw(st.sampled_from([0.0, 1.0, 3.3, 100.0]))
    params = FluidParams(cell_mm=cell_mm, damping_per_s=damping, viscosity_mm2_s=viscosity)
    return terrain, params, sources, sinks, dts


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_volume_is_conserved_and_depth_stays_valid(scenario):
    terrain, params, sources, sinks, dts = scenario
    sim = FluidSim(terrain, params, sources)
    for k, dt in enumerate(dts):
        removed_before = sim.removed_ml
        present_before = sim.present_ml
        sim.step(dt, sinks if k % 3 else ())  # sinks on two calls in three
        depth = sim.depth_mm
        assert np.isfinite(depth).all()
        assert (depth >= 0).all()
        assert np.isfinite(sim.velocity_mm_s()).all()
        _assert_balanced(sim)
        taken = sim.removed_ml - removed_before
        cap = sum(s.max_rate_ml_s for s in sinks) * dt if k % 3 else 0.0
        assert -1e-15 <= taken <= cap * (1 + 1e-9) + 1e-15
        assert taken <= present_before + sum(s.rate_ml_s for s in sources) * dt + 1e-12
    expected = sum(min(s.total_ml, s.rate_ml_s * max(0.0, sim.time_s - s.start_s))
                   for s in sources)  # rate * time, capped at each source's total
    assert sim.injected_ml == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert sim.lost_ml == 0.0


def test_long_run_with_moving_sink_balances_to_1e_6():
    rng = np.random.default_rng(3)
    terrain = _bowl(24, 32) + rng.random((24, 32))
    sim = FluidSim(terrain, sources=[Source((4, 28), 4.0, 12.0, radius_cells=2.0),
                                     Source((20, 3), 1.0, 2.0, start_s=2.0)])
    for k in range(600):  # 20 s at 30 fps = 4800 sub-steps
        sink = Sink((12 + int(6 * math.sin(k / 20)), 16 + int(10 * math.cos(k / 30))), 2.5, 1.5)
        sim.step(FPS_DT, [sink] if k > 90 else [])
        assert (sim.depth_mm >= 0).all()
    _assert_balanced(sim)
    assert abs(sim.volume_error_ml()) < 1e-9
    assert sim.injected_ml == 14.0
    assert sim.removed_ml > 1.0


# --- physics ------------------------------------------------------------------------------


def test_blood_runs_downhill_and_pools_in_the_lowest_basin():
    h, w = 40, 70
    rr, cc = np.mgrid[0:h, 0:w]
    dist2 = (rr - 20) ** 2 + (cc - 15) ** 2
    # A valley falling 15 % towards col 15, with a 10 mm deep bowl at (20, 15).
    terrain = 0.15 * np.abs(cc - 15) + 0.05 * np.abs(rr - 20) - 10.0 * np.exp(-dist2 / 100.0)
    sim = FluidSim(terrain, sources=[Source((20, 62), 10.0, 2.0, radius_cells=2.0)])
    _run(sim, 6.0)
    depth = sim.depth_mm
    assert depth[dist2 <= 12**2].sum() > 0.85 * depth.sum()
    assert np.unravel_index(depth.argmax(), depth.shape) == (20, 15)
    assert depth[:, 30:].max() < 0.3  # only a thin viscous film is left on the slope
    _assert_balanced(sim)


def test_flat_basin_settles_to_a_flat_surface():
    sim = FluidSim(np.zeros((30, 30)))
    column = np.zeros((30, 30))
    column[5:11, 18:24] = 20.0
    sim.add_depth(column)
    surface = sim.surface_mm
    assert surface.std() > 3.0
    _run(sim, 4.0)
    surface = sim.surface_mm
    assert surface.std() < 1e-3
    assert surface.mean() == pytest.approx(20.0 * 36 / 900, rel=1e-9)
    assert np.abs(sim.velocity_mm_s()).max() < 1.0


def test_lake_in_a_bowl_settles_level():
    terrain = _bowl(30, 40, 0.02)
    sim = FluidSim(terrain, sources=[Source((15, 20), 20.0, 6.0, radius_cells=2.0)])
    _run(sim, 5.0)
    wet = sim.depth_mm > 0.05
    assert wet.sum() > 50
    assert sim.surface_mm[wet].std() < 0.01


def test_huge_dt_is_substepped_and_stays_bounded():
    terrain = _bowl(24, 24, 0.02)
    column = np.zeros((24, 24))
    column[3:7, 3:7] = 40.0
    sim = FluidSim(terrain)
    sim.add_depth(column)
    total_mm3 = sim.present_ml / ML_PER_MM3
    for _ in range(4):
        sim.step(1.0)
        depth = sim.depth_mm
        assert np.isfinite(depth).all() and depth.min() >= 0
        assert depth.max() <= total_mm3  # could not be deeper than all the blood in one cell
        assert np.abs(sim.velocity_mm_s()).max() < 10 * sim.params.wave_speed_mm_s
    assert sim.time_s == pytest.approx(4.0)
    wet = sim.depth_mm > 0.05
    assert sim.surface_mm[wet].std() < 0.01  # settled: no checkerboard left behind
    _assert_balanced(sim)


def test_dam_break_does_not_blow_up():
    sim = FluidSim(np.zeros((40, 40)), FluidParams(damping_per_s=0.0))  # the hardest case
    column = np.zeros((40, 40))
    column[17:23, 17:23] = 200.0
    sim.add_depth(column)
    peak = []
    for _ in range(60):
        sim.step(FPS_DT)
        depth = sim.depth_mm
        assert np.isfinite(depth).all() and depth.min() >= 0
        peak.append(depth.max())
    assert max(peak) <= 200.0 + 1e-9
    assert np.abs(sim.velocity_mm_s()).max() < 10 * sim.params.wave_speed_mm_s
    _assert_balanced(sim)


@pytest.mark.parametrize(("axis", "sign"), [(1, 1), (0, 1), (1, -1)])
def test_velocity_points_downhill(axis, sign):
    rr, cc = np.mgrid[0:60, 0:60].astype(float)
    terrain = -0.2 * sign * (cc if axis == 1 else rr)  # falls towards +axis (sign 1) or -axis
    sim = FluidSim(terrain, sources=[Source((30, 30), 5.0, 50.0, radius_cells=2.0)])
    _run(sim, 0.3)
    v = sim.velocity_mm_s()
    assert v.shape == (60, 60, 2)
    wet = sim.depth_mm > 0.01
    along, across = sign * v[..., axis][wet], v[..., 1 - axis][wet]
    assert (along > 0).mean() > 0.9
    assert along.mean() > 20.0
    assert abs(across.mean()) < 0.01 * along.mean()  # spreads sideways symmetrically
    assert (v[sim.depth_mm <= 1e-3] == 0).all()  # no velocity reported on dry tissue


def test_stream_speed_grows_with_slope_and_stays_below_the_grid_speed():
    """Thin films are slowed by their own cross-section and friction, not by the time step."""
    cc = np.arange(200.0)[None, :].repeat(20, axis=0)
    fronts = []
    for slope in (0.02, 0.15):
        sim = FluidSim(-slope * cc, sources=[Source((10, 10), 1.0, 100.0, radius_cells=2.0)])
        _run(sim, 0.5)
        fronts.append(np.nonzero((sim.depth_mm > 0.01).any(axis=0))[0].max() - 10)
    grid_speed_mm_s = 1.0 / sim.params.substep_s  # one cell per sub-step: 233 mm/s
    assert fronts[1] > 1.5 * fronts[0]
    assert fronts[1] / 0.5 < 0.5 * grid_speed_mm_s


def test_one_big_step_matches_many_frame_steps():
    terrain = _bowl(24, 24, 0.02)
    column = np.zeros((24, 24))
    column[3:7, 3:7] = 40.0
    big, frames = FluidSim(terrain), FluidSim(terrain)
    big.add_depth(column)
    frames.add_depth(column)
    big.step(2.0)
    _run(frames, 2.0)
    assert np.abs(big.depth_mm - frames.depth_mm).max() < 0.01


# --- sources ------------------------------------------------------------------------------


def test_injected_equals_rate_times_time_while_below_total():
    sim = FluidSim(np.zeros((20, 20)), sources=[Source((10, 10), 3.0, 100.0)])
    for t_end in (0.5, 1.0, 2.0):
        _run(sim, t_end - sim.time_s)
        assert sim.injected_ml == pytest.approx(3.0 * t_end, rel=1e-12)
        assert sim.present_ml == pytest.approx(3.0 * t_end, rel=1e-9)


def test_source_stops_at_exactly_total_ml():
    sim = FluidSim(np.zeros((20, 20)), sources=[Source((5, 5), 7.0, 1.0, radius_cells=3.0)])
    _run(sim, 0.1)
    assert sim.injected_ml == pytest.approx(0.7, rel=1e-12)
    _run(sim, 0.9)  # 1/7 s in, the last sub-step injects only the remainder
    assert sim.injected_ml == 1.0
    _run(sim, 1.0)
    assert sim.injected_ml == 1.0
    assert sim.present_ml == pytest.approx(1.0, rel=1e-12)


def test_source_waits_for_start_and_spreads_over_its_disc():
    sim = FluidSim(np.zeros((20, 20)), FluidParams(damping_per_s=1e6),  # nothing flows
                   sources=[Source((0, 0), 2.0, 10.0, radius_cells=1.5, start_s=0.25)])
    sim.step(0.2)
    assert sim.injected_ml == 0.0
    sim.step(0.3)
    assert sim.injected_ml == pytest.approx(2.0 * 0.25, rel=1e-12)
    depth = sim.depth_mm
    assert depth[:2, :2].sum() > 0.99 * depth.sum()  # the disc, clipped at the corner
    assert depth[:2, :2].min() > 0.99 * depth[:2, :2].max()  # equal shares


def test_add_source_later():
    sim = FluidSim(np.zeros((10, 10)))
    sim.step(0.5)
    sim.add_source(Source((5, 5), 1.0, 0.2, start_s=sim.time_s))
    sim.step(1.0)
    assert sim.injected_ml == 0.2 and len(sim.sources) == 1


# --- sinks --------------------------------------------------------------------------------


def test_sink_is_capped_by_its_rate_and_by_what_is_there():
    sim = FluidSim(np.zeros((20, 20)))
    sim.add_depth(np.full((20, 20), 2.0))  # 0.8 mL
    slow = Sink((10, 10), 3.0, max_rate_ml_s=0.5)
    for _ in range(10):
        before = sim.removed_ml
        sim.step(FPS_DT, [slow])
        assert 0.0 < sim.removed_ml - before <= 0.5 * FPS_DT * (1 + 1e-12)
        assert sim.removed_ml - before == pytest.approx(0.5 * FPS_DT, rel=1e-9)
    present = sim.present_ml
    greedy = Sink((10, 10), 50.0, max_rate_ml_s=1e6)  # covers the grid, can take everything
    sim.step(FPS_DT, [greedy])
    assert sim.removed_ml == pytest.approx(present + 10 * 0.5 * FPS_DT, rel=1e-12)
    assert sim.present_ml == 0.0
    _assert_balanced(sim)


def test_sink_takes_proportionally_from_its_disc():
    sim = FluidSim(np.zeros((9, 9)), FluidParams(damping_per_s=1e9))  # no flow in one step
    depth = np.zeros((9, 9))
    depth[4, 4], depth[4, 5] = 3.0, 1.0
    sim.add_depth(depth)
    sim.step(1e-3, [Sink((4, 4), 1.0, max_rate_ml_s=1.0)])  # takes 1e-3 mL = 1 mm^3 of 4
    after = sim.depth_mm
    assert after[4, 4] == pytest.approx(2.25, rel=1e-6)
    assert after[4, 5] == pytest.approx(0.75, rel=1e-6)


def test_sink_on_dry_tissue_removes_nothing():
    terrain = _bowl(30, 30, 0.05)
    sim = FluidSim(terrain, sources=[Source((15, 15), 5.0, 1.0)])
    sink = Sink((2, 2), 2.0, 100.0)  # up on the rim, far above the pool
    _run(sim, 2.0, (sink,))
    assert sim.removed_ml == 0.0
    assert sim.present_ml == pytest.approx(1.0, rel=1e-12)


# --- API ----------------------------------------------------------------------------------


def test_properties_are_copies_and_shapes():
    sim = FluidSim(np.zeros((6, 8), np.float32), sources=[Source((1, 1), 1.0, 1.0)])
    sim.step(0.1)
    d = sim.depth_mm
    assert d.shape == (6, 8) and d.dtype == np.float64
    d[:] = 99.0
    assert sim.depth_mm.max() < 99.0
    np.testing.assert_allclose(sim.surface_mm, sim.terrain_mm + sim.depth_mm)
    assert sim.params.substep_s <= sim.params.stability_bound_s


def test_substep_honours_the_stability_bound_for_any_spacing():
    fine = FluidParams(cell_mm=0.1, max_dt_s=1.0)
    assert fine.substep_s < fine.stability_bound_s == pytest.approx(math.sqrt(0.1 / (4 * 9810)))
    assert FluidParams().substep_s == FluidParams().max_dt_s


@pytest.mark.parametrize("terrain", [
    np.zeros(10), np.zeros((3, 4, 5)), np.zeros((0, 5)), np.zeros((4, 4), int),
    np.zeros((4, 4), bool), np.full((4, 4), np.nan), np.array([[0.0, np.inf]]), [[1, 2]],
])
def test_bad_terrain_raises(terrain):
    with pytest.raises(ValueError, match="terrain_mm"):
        FluidSim(terrain)


@pytest.mark.parametrize("make", [
    lambda: Source((1, 1), -1.0, 1.0),
    lambda: Source((1, 1), 1.0, -1.0),
    lambda: Source((1, 1), 1.0, 1.0, radius_cells=math.nan),
    lambda: Source((1.5, 1), 1.0, 1.0),
    lambda: Sink((1, 1), 1.0, -2.0),
    lambda: Sink((1, 1), -1.0, 2.0),
    lambda: Sink((1,), 1.0, 2.0),
    lambda: FluidParams(cell_mm=0.0),
    lambda: FluidParams(gravity_mm_s2=-1.0),
    lambda: FluidParams(max_dt_s=math.inf),
    lambda: FluidParams(damping_per_s=-1.0),
    lambda: FluidParams(pipe_length_mm=0.0),
    lambda: FluidSim(np.zeros((5, 5)), sources=[Source((5, 0), 1.0, 1.0)]),
    lambda: FluidSim(np.zeros((5, 5)), sources=[Source((0, -1), 1.0, 1.0)]),
    lambda: FluidSim(np.zeros((5, 5))).step(0.1, [Sink((2, 9), 1.0, 1.0)]),
    lambda: FluidSim(np.zeros((5, 5))).step(0.0),
    lambda: FluidSim(np.zeros((5, 5))).step(-0.1),
    lambda: FluidSim(np.zeros((5, 5))).step(math.nan),
    lambda: FluidSim(np.zeros((5, 5))).step(math.inf),
    lambda: FluidSim(np.zeros((5, 5))).step(1e6),
    lambda: FluidSim(np.zeros((5, 5))).add_depth(-np.ones((5, 5))),
])
def test_bad_input_raises_value_error(make):
    with pytest.raises(ValueError):
        make()
