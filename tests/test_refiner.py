"""The SCP refiner against independent truth: HiGHS LP optima, a cvxpy/Clarabel subproblem, invariants."""

import numpy as np
import pytest

from planner.families import sample
from planner.metrics import evaluate
from planner.reference import cvxpy_subproblem, lp_optimum
from planner.refiner import Refiner, RefinerSettings, SolverStatus, refine
from planner.scenario import load_scenario


def single_agent(goal, dim=2, **kw):
    nx = 2 * dim
    return load_scenario(
        {
            "dynamics": {"model": "double_integrator", "dim": dim},
            "dt": 1.0,
            "horizon": 10,
            "u_max": 0.1,
            "agent_radius": 0.1,
            "clearance": 0.1,
            "agents": [{"start": [0.0] * nx, "goal": goal}],
            **kw,
        }
    )


@pytest.mark.parametrize("goal", [[1, 1, 0, 0], [0.7, 1.2, 0.05, 0], [-0.4, 0.3, 0, 0.02]])
def test_convex_double_integrator_reaches_lp_optimum(goal):
    s = single_agent(goal)
    lp_fuel, _ = lp_optimum(s)
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-4)


def test_convex_cwh_transfer_reaches_lp_optimum():
    s = sample("pro-1", 3)
    lp_fuel, _ = lp_optimum(s)
    r = refine(s)
    assert r.metrics.feasible
    # Measured shortfall: OSQP polishing often fails on this degenerate LP; the gap is up to ~0.3% (README)
    assert r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-2)
    assert r.metrics.fuel >= lp_fuel * (1 - 1e-6)  # never below the true optimum


def test_osqp_subproblem_matches_cvxpy_clarabel():
    s = sample("di2d-10", 2)
    cold = refine(s)
    ref = Refiner(s, RefinerSettings(prox_final=0.0, prox_final_control=0.0))
    fuel, states, controls = ref.solve_subproblem(cold.states, cold.controls)
    assert len(ref.pairs) > 0  # the linearization has collision rows
    ref_fuel, *_ = cvxpy_subproblem(
        s, cold.states, ref.pairs, ref.obstacle_pairs, prox=0.0, margin=ref.settings.collision_margin
    )
    assert fuel == pytest.approx(ref_fuel, rel=1e-4)


@pytest.mark.parametrize("family,seed", [("di2d-1", 0), ("di2d-1", 4), ("di2d-10", 0), ("pro-1", 1)])
def test_refined_plans_are_exactly_feasible(family, seed):
    s = sample(family, seed)
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED
    rel = r.metrics.relative_violations
    assert rel.max() <= 1e-6, rel
    # boundary states are pinned and the reported metrics are the plan's own
    np.testing.assert_allclose(r.states[:, 0], s.starts, atol=1e-9)
    assert evaluate(s, r.states, r.controls).fuel == pytest.approx(r.metrics.fuel)
    assert r.iterations == len(r.history) and r.osqp_iterations > 0


def test_obstacle_is_avoided_on_the_direct_path():
    s = single_agent([1, 1, 0, 0], obstacles=[{"center": [0.5, 0.5], "radius": 0.1}])
    r = refine(s)
    assert r.metrics.feasible
    assert r.metrics.min_obstacle_distance >= s.obstacle_separation[0] * (1 - 1e-6)
    # going around costs more than the obstacle-free optimum
    assert r.metrics.fuel > lp_optimum(s)[0] * 1.001


def test_unreachable_goal_is_reported_infeasible_with_best_plan():
    s = single_agent([30, 0, 0, 0])  # 30 units in 10 steps with |u| <= 0.1 is out of reach
    r = refine(s)
    assert r.status == SolverStatus.INFEASIBLE
    assert r.metrics.violations.boundary > 1.0
    assert r.states.shape == (1, 11, 4) and np.all(np.abs(r.controls) <= s.u_max + 1e-12)


def test_scale_invariance_same_plan_in_other_units():
    s = sample("di2d-1", 2)
    k = 1000.0  # kilometres -> metres
    d = s.model_dump()
    d["u_max"] *= k
    d["agent_radius"] *= k
    d["clearance"] *= k
    for a in d["agents"]:
        a["start"] = [v * k for v in a["start"]]
        a["goal"] = [v * k for v in a["goal"]]
    for o in d["obstacles"]:
        o["center"] = [v * k for v in o["center"]]
        o["radius"] *= k
    big = load_scenario(d)
    r1, r2 = refine(s), refine(big)
    assert r1.metrics.feasible and r2.metrics.feasible
    assert r2.metrics.fuel / k == pytest.approx(r1.metrics.fuel, rel=1e-3)


def test_warm_start_from_refined_plan_converges_to_same_fuel():
    s = sample("di2d-10", 3)
    cold = refine(s)
    warm = refine(s, cold.states, cold.controls)
    assert warm.warm_started and warm.metrics.feasible
    assert warm.metrics.fuel <= cold.metrics.fuel * 1.005
    assert warm.status == SolverStatus.CONVERGED


def test_time_limit_stops_and_still_returns_a_plan():
    s = sample("di2d-10", 1)
    r = refine(s, settings=RefinerSettings(time_limit_s=0.0))
    assert r.status in (SolverStatus.TIME_LIMIT, SolverStatus.INFEASIBLE)
    assert r.states.shape == (10, 11, 4)
