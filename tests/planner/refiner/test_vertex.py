"""The vertex search and its certificate: exact LP vertices against HiGHS, simplex-like pivots, early stops."""

import numpy as np
import pytest

from planner import Scenario, evaluate, refine, sample
from planner.dynamics import horizon_maps
from planner.guesses import interpolation, min_energy
from planner.metrics import state_scale
from planner.reference import cvxpy_subproblem, lp_optimum
from planner.refiner import RefinerSettings, VertexSettings, primer_optimal, rollout, vertex
from planner.refiner.vertex import best_subset, primer
from tests.planner.refiner.scenarios import rest_to_rest


def scaled_terminal_map(s):
    """g (nx, T*nu): controls to x(T), rows divided by the state scale (as the vertex search takes it)."""
    return horizon_maps(s).g / state_scale(s)[:, None]


def test_vertex_certificate_accepts_the_lp_optimum_and_rejects_a_costlier_plan(one_agent):
    # Move 1 m from rest to rest: the HiGHS optimum burns, coasts and brakes.
    s = one_agent([1, 0, 0, 0])
    g = scaled_terminal_map(s)
    u_opt = np.asarray(lp_optimum(s)[1], float).reshape(-1)
    assert primer_optimal(g, u_opt, s.u_max, 1e-9 * s.u_max)
    # Same x(T), more fuel: halfway to the minimum-norm plan, which spreads the burns over every step.
    u_bad = 0.5 * u_opt + 0.5 * np.linalg.pinv(g) @ (g @ u_opt)
    assert np.allclose(g @ u_bad, g @ u_opt)
    assert np.abs(u_bad).sum() > np.abs(u_opt).sum() * (1 + 1e-6)
    assert not primer_optimal(g, u_bad, s.u_max, 1e-9 * s.u_max)


def test_primer_of_a_plan_without_burns_certifies_nothing():
    g = np.eye(2, 6)
    optimal, p, lam = primer(g, np.zeros(6), 1.0, 1e-9)
    assert not optimal and p is None and lam is None


def test_vertex_of_the_minimum_energy_transfer_is_the_highs_optimum():
    s = rest_to_rest(((0, 0), (1, 1)))
    lp_fuel, _ = lp_optimum(s)
    v = vertex(s, *min_energy(s))
    assert v.certified and not v.held_tight
    assert evaluate(s, *v.plan).fuel == pytest.approx(lp_fuel, rel=1e-12)


@pytest.mark.parametrize("seed", [2, 3, 11])
def test_vertex_of_half_the_optimal_burns_is_the_cwh_optimum(seed):
    # The same support as the optimum, the wrong sizes: the vertex on that support is the optimum itself.
    s = sample("pro-1", seed)
    lp_fuel, u_opt = lp_optimum(s)
    v = vertex(s, *rollout(s, 0.5 * np.asarray(u_opt, float)))
    assert v.certified
    m = evaluate(s, *v.plan)
    assert m.fuel == pytest.approx(lp_fuel, rel=1e-9)
    assert m.relative_violations.boundary <= 1e-9


def test_vertex_search_finds_the_lp_optimum_when_the_iterate_misses_a_burn():
    # An iterate with the LP optimum's smallest burn nearly gone and seven large spurious burns: the largest
    # controls do not hold the optimal support. The primer vector leads the subset search back to it (pivots);
    # without pivots the exact LP finds it.
    s = sample("pro-1", 0)
    lp_fuel, u_opt = lp_optimum(s)
    u = np.asarray(u_opt, float).reshape(1, -1)
    burns = np.flatnonzero(np.abs(u[0]) > 1e-9)
    u[0, burns[np.argmin(np.abs(u[0, burns]))]] *= 1e-3
    coasts = np.flatnonzero((np.abs(u[0]) <= 1e-9) & (np.arange(u.size) % 3 != 2))  # in-plane axes
    u[0, np.random.default_rng(0).choice(coasts, 7, replace=False)] = 0.2 * s.u_max
    for pivots in (0, 8):
        v = vertex(s, *rollout(s, u), RefinerSettings(vertex=VertexSettings(pivots=pivots)))
        assert v.certified
        assert evaluate(s, *v.plan).fuel == pytest.approx(lp_fuel, rel=1e-9)


