"""The sequential plan: agents planned one at a time, conflicts repaired in blocks; exact, feasible, and used by
`refine` only for large cold double-integrator swarms that are watched or too large for the SCP loop."""

import time
from dataclasses import replace

import numpy as np
import pytest

from planner import RefinerSettings, evaluate, refine, sample, sample_swarm
from planner.guesses import interpolation
from planner.refiner import FinalSettings, StartSettings
from planner.refiner.polish import NearPairs, linearized_lp
from planner.refiner.problem import Problem
from planner.refiner.sequential import blocks, improve_in_blocks, sequential_plan
from planner.refiner.start import sequential_mode

from .scenarios import rest_to_rest

NO_PAIRS = NearPairs(np.zeros((0, 3), dtype=int), np.zeros((0, 3), dtype=int))


def collision_free_fuel(scenario) -> float:
    """The least fuel of every agent alone (the LP without half-spaces, checked against cvxpy in test_polish): a
    lower bound on any feasible plan's fuel."""
    controls, status = linearized_lp(scenario, interpolation(scenario)[0], NO_PAIRS)
    assert status == "Optimal"
    return float(np.abs(controls).sum() * scenario.dt)


def plan(scenario):
    return sequential_plan(scenario, interpolation(scenario)[1])


def test_agents_far_apart_each_fly_their_own_least_fuel_plan():
    s = rest_to_rest(*[((10.0 * k, 0.0), (10.0 * k + 0.6, 0.3)) for k in range(4)])
    p = plan(s)
    assert p.metrics.feasible and p.priority_conflicts == 0 and p.sweeps == 0
    assert p.metrics.fuel == pytest.approx(collision_free_fuel(s), rel=1e-9)


def test_a_dense_swarm_gets_an_exactly_feasible_plan_above_the_collision_free_bound():
    s = sample_swarm("swarm-2d", 60, 0)
    p = plan(s)
    m = evaluate(s, p.states, p.controls)
    assert m.feasible and m.min_agent_distance >= s.agent_separation
    assert m.relative_violations.boundary <= 1e-9 and m.relative_violations.dynamics <= 1e-12
    assert p.priority_conflicts > 0  # the case exercises the repair, not only the priority pass
    assert m.fuel >= collision_free_fuel(s) * (1 - 1e-9)


def test_agents_crossing_an_obstacle_pass_around_it():
    # Four agents fly straight through a disk at the centre and past each other.
    s = rest_to_rest(((0.0, 0.42), (1.0, 0.58)), ((1.0, 0.42), (0.0, 0.58)), ((0.0, 0.62), (1.0, 0.38)),
                     ((1.0, 0.62), (0.0, 0.38)), obstacles=[{"center": [0.5, 0.5], "radius": 0.1}], horizon=15)
    p = plan(s)
    assert p.metrics.feasible
    assert p.metrics.min_obstacle_distance >= s.obstacle_separation[0]
    assert p.metrics.min_agent_distance >= s.agent_separation


def test_a_stop_request_abandons_the_plan():
    assert sequential_plan(sample("di2d-10", 0), interpolation(sample("di2d-10", 0))[1], lambda: True) is None


def with_start(**start) -> RefinerSettings:
    return RefinerSettings(start=replace(StartSettings(), **start))


def test_only_cold_double_integrator_swarms_of_the_configured_size_take_it():
    low = with_start(sequential_first=5, sequential_only=20)
    di, pro = Problem.of(sample("di2d-10", 0), low), Problem.of(sample("pro-10", 0), low)
    assert sequential_mode(di, warm=False, watched=True) == "first"
    assert sequential_mode(di, warm=False, watched=False) is None  # unwatched runs want the loop's fuel
    assert sequential_mode(di, warm=True, watched=True) is None
    assert sequential_mode(pro, warm=False, watched=True) is None  # CWH: far more fuel than the loop's
    assert sequential_mode(Problem.of(sample("di2d-10", 0), with_start(sequential_only=10)), False, False) == "only"
    assert sequential_mode(Problem.of(sample("di2d-10", 0)), warm=False, watched=True) is None  # 10 < 100


