"""Without collision rows the refiner's limit is the fuel LP's optimum: checked against HiGHS."""

import numpy as np
import pytest

from planner import SolverStatus, refine, sample
from planner.reference import cvxpy_subproblem, lp_optimum
from planner.refiner import rollout


@pytest.mark.parametrize("goal", [[1, 1, 0, 0], [0.7, 1.2, 0.05, 0], [-0.4, 0.3, 0, 0.02]])
def test_convex_double_integrator_reaches_lp_optimum(one_agent, goal):
    s = one_agent(goal)
    lp_fuel, _ = lp_optimum(s)
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-4)


@pytest.mark.parametrize("seed", [3, 4, 15, 36])
def test_convex_cwh_transfer_reaches_lp_optimum(seed):
    s = sample("pro-1", seed)
    lp_fuel, _ = lp_optimum(s)
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-4)
    assert r.metrics.fuel >= lp_fuel * (1 - 1e-9)  # never below the true optimum


def test_a_start_at_the_lp_optimum_is_certified_and_returned_without_a_qp():
    s = sample("pro-1", 3)
    lp_fuel, u_opt = lp_optimum(s)
    states, controls = rollout(s, np.asarray(u_opt, float))
    r = refine(s, states, controls)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    assert r.message == "the initial iterate's vertex is the certified optimum"
    assert r.iterations == 0 and r.osqp_iterations == 0 and r.setups == 0
    assert r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-9)
    # Half the optimal burns is the same vertex: re-solved exactly, it is certified too.
    assert refine(s, states, 0.5 * controls).osqp_iterations == 0
    # The cold start (the minimum-energy transfer) burns at every step: it goes through the QPs, to the same optimum.
    r = refine(s)
    assert r.osqp_iterations > 0 and r.metrics.fuel == pytest.approx(lp_fuel, rel=1e-9)


def test_obstacle_on_the_direct_path_is_avoided_at_a_fuel_above_the_lp_optimum(one_agent):
    s = one_agent([1, 1, 0, 0], obstacles=[{"center": [0.5, 0.5], "radius": 0.1}])
    r = refine(s)
    assert r.metrics.feasible
    assert r.metrics.min_obstacle_distance >= s.obstacle_separation[0] * (1 - 1e-6)
    assert r.metrics.fuel > lp_optimum(s)[0] * 1.001  # going around costs more than the obstacle-free optimum


def test_unreachable_goal_is_reported_infeasible_with_the_best_plan(one_agent):
    s = one_agent([30, 0, 0, 0])  # 30 units in 10 steps with |u| <= 0.1 is out of reach
    r = refine(s)
    assert r.status == SolverStatus.INFEASIBLE
    assert r.message.startswith("no feasible plan found")
    assert r.metrics.violations.boundary > 1.0
    assert r.states.shape == (1, 11, 4) and np.all(np.abs(r.controls) <= s.u_max + 1e-12)
    # The nearest plan to the goal at rest is bang-bang: full thrust toward it, then full braking.
    np.testing.assert_allclose(r.controls[0, :, 0], [s.u_max] * 5 + [-s.u_max] * 5, rtol=1e-9)


@pytest.mark.parametrize("seed", [10000, 10003, 10005])
def test_converged_plan_around_an_obstacle_leaves_no_fuel_to_the_relinearized_lp(seed):
    # A local optimum of the collision-avoiding problem is the optimum of the LP linearized at itself (the keep-out
    # zone's tangent half-spaces at every step, no margin): cvxpy/Clarabel finds no cheaper plan there.
    s = sample("di2d-1", seed)
    r = refine(s)
    assert r.status == SolverStatus.CONVERGED and r.metrics.feasible
    rows = np.array([(0, 0, t) for t in range(1, s.horizon)])
    lp_fuel, *_ = cvxpy_subproblem(s, r.states, np.zeros((0, 3)), rows, prox=0.0)
    assert r.metrics.fuel <= lp_fuel * (1 + 1e-5)