def test_vertex_search_stops_at_two_overlapping_agents():
    # Two agents swapping places head-on: each one's own optimum runs straight through the middle, where they
    # meet, so the vertex plan is infeasible and has no certificate. On parallel lanes far apart it has both.
    def swap(lane_gap):
        return Scenario.model_validate({
            "dynamics": {"model": "double_integrator", "dim": 2}, "dt": 1.0, "horizon": 10, "u_max": 0.1,
            "agent_radius": 0.05, "clearance": 0.05,
            "agents": [{"start": [0, 0.5, 0, 0], "goal": [0.5, 0.5, 0, 0]},
                       {"start": [0.5, 0.5 + lane_gap, 0, 0], "goal": [0, 0.5 + lane_gap, 0, 0]}]})

    for gap, expect in ((0.0, False), (0.5, True)):
        s = swap(gap)
        v = vertex(s, *interpolation(s))
        assert (v.plan is not None) == expect and v.certified == expect
        if expect:
            assert evaluate(s, *v.plan).feasible


def test_vertex_with_an_obstacle_held_tight_is_the_linearized_lp_optimum():
    s = sample("di2d-1", 0)
    cold = refine(s)
    assert cold.metrics.min_obstacle_distance < s.obstacle_separation[0] * 1.01  # the obstacle binds
    v = vertex(s, cold.states, cold.controls)
    assert v.certified and v.held_tight
    m = evaluate(s, *v.plan)
    assert m.feasible
    # A KKT point of the LP linearized at itself is that convex LP's optimum: check against cvxpy/Clarabel.
    rows = np.array([(0, 0, t) for t in range(1, s.horizon)])
    ref_fuel, *_ = cvxpy_subproblem(s, v.plan[0], np.zeros((0, 3)), rows, prox=0.0,
                                    margin=RefinerSettings().vertex.margin)
    assert m.fuel == pytest.approx(ref_fuel, rel=1e-6)


@pytest.mark.parametrize("goal", [[1.5, 1.2, 0, 0], [1.8, -1.0, 0, 0]])
def test_vertex_of_an_iterate_half_way_to_the_bound_is_the_lp_optimum(one_agent, goal):
    # The optimum of a long transfer saturates four to six controls. Halfway between it and the minimum-energy
    # plan (a burn at every step) those controls sit near half the bound, and no subset of the iterate's largest
    # controls holds an admissible vertex; the exact LP does, and the primer vector certifies it.
    s = one_agent(goal)
    lp_fuel, u_opt = lp_optimum(s)
    u = 0.5 * np.asarray(u_opt, float).reshape(1, -1) + 0.5 * min_energy(s)[1].reshape(1, -1)
    v = vertex(s, *rollout(s, u))
    assert v.certified and not v.held_tight
    m = evaluate(s, *v.plan)
    assert m.feasible and m.fuel == pytest.approx(lp_fuel, rel=1e-9)


def test_best_subset_is_the_least_fuel_exact_solution_on_its_support():
    # Two rows, four columns: every pair of independent columns solves g v = rest exactly; enumerate them.
    g = np.array([[1.0, 0.0, 1.0, 2.0], [0.0, 1.0, 1.0, -1.0]])
    rest = np.array([1.0, 1.0])
    cols, v = best_subset(g, np.arange(4), rest, u_max=10.0)
    np.testing.assert_allclose(g[:, cols] @ v, rest, atol=1e-12)
    best = None
    for c in ([0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]):
        sol = np.linalg.solve(g[:, c], rest)
        if best is None or np.abs(sol).sum() < best:
            best = np.abs(sol).sum()
    assert np.abs(v).sum() == pytest.approx(best, rel=1e-12)
    full = np.zeros(4)
    full[cols] = v
    np.testing.assert_allclose(full, [0, 0, 1, 0], atol=1e-12)  # column 2 alone is (1, 1): fuel 1, the least


def test_best_subset_respects_the_bound():
    g = np.array([[1.0, 2.0]])
    cols, v = best_subset(g, np.arange(2), np.array([3.0]), u_max=2.0)
    assert cols.tolist() == [1] and v == pytest.approx([1.5])
    assert best_subset(g, np.arange(2), np.array([5.0]), u_max=2.0) is None  # 5 needs 2.5 on column 1