def test_a_watched_run_finds_its_first_feasible_plan_in_the_sequential_plan_and_then_improves_it():
    s = sample("di2d-10", 0)
    first = []
    r = refine(s, settings=with_start(sequential_first=5), on_feasible=lambda st, u, m: first.append(m.fuel))
    assert r.history[0].osqp_status.startswith("sequential plan")
    assert first == [pytest.approx(r.history[0].fuel)]
    assert r.metrics.feasible and r.metrics.fuel <= first[0]
    # The SCP loop ran after it (time was ample) and found the plan an unwatched run finds.
    assert r.metrics.fuel == pytest.approx(refine(s).metrics.fuel, rel=1e-6)


def test_the_largest_swarms_are_the_sequential_plan_improved_by_exact_lp_rounds():
    s = sample_swarm("swarm-2d", 60, 1)
    r = refine(s, settings=with_start(sequential_only=60))
    assert r.message == "sequential plan and exact LP rounds" and r.osqp_iterations == 0
    assert r.metrics.feasible and r.status.value == "converged"
    assert r.metrics.fuel < r.history[0].fuel  # the LP rounds lowered the sequential plan's fuel


def test_a_short_time_limit_on_a_large_swarm_still_keeps_its_promise():
    s = sample_swarm("swarm-2d", 60, 2)
    limit = 0.3
    t0 = time.perf_counter()
    r = refine(s, settings=RefinerSettings(time_limit_s=limit))
    assert time.perf_counter() - t0 <= max(1.2 * limit, limit + 0.1) + 0.05  # the promise, and the call's own cost
    assert r.states.shape == (60, s.horizon + 1, 4)


def test_block_sweeps_keep_the_plan_feasible_and_never_raise_its_fuel():
    s = sample_swarm("swarm-2d", 120, 0)
    start = plan(s)
    swept = improve_in_blocks(s, start.controls, size=30)
    assert swept.metrics.feasible and swept.sweeps >= 1
    assert swept.metrics.fuel < start.metrics.fuel


def test_blocks_partition_the_agents_into_neighbourhoods_of_bounded_size():
    rng = np.random.default_rng(0)
    centres = rng.uniform(0, 10, size=(200, 2))
    parts = blocks(centres, 48, angle=0.7)
    assert sorted(np.concatenate(parts).tolist()) == list(range(200))
    assert max(len(p) for p in parts) <= 48
    # Bisection at medians: each block is a compact region, much smaller than the whole square.
    assert max(np.ptp(centres[p], axis=0).max() for p in parts) < 8


def test_beyond_the_lp_rounds_size_a_swarm_ends_after_the_block_sweeps_not_converged():
    s = sample_swarm("swarm-2d", 120, 3)
    settings = RefinerSettings(start=replace(StartSettings(), sequential_only=100),
                               final=replace(FinalSettings(), lp_max_agents=100))
    r = refine(s, settings=settings)
    assert r.status.value == "max_iterations" and "lp_max_agents" in r.message and r.osqp_iterations == 0
    assert [h.osqp_status.split(":")[0] for h in r.history] == ["sequential plan", "block sweeps"]
    assert r.metrics.feasible and r.metrics.fuel <= r.history[0].fuel


def test_a_long_horizon_swarm_under_a_short_limit_keeps_its_promise():
    # 50 agents swapping across a circle over 60 steps: the sequential plan's block LPs take seconds here, and
    # the coarse stage after it gets only the time that is left.
    ang = 2 * np.pi * np.arange(50) / 50
    s = rest_to_rest(*[((2 * np.cos(a), 2 * np.sin(a)), (-2 * np.cos(a), -2 * np.sin(a))) for a in ang],
                     horizon=60, dt=0.5, u_max=0.1)
    limit = 1.0
    t0 = time.perf_counter()
    r = refine(s, settings=RefinerSettings(time_limit_s=limit))
    assert time.perf_counter() - t0 <= max(1.2 * limit, limit + 0.1) + 0.05
    assert r.status.value == "time_limit"
