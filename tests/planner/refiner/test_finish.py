"""Finishing, repair and rollout (pure functions) against closed-form dynamics and hand-made overlaps."""

import numpy as np
import pytest

from planner import RefinerSettings, evaluate, load_scenario, refine, sample
from planner.dynamics import discrete, horizon_maps
from planner.guesses import min_energy
from planner.reference import lp_optimum
from planner.refiner import FinalSettings, OsqpSettings, finish, repair, rollout
from tests.cases import cw_transition
from tests.planner.refiner.scenarios import rest_to_rest

CW_N = 0.001131  # mean motion of a low circular orbit (rad/s)


def double_integrator_closed_form(p0, v0, u, dt):
    """Position and velocity of p'' = u with u held over each step: p(t) = p0 + v0 t dt + sum_k u_k dt^2 (t-k-1/2)."""
    t_steps = u.shape[0]
    p, v = [np.asarray(p0, float)], [np.asarray(v0, float)]
    for t in range(1, t_steps + 1):
        k = np.arange(t)
        p.append(p0 + v0 * t * dt + (u[:t] * (dt**2 * (t - k - 0.5))[:, None]).sum(axis=0))
        v.append(v0 + dt * u[:t].sum(axis=0))
    return np.array(p), np.array(v)


def test_rollout_equals_the_closed_form_double_integrator():
    s = load_scenario({"dt": 0.5, "horizon": 12, "u_max": 1.0, "agent_radius": 0.05, "clearance": 0.05,
                       "agents": [{"start": [0.1, -0.2, 0.3, 0.05], "goal": [1, 1, 0, 0]},
                                  {"start": [0.9, 0.4, -0.1, 0.2], "goal": [0, 1, 0, 0]}]})
    u = np.random.default_rng(0).uniform(-1, 1, (2, 12, 2))
    states, controls = rollout(s, u)
    assert states.shape == (2, 13, 4) and np.array_equal(controls, u)
    for i in range(2):
        p, v = double_integrator_closed_form(s.starts[i, :2], s.starts[i, 2:], u[i], s.dt)
        np.testing.assert_allclose(states[i, :, :2], p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(states[i, :, 2:], v, rtol=0, atol=1e-12)


def test_rollout_accepts_stacked_controls():
    s = sample("di2d-10", 0)
    u = np.random.default_rng(1).uniform(-s.u_max, s.u_max, (s.n_agents, s.horizon, s.nu))
    a, b = rollout(s, u), rollout(s, u.reshape(s.n_agents, -1))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_unforced_cwh_rollout_follows_the_hill_equations():
    s = load_scenario({"dynamics": {"model": "cwh", "mean_motion": CW_N}, "dt": 60.0, "horizon": 20, "u_max": 0.01,
                       "agent_radius": 1.0, "clearance": 1.0,
                       "agents": [{"start": [40, 0, 5, 0.01, -0.02, 0.0], "goal": [0, 30, 0, 0, 0, 0]}]})
    states, _ = rollout(s, np.zeros((1, 20, 3)))
    for t in (1, 7, 20):
        np.testing.assert_allclose(states[0, t], cw_transition(CW_N, t * s.dt) @ s.starts[0], rtol=1e-9, atol=1e-9)


def test_finish_lands_the_terminal_state_exactly_and_obeys_the_bound():
    s = sample("di2d-10", 4)
    rng = np.random.default_rng(2)
    _, u0 = min_energy(s)
    u = u0 + rng.normal(0, 0.2 * s.u_max, u0.shape)  # misses every goal
    u[0, 3, 0] = 3 * s.u_max  # and exceeds the bound
    states, controls = finish(s, u)
    assert np.abs(controls).max() <= s.u_max
    np.testing.assert_allclose(states[:, -1], s.goals, rtol=0, atol=1e-12 * np.abs(s.goals).max())
    np.testing.assert_array_equal(states[:, 0], s.starts)
    np.testing.assert_array_equal(states, rollout(s, controls)[0])  # the states are the controls' own
    m = evaluate(s, states, controls)
    assert m.relative_violations.dynamics <= 1e-12 and m.relative_violations.boundary <= 1e-12
    assert controls[0, 3, 0] == s.u_max  # the clipped burn stays saturated


def test_finish_changes_the_free_controls_by_the_minimum_norm_correction():
    # One agent, no control near the bound: the correction is the least-squares one, g^+ (goal - x(T)).
    s = rest_to_rest(((0, 0), (1, 0.5)), u_max=10.0)
    _, u0 = min_energy(s)
    u = u0 + 0.01
    _, controls = finish(s, u)
    maps = horizon_maps(s)
    delta = (controls - u).reshape(-1)
    # The change lies in the row space of g (minimum norm) and removes the terminal error.
    residual = delta - maps.g_pinv @ (maps.g @ delta)
    assert np.abs(residual).max() <= 1e-12
    np.testing.assert_allclose(maps.g @ controls.reshape(-1), s.goals[0] - maps.a_t @ s.starts[0], atol=1e-12)


def test_finish_keeps_an_exact_plan():
    s = sample("pro-1", 3)
    _, u_opt = lp_optimum(s)
    states, controls = finish(s, np.asarray(u_opt, float))
    np.testing.assert_allclose(controls, u_opt, rtol=0, atol=1e-9 * s.u_max)
    a, b = discrete(s)
    np.testing.assert_allclose(states[0, 1:], states[0, :-1] @ a.T + controls[0] @ b.T, rtol=1e-12, atol=1e-9)


def obstacle_grazer():
    """One agent from rest at (0, 0) to rest at (1, 0) by the minimum-energy transfer, and an obstacle at
    (0.5, 0.12) whose required distance 0.15 the straight path misses only at its middle step."""
    s = rest_to_rest(((0, 0), (1, 0)), obstacles=[{"center": [0.5, 0.12], "radius": 0.05}])
    return s, *min_energy(s)


def test_repair_moves_an_overlapping_step_to_the_required_distance_along_its_normal():
    s, states, controls = obstacle_grazer()
    centre, need = s.obstacle_centers[0], s.obstacle_separation[0]
    dist = np.linalg.norm(states[0, :, :2] - centre, axis=1)
    overlapping = np.flatnonzero(dist < need)
    assert overlapping.tolist() == [5]
    normal = (states[0, 5, :2] - centre) / dist[5]
    fixed_states, fixed_controls = repair(s, states, controls)
    # To first order along the normal, exactly: the dynamics are linear, so the normal offset is exact.
    assert normal @ (fixed_states[0, 5, :2] - centre) == pytest.approx(need * (1 + 1e-5), rel=1e-12)
    np.testing.assert_allclose(fixed_states[0, -1], s.goals[0], atol=1e-12)  # x(T) stays
    np.testing.assert_array_equal(fixed_states[0, 0], s.starts[0])
    assert evaluate(s, fixed_states, fixed_controls).feasible
    assert np.abs(fixed_controls).max() <= s.u_max


def test_repair_of_a_clear_plan_is_none():
    s, states, controls = obstacle_grazer()
    far = s.model_copy(update={"obstacles": []})
    assert repair(far, states, controls) is None


def test_repair_that_would_exceed_the_control_bound_is_none():
    s, states, controls = obstacle_grazer()
    # Half a unit of detour in the middle of the transfer needs far more than the burns it has room for.
    big = rest_to_rest(((0, 0), (1, 0)), u_max=float(np.abs(controls).max()) * 1.01,
                       obstacles=[{"center": [0.5, 0.01], "radius": 0.4}])
    assert repair(big, states, controls) is None


def test_repair_keeps_saturated_burns_and_the_terminal_states_of_a_two_agent_overlap():
    s = sample("di2d-10", 3)
    # A plan of the ADMM final phase: its pairs keep the collision margin, so only the pushed pair overlaps
    # (the LP rounds' plans hold many pairs exactly at their distance). ADMM's rho of 0.1 gives the plan this
    # case was built on (at 0.2 another pair sits near its distance and the first-order repair moves it too).
    plan = refine(s, settings=RefinerSettings(final=FinalSettings(lp_above=s.n_agents), osqp=OsqpSettings(rho=0.1)))
    assert plan.metrics.feasible
    # Push agent i toward agent j at their closest step by 0.2 % of the required distance, keeping x(T).
    pos = plan.states[:, :, : s.dim]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(s.n_agents)[:, :, None] * 1e9
    dist[:, :, [0, -1]] = 1e9  # interior steps only: the boundary states are fixed
    i, j, t = np.unravel_index(np.argmin(dist), dist.shape)
    normal = (pos[i, t] - pos[j, t]) / dist[i, j, t]
    maps = horizon_maps(s)
    rows = np.vstack([normal @ maps.gamma[t * s.nx : t * s.nx + s.dim], maps.g])
    saturated = np.abs(plan.controls[i].reshape(-1)) >= s.u_max * (1 - 1e-9)
    rows[:, saturated] = 0.0
    push = -(dist[i, j, t] - s.agent_separation) - 2e-3 * s.agent_separation
    delta = np.linalg.lstsq(rows, np.r_[push, np.zeros(s.nx)], rcond=None)[0]
    u = plan.controls.reshape(s.n_agents, -1).copy()
    u[i] += delta
    broken = rollout(s, u)
    rel = evaluate(s, *broken).relative_violations
    assert 1e-3 < rel.collision < 1e-2 and rel.control == 0
    fixed = repair(s, *broken)
    m = evaluate(s, *fixed)
    assert m.feasible and m.relative_violations.boundary <= 1e-9
    np.testing.assert_allclose(fixed[0][:, -1], broken[0][:, -1], atol=1e-12)
    moved = np.abs(fixed[1] - broken[1]).reshape(s.n_agents, -1)
    assert moved.max() <= 0.05 * s.u_max  # a small change
    assert np.all(moved[i, saturated] == 0)  # saturated burns stay
