"""The reference formulations against closed forms and independently written LPs (scipy HiGHS, cvxpy)."""

import itertools

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog

from planner import evaluate, load_scenario, sample
from planner.dynamics import discrete
from planner.guesses import interpolation
from planner.reference import close_pairs, cvxpy_scp, cvxpy_subproblem, lp_optimum
from tests.cases import at_rest, exact_rollout

# Clarabel's default gap and feasibility tolerances are loose for an exact reference on metre-scale CWH problems;
# tighter ones make its interior-point optimum agree with HiGHS's vertex.
CLARABEL_TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}


def _bang_coast_bang_fuel(scenario) -> float:
    """Least L1 fuel of a rest-to-rest double-integrator transfer with an unsaturated bound: one burn of
    |dp| / (dt^2 (T - 1)) per axis at the first step and its opposite at the last, dt times their sum."""
    d = scenario.dim
    travel = np.abs(scenario.goals[:, :d] - scenario.starts[:, :d]).sum()
    return 2 * travel / (scenario.dt * (scenario.horizon - 1))


def _highs_fuel_over_states_and_controls(scenario) -> float:
    """Min fuel over states, controls and slacks s >= |u| with the dynamics as equality rows, by HiGHS."""
    a, b = discrete(scenario)
    t, nx, nu, dt = scenario.horizon, scenario.nx, scenario.nu, scenario.dt
    n_x, n_u = (t + 1) * nx, t * nu
    total = 0.0
    for i in range(scenario.n_agents):
        rows, rhs = [], []
        for k in range(t):  # x(k+1) - A x(k) - B u(k) = 0
            row = sp.lil_matrix((nx, n_x + 2 * n_u))
            row[:, (k + 1) * nx:(k + 2) * nx] = np.eye(nx)
            row[:, k * nx:(k + 1) * nx] = -a
            row[:, n_x + k * nu:n_x + (k + 1) * nu] = -b
            rows.append(row)
            rhs.append(np.zeros(nx))
        for k, x in ((0, scenario.starts[i]), (t, scenario.goals[i])):
            row = sp.lil_matrix((nx, n_x + 2 * n_u))
            row[:, k * nx:(k + 1) * nx] = np.eye(nx)
            rows.append(row)
            rhs.append(x)
        eye = sp.eye(n_u)
        ineq = sp.hstack([sp.csr_matrix((2 * n_u, n_x)), sp.vstack([sp.hstack([eye, -eye]), sp.hstack([-eye, -eye])])])
        cost = np.concatenate([np.zeros(n_x + n_u), np.full(n_u, dt)])
        bounds = [(None, None)] * n_x + [(-scenario.u_max, scenario.u_max)] * n_u + [(0, None)] * n_u
        res = linprog(cost, A_ub=ineq, b_ub=np.zeros(2 * n_u), A_eq=sp.vstack(rows), b_eq=np.concatenate(rhs),
                      bounds=bounds, method="highs")
        assert res.status == 0, res.message
        total += res.fun
    return total


def _cvxpy_fuel(scenario) -> float:
    """The same problem in cvxpy, solved by Clarabel."""
    a, b = discrete(scenario)
    total = 0.0
    for i in range(scenario.n_agents):
        x = cp.Variable((scenario.horizon + 1, scenario.nx))
        u = cp.Variable((scenario.horizon, scenario.nu))
        cons = [x[0] == scenario.starts[i], x[-1] == scenario.goals[i], cp.abs(u) <= scenario.u_max,
                x[1:] == x[:-1] @ a.T + u @ b.T]
        prob = cp.Problem(cp.Minimize(scenario.dt * cp.sum(cp.abs(u))), cons)
        prob.solve(solver="CLARABEL", **CLARABEL_TIGHT)
        assert prob.status == "optimal"
        total += prob.value
    return total


def test_lp_optimum_of_a_rest_to_rest_transfer_is_bang_coast_bang(single_di):
    fuel, controls = lp_optimum(single_di)
    assert fuel == pytest.approx(_bang_coast_bang_fuel(single_di), rel=1e-9)  # 4/9
    assert fuel == pytest.approx(4 / 9, rel=1e-9)
    states = exact_rollout(single_di, controls)
    m = evaluate(single_di, states, controls)
    assert m.feasible and m.fuel == pytest.approx(fuel, rel=1e-9)


def test_lp_optimum_of_a_swarm_is_the_sum_of_its_agents(head_on_swap):
    fuel, controls = lp_optimum(head_on_swap)
    assert fuel == pytest.approx(_bang_coast_bang_fuel(head_on_swap), rel=1e-9)
    assert controls.shape == (2, head_on_swap.horizon, 2)
    assert np.abs(controls).max() <= head_on_swap.u_max * (1 + 1e-9)


