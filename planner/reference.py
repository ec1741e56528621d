"""Independent formulations for cross-checks and baselines.

- `lp_optimum`: the collision-free min-fuel problem as an LP solved by scipy's HiGHS (the exact optimum).
- `cvxpy_scp`: a straightforward SCP written in cvxpy (one convexified problem per iteration, half-space
  collision constraints, L1 fuel, a quadratic trust region). Used by the benchmark as the baseline and by
  the tests to check the OSQP subproblem optimum against Clarabel.

cvxpy is a development dependency; import this module only where it is installed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from planner.dynamics import discrete
from planner.guesses import interpolation
from planner.metrics import evaluate, pair_distances
from planner.scenario import Scenario


def lp_optimum(scenario: Scenario) -> tuple[float, np.ndarray]:
    """Min-fuel plan ignoring collisions and obstacles, by HiGHS. Returns (fuel, controls (N, T, nu))."""
    a, b = discrete(scenario)
    n, t, nu = scenario.n_agents, scenario.horizon, scenario.nu
    # Per agent: x(T) = A^T x0 + sum_k A^(T-1-k) B u(k); variables u+ and u- >= 0.
    g = np.hstack([np.linalg.matrix_power(a, t - 1 - k) @ b for k in range(t)])  # (nx, T*nu)
    fuel, controls = 0.0, np.zeros((n, t, nu))
    for i in range(n):
        rhs = scenario.goals[i] - np.linalg.matrix_power(a, t) @ scenario.starts[i]
        a_eq = np.hstack([g, -g])
        cost = np.full(2 * t * nu, scenario.dt)
        res = linprog(cost, A_eq=a_eq, b_eq=rhs, bounds=(0, scenario.u_max), method="highs")
        if res.status != 0:
            raise ValueError(f"agent {i}: LP {res.message}")
        u = res.x[: t * nu] - res.x[t * nu :]
        controls[i] = u.reshape(t, nu)
        fuel += float(res.fun)
    return fuel, controls


@dataclass
class BaselineResult:
    states: np.ndarray
    controls: np.ndarray
    fuel: float
    iterations: int
    wall_s: float
    feasible: bool
    max_relative_violation: float


def cvxpy_subproblem(
    scenario: Scenario,
    ref_states: np.ndarray,
    pairs: np.ndarray,
    obstacles: np.ndarray,
    prox: float,
    solver: str = "CLARABEL",
    margin: float = 0.0,
):
    """One convexified subproblem about ref_states (N, T+1, nx): min fuel + prox/2 |p - p_ref|^2 over the
    positions in `pairs` (K, 3: i, j, t) and `obstacles` (K, 3: i, m, t), with hard half-space rows.
    Returns (objective fuel, states, controls, cvxpy status)."""
    import cvxpy as cp
    import scipy.sparse as sp

    a, b = discrete(scenario)
    n, t, nx, nu, d = scenario.n_agents, scenario.horizon, scenario.nx, scenario.nu, scenario.dim
    # Vectorized: all agents' states stacked as rows (i, k) of one matrix, rows picked by selection matrices,
    # so that cvxpy compiles a handful of expressions however many pairs there are.
    x = cp.Variable((n * (t + 1), nx))  # row i * (T+1) + k: agent i at step k
    u = cp.Variable((n * t, nu))  # row i * T + k
    rows = np.arange(n * (t + 1)).reshape(n, t + 1)

    def pick(idx: np.ndarray):
        return sp.csr_matrix((np.ones(len(idx)), (np.arange(len(idx)), idx)), shape=(len(idx), n * (t + 1)))

    cons = [
        pick(rows[:, 0]) @ x == scenario.starts,
        pick(rows[:, t]) @ x == scenario.goals,
        cp.abs(u) <= scenario.u_max,
        pick(rows[:, 1:].ravel()) @ x == pick(rows[:, :-1].ravel()) @ x @ a.T + u @ b.T,
    ]
    prox_terms = []
    for kind, arr in (("pair", pairs), ("obstacle", obstacles)):
        if len(arr) == 0:
            continue
        i, j, k = np.asarray(arr, dtype=int).T
        p_i = ref_states[i, k, :d]
        other = ref_states[j, k, :d] if kind == "pair" else scenario.obstacle_centers[j]
        nrm = (p_i - other) / np.maximum(np.linalg.norm(p_i - other, axis=1, keepdims=True), 1e-12)
        xi = pick(rows[i, k]) @ x[:, :d]
        if kind == "pair":
            xj = pick(rows[j, k]) @ x[:, :d]
            cons.append(cp.sum(cp.multiply(nrm, xi - xj), axis=1) >= scenario.agent_separation * (1 + margin))
            prox_terms += [cp.sum_squares(xi - p_i), cp.sum_squares(xj - ref_states[j, k, :d])]
        else:
            need = scenario.obstacle_separation[j] * (1 + margin) + np.einsum("kd,kd->k", nrm, other)
            cons.append(cp.sum(cp.multiply(nrm, xi), axis=1) >= need)
            prox_terms.append(cp.sum_squares(xi - p_i))
    fuel = scenario.dt * cp.sum(cp.abs(u))
    obj = fuel + (prox / 2) * sum(prox_terms) if prox_terms and prox > 0 else fuel
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=solver)
    states = x.value.reshape(n, t + 1, nx) if x.value is not None else None
    controls = u.value.reshape(n, t, nu) if u.value is not None else None
    return (float(fuel.value) if fuel.value is not None else np.nan), states, controls, prob.status


def close_pairs(scenario: Scenario, states: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """(i, j, t) agent pairs and (i, m, t) agent-obstacle pairs closer than factor * required, 0 < t < T."""
    d = scenario.dim
    pos = states[:, :, :d]
    pairs = []
    if scenario.n_agents > 1:
        dist = pair_distances(pos)
        for i, j, k in zip(*np.nonzero(dist < factor * scenario.agent_separation), strict=True):
            if i < j and 0 < k < scenario.horizon:
                pairs.append((i, j, k))
    obs = []
    if scenario.n_obstacles:
        diff = pos[:, None] - scenario.obstacle_centers[None, :, None, :]
        dist = np.linalg.norm(diff, axis=-1)
        for i, m, k in zip(*np.nonzero(dist < factor * scenario.obstacle_separation[None, :, None]), strict=True):
            if 0 < k < scenario.horizon:
                obs.append((i, m, k))
    return np.array(pairs, dtype=int).reshape(-1, 3), np.array(obs, dtype=int).reshape(-1, 3)


def cvxpy_scp(
    scenario: Scenario,
    solver: str = "OSQP",
    max_iterations: int = 30,
    prox: float = 1.0,
    tol: float = 1e-4,
    buffer: float = 1.0,
) -> BaselineResult:
    """A straightforward SCP in cvxpy from the straight line: convexify about the last iterate, solve, repeat
    until the fuel changes by less than `tol` relative. Hard half-spaces (no slacks): a plain textbook SCP.
    The prox weight is on positions in units of the scenario's length scale."""
    t0 = time.perf_counter()
    states, controls = interpolation(scenario)
    from planner.metrics import state_scale

    length = state_scale(scenario)[0]
    fuel_prev = np.inf
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        pairs, obs = close_pairs(scenario, states, 1 + buffer)
        fuel, new_states, new_controls, status = cvxpy_subproblem(
            scenario, states, pairs, obs, prox / length**2 * scenario.u_max * scenario.dt, solver=solver, margin=1e-4
        )
        if new_states is None:
            break
        states, controls = new_states, new_controls
        if abs(fuel - fuel_prev) <= tol * abs(fuel):
            break
        fuel_prev = fuel
    m = evaluate(scenario, states, controls)
    return BaselineResult(
        states, controls, m.fuel, iterations, time.perf_counter() - t0, m.feasible, m.relative_violations.max()
    )



