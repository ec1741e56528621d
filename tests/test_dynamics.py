"""Exact discretization against closed forms."""

import numpy as np
from scipy.integrate import quad_vec

from planner.dynamics import continuous, discrete, rollout
from planner.families import sample
from planner.scenario import CWH, DoubleIntegrator, Scenario


def _scenario(dynamics, dt):
    nx = 2 * dynamics.spatial_dim
    return Scenario(dynamics=dynamics, dt=dt, horizon=3, agents=[{"start": [0] * nx, "goal": [0] * nx}])


def test_double_integrator_matches_kinematics():
    for dim in (2, 3):
        a, b = discrete(_scenario(DoubleIntegrator(dim=dim), 0.7))
        eye = np.eye(dim)
        np.testing.assert_allclose(a, np.block([[eye, 0.7 * eye], [0 * eye, eye]]), atol=1e-14)
        np.testing.assert_allclose(b, np.vstack([0.7**2 / 2 * eye, 0.7 * eye]), atol=1e-14)


def cw_transition(n: float, t: float) -> np.ndarray:
    """Clohessy-Wiltshire state-transition matrix (x radial, y along-track, z cross-track)."""
    s, c = np.sin(n * t), np.cos(n * t)
    return np.array(
        [
            [4 - 3 * c, 0, 0, s / n, 2 * (1 - c) / n, 0],
            [6 * (s - n * t), 1, 0, -2 * (1 - c) / n, (4 * s - 3 * n * t) / n, 0],
            [0, 0, c, 0, 0, s / n],
            [3 * n * s, 0, 0, c, 2 * s, 0],
            [-6 * n * (1 - c), 0, 0, -2 * s, 4 * c - 3, 0],
            [0, 0, -n * s, 0, 0, c],
        ]
    )


def test_cwh_matches_clohessy_wiltshire_solution():
    n, dt = 0.001131, 55.5
    dyn = CWH(mean_motion=n)
    a, b = discrete(_scenario(dyn, dt))
    np.testing.assert_allclose(a, cw_transition(n, dt), rtol=1e-10, atol=1e-12)
    _, bc = continuous(dyn)
    b_ref, _ = quad_vec(lambda s: cw_transition(n, dt - s) @ bc, 0, dt, epsabs=1e-13)
    np.testing.assert_allclose(b, b_ref, rtol=1e-8, atol=1e-10)


def test_free_pro_stays_on_its_orbit():
    s = sample("pro-1", 3)
    a, b = discrete(s)
    states = rollout(a, b, s.starts, np.zeros((1, s.horizon, 3)))
    # a PRO is periodic: after one orbit (T steps) the deputy is back where it started
    np.testing.assert_allclose(states[0, -1], s.starts[0], atol=1e-9 * np.abs(s.starts).max())


def test_rollout_maps_match_the_step_by_step_rollout():
    from planner.dynamics import rollout_maps

    s = sample("pro-10", 1)
    a, b = discrete(s)
    u = np.random.default_rng(0).normal(scale=1e-3, size=(s.n_agents, s.horizon, 3))
    phi, gamma = rollout_maps(a, b, s.horizon)
    stacked = (s.starts @ phi.T + u.reshape(s.n_agents, -1) @ gamma.T).reshape(s.n_agents, s.horizon + 1, 6)
    np.testing.assert_allclose(stacked, rollout(a, b, s.starts, u), rtol=0, atol=1e-9 * np.abs(s.starts).max())


def test_a_control_held_over_k_steps_is_one_step_of_k_dt():
    # Why a coarse plan is an exact fine plan: ZOH over k steps of dt equals one step of k * dt.
    s = sample("pro-1", 0)
    k = 5
    coarse = s.model_copy(update={"horizon": s.horizon // k, "dt": s.dt * k})
    u = np.random.default_rng(0).uniform(-s.u_max, s.u_max, (1, coarse.horizon, s.nu))
    x_coarse = rollout(*discrete(coarse), s.starts, u)
    x_fine = rollout(*discrete(s), s.starts, np.repeat(u, k, axis=1))
    np.testing.assert_allclose(x_fine[:, ::k], x_coarse, rtol=1e-9, atol=1e-9 * np.abs(x_coarse).max())


def test_min_energy_start_is_the_least_norm_transfer_of_the_double_integrator():
    # Closed form per axis, dt = 1: p(T) = sum_k (T - k - 1/2) u_k and v(T) = sum_k u_k, so the least-norm controls
    # are u_k = alpha (T - k - 1/2) + beta, with (alpha, beta) fixed by the two terminal conditions.
    from planner.guess import min_energy
    from planner.metrics import evaluate

    s = sample("di2d-1", 0)
    states, controls = min_energy(s)
    t = s.horizon
    lever = t - np.arange(t) - 0.5
    m = np.array([[lever @ lever, lever.sum()], [lever.sum(), t]])
    for axis in range(2):
        alpha, beta = np.linalg.solve(m, [s.goals[0, axis] - s.starts[0, axis], 0.0])  # rest to rest
        np.testing.assert_allclose(controls[0, :, axis], alpha * lever + beta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(states[:, 0], s.starts, atol=1e-12)
    np.testing.assert_allclose(states[:, -1], s.goals, atol=1e-12)
    assert evaluate(s, states, controls).violations.dynamics < 1e-12