@pytest.mark.parametrize("case", ["single_di", "single_cwh", "di3d", "pro-1", "di2d-10"])
def test_lp_optimum_equals_an_independent_highs_lp_over_states_and_controls(case, request):
    s = sample(case, 3) if "-" in case else request.getfixturevalue(case)
    fuel, _ = lp_optimum(s)
    assert fuel == pytest.approx(_highs_fuel_over_states_and_controls(s), rel=1e-7)


@pytest.mark.parametrize("case", ["single_di", "single_cwh", "pro-1"])
def test_lp_optimum_equals_a_cvxpy_formulation(case, request):
    s = sample(case, 5) if "-" in case else request.getfixturevalue(case)
    fuel, _ = lp_optimum(s)
    assert fuel == pytest.approx(_cvxpy_fuel(s), rel=1e-6)


def test_a_saturated_transfer_costs_more_than_the_unsaturated_closed_form(single_di):
    # with u_max below the bang-coast-bang burn (1/9 per axis) the optimum must spread its burns
    tight = single_di.model_copy(update={"u_max": 0.1})
    fuel, controls = lp_optimum(tight)
    assert fuel > _bang_coast_bang_fuel(single_di) * (1 + 1e-6)
    assert np.abs(controls).max() <= 0.1 * (1 + 1e-9)
    assert fuel == pytest.approx(_highs_fuel_over_states_and_controls(tight), rel=1e-7)


def test_an_unreachable_goal_is_an_error_naming_the_agent():
    far = load_scenario({"horizon": 4, "u_max": 0.01, "agents": at_rest(((0, 0), (10, 0)))})
    with pytest.raises(ValueError, match="^agent 0: LP"):
        lp_optimum(far)


def test_close_pairs_are_every_interior_step_within_the_factor(head_on_swap, di3d):
    for s, factor in ((head_on_swap, 1.5), (sample("di2d-10", 2), 2.0), (di3d, 3.0)):
        states, _ = interpolation(s)
        pairs, obstacles = close_pairs(s, states, factor)
        pos = states[:, :, :s.dim]
        want_pairs = {(i, j, k) for i, j in itertools.combinations(range(s.n_agents), 2) for k in range(1, s.horizon)
                      if np.linalg.norm(pos[i, k] - pos[j, k]) < factor * s.agent_separation}
        want_obs = {(i, m, k) for i in range(s.n_agents) for m in range(s.n_obstacles) for k in range(1, s.horizon)
                    if np.linalg.norm(pos[i, k] - s.obstacle_centers[m]) < factor * s.obstacle_separation[m]}
        assert set(map(tuple, pairs.tolist())) == want_pairs
        assert set(map(tuple, obstacles.tolist())) == want_obs
    assert len(close_pairs(head_on_swap, interpolation(head_on_swap)[0], 1.5)[0]) > 0  # they meet head-on


def test_a_subproblem_without_rows_is_the_lp_optimum(single_cwh):
    fuel, states, controls, status = cvxpy_subproblem(single_cwh, interpolation(single_cwh)[0],
                                                      np.zeros((0, 3), int), np.zeros((0, 3), int), prox=0.0)
    assert status == "optimal"
    assert fuel == pytest.approx(lp_optimum(single_cwh)[0], rel=1e-5)  # Clarabel at its default tolerances
    assert evaluate(single_cwh, states, controls).relative_violations.dynamics < 1e-6


def test_subproblem_half_spaces_keep_every_listed_pair_apart():
    # nu . (p_i - p_j) >= d with |nu| = 1 implies |p_i - p_j| >= d: the convexification is an inner approximation
    s = sample("di2d-10", 3)
    ref, _ = interpolation(s)
    pairs, obstacles = close_pairs(s, ref, 1.5)
    assert len(pairs) > 0
    _, states, controls, status = cvxpy_subproblem(s, ref, pairs, obstacles, prox=1.0)
    assert status == "optimal"
    i, j, k = pairs.T
    gaps = np.linalg.norm(states[i, k, :2] - states[j, k, :2], axis=1)
    assert gaps.min() >= s.agent_separation * (1 - 1e-7)
    assert evaluate(s, states, controls).relative_violations.dynamics < 1e-6


def test_the_cvxpy_scp_baseline_is_feasible_and_no_cheaper_than_the_collision_free_optimum():
    s = sample("di2d-1", 0)
    result = cvxpy_scp(s, solver="CLARABEL")
    assert result.feasible and result.max_relative_violation <= 1e-6
    assert result.fuel >= lp_optimum(s)[0] * (1 - 1e-6)  # dropping the obstacle can only lower the optimum
    assert result.fuel == pytest.approx(evaluate(s, result.states, result.controls).fuel)
    assert 1 <= result.iterations <= 30
