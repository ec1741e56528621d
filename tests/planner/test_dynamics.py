"""Exact discretization and rollouts against closed forms and invariants of the equations of motion."""

import numpy as np
import pytest
from scipy.integrate import quad_vec

from planner import Scenario, sample
from planner.dynamics import continuous, control_to_final, discrete, horizon_maps, rollout, rollout_maps, zoh
from planner.scenario import CWH, DoubleIntegrator
from tests.cases import cw_transition, step_by_step


def _scenario(dynamics, dt: float, horizon: int = 3) -> Scenario:
    nx = 2 * dynamics.spatial_dim
    return Scenario(dynamics=dynamics, dt=dt, horizon=horizon, agents=[{"start": [0] * nx, "goal": [0] * nx}])


def _jacobi(states: np.ndarray, n: float) -> np.ndarray:
    """The Jacobi integral of the unforced Hill equations, |v|^2/2 - 3/2 n^2 x^2 + 1/2 n^2 z^2, per state."""
    x, z, v = states[..., 0], states[..., 2], states[..., 3:]
    return 0.5 * (v**2).sum(-1) - 1.5 * n**2 * x**2 + 0.5 * n**2 * z**2


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dt", [0.1, 0.7, 1.0, 55.5])
def test_double_integrator_zoh_is_the_kinematic_closed_form(dim, dt):
    a, b = discrete(_scenario(DoubleIntegrator(dim=dim), dt))
    eye = np.eye(dim)
    tol = 1e-14 * max(1.0, dt)  # a few ulps of the largest entry
    np.testing.assert_allclose(a, np.block([[eye, dt * eye], [0 * eye, eye]]), rtol=0, atol=tol)
    np.testing.assert_allclose(b, np.vstack([dt**2 / 2 * eye, dt * eye]), rtol=0, atol=tol)


@pytest.mark.parametrize("n", [0.0005, 0.001131, 0.01])
@pytest.mark.parametrize("dt", [1.0, 55.5, 600.0])
def test_cwh_zoh_is_the_clohessy_wiltshire_transition_and_its_input_integral(n, dt):
    dyn = CWH(mean_motion=n)
    a, b = discrete(_scenario(dyn, dt))
    phi = cw_transition(n, dt)
    np.testing.assert_allclose(a, phi, rtol=1e-10, atol=1e-12)
    assert np.abs(a - phi).max() <= 1e-12 * np.abs(phi).max()
    _, bc = continuous(dyn)
    # B = int_0^dt Phi(dt - s) Bc ds, the response to a unit acceleration held over the step
    b_ref, _ = quad_vec(lambda s: cw_transition(n, dt - s) @ bc, 0, dt, epsabs=1e-14 * dt**2)
    np.testing.assert_allclose(b, b_ref, rtol=1e-8, atol=1e-10)
    assert np.abs(b - b_ref).max() <= 1e-12 * np.abs(b_ref).max()


@pytest.mark.parametrize("rate,dt", [(0.5, 0.1), (2.0, 1.0), (-0.3, 3.0)])
def test_zoh_of_a_first_order_lag_is_its_exponential_closed_form(rate, dt):
    # x' = -rate x + u: A = exp(-rate dt), B = (1 - exp(-rate dt)) / rate
    a, b = zoh(np.array([[-rate]]), np.array([[1.0]]), dt)
    assert a[0, 0] == pytest.approx(np.exp(-rate * dt), rel=1e-14)
    assert b[0, 0] == pytest.approx((1 - np.exp(-rate * dt)) / rate, rel=1e-13)


@pytest.mark.parametrize("t", [0.0, 100.0, 2000.0])
def test_cwh_continuous_model_generates_the_clohessy_wiltshire_solution(t):
    # Phi' = Ac Phi: the textbook solution solves the Hill equations written in Ac (central difference in time)
    n, h = 0.001131, 1e-2
    ac, bc = continuous(CWH(mean_motion=n))
    rate = (cw_transition(n, t + h) - cw_transition(n, t - h)) / (2 * h)
    np.testing.assert_allclose(rate, ac @ cw_transition(n, t), rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(bc, np.vstack([np.zeros((3, 3)), np.eye(3)]))


@pytest.mark.parametrize("dynamics", [DoubleIntegrator(dim=2), CWH(mean_motion=0.001131)], ids=["di", "cwh"])
def test_steps_compose_a_step_of_twice_the_length_and_run_backwards_as_the_inverse(dynamics):
    # x' = Ac x is time-invariant: Phi(dt) Phi(dt) = Phi(2 dt), Phi(-dt) = Phi(dt)^-1, and the held input adds
    # B(2 dt) = Phi(dt) B(dt) + B(dt)
    dt = 40.0
    a, b = discrete(_scenario(dynamics, dt))
    a2, b2 = discrete(_scenario(dynamics, 2 * dt))
    np.testing.assert_allclose(a @ a, a2, rtol=1e-12, atol=1e-12 * np.abs(a2).max())
    np.testing.assert_allclose(a @ b + b, b2, rtol=1e-12, atol=1e-12 * np.abs(b2).max())
    back, _ = zoh(*continuous(dynamics), -dt)
    np.testing.assert_allclose(back @ a, np.eye(a.shape[0]), atol=1e-12 * np.abs(a).max())


def test_cwh_with_a_vanishing_mean_motion_is_the_3d_double_integrator():
    # the Coriolis and tidal terms are O(n dt) relative to the kinematic ones
    n, dt = 1e-12, 10.0
    a_cwh, b_cwh = discrete(_scenario(CWH(mean_motion=n), dt))
    a_di, b_di = discrete(_scenario(DoubleIntegrator(dim=3), dt))
    np.testing.assert_allclose(a_cwh, a_di, rtol=0, atol=10 * n * dt**2)
    np.testing.assert_allclose(b_cwh, b_di, rtol=0, atol=10 * n * dt**3)


def test_discrete_matrices_are_read_only():
    a, b = discrete(_scenario(DoubleIntegrator(dim=2), 1.0))
    with pytest.raises(ValueError):
        a[0, 0] = 2.0
    with pytest.raises(ValueError):
        b[0, 0] = 2.0


def test_constant_thrust_gives_the_uniform_acceleration_trajectory(di3d):
    # p(t) = p0 + v0 t + u t^2 / 2, v(t) = v0 + u t at every step
    a, b = discrete(di3d)
    x0 = np.array([[0.1, -0.2, 0.3, 0.05, 0.0, -0.1]])
    u = np.array([0.2, -0.1, 0.05])
    states = rollout(a, b, x0, np.tile(u, (1, di3d.horizon, 1)))
    t = di3d.dt * np.arange(di3d.horizon + 1)[:, None]
    np.testing.assert_allclose(states[0, :, :3], x0[0, :3] + x0[0, 3:] * t + u * t**2 / 2, atol=1e-13)
    np.testing.assert_allclose(states[0, :, 3:], x0[0, 3:] + u * t, atol=1e-13)


def test_rollout_equals_the_step_by_step_recursion(family):
    s = sample(family, 4)
    a, b = discrete(s)
    u = np.random.default_rng(1).uniform(-s.u_max, s.u_max, (s.n_agents, s.horizon, s.nu))
    ref = step_by_step(a, b, s.starts, u)
    np.testing.assert_allclose(rollout(a, b, s.starts, u), ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("family", ["di2d-10", "pro-10"])
def test_rollout_maps_match_the_step_by_step_rollout(family):
    s = sample(family, 1)
    a, b = discrete(s)
    u = np.random.default_rng(0).uniform(-s.u_max, s.u_max, (s.n_agents, s.horizon, s.nu))
    phi, gamma = rollout_maps(a, b, s.horizon)
    stacked = (s.starts @ phi.T + u.reshape(s.n_agents, -1) @ gamma.T).reshape(s.n_agents, s.horizon + 1, s.nx)
    ref = step_by_step(a, b, s.starts, u)
    np.testing.assert_allclose(stacked, ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    np.testing.assert_allclose(horizon_maps(s).states(s.starts, u.reshape(s.n_agents, -1)).reshape(stacked.shape),
                               ref, rtol=0, atol=1e-9 * np.abs(ref).max())


def test_horizon_maps_give_the_final_state_of_a_rollout(family):
    # x(T) = A^T x0 + G u, with G's columns the final states of unit impulses from rest
    s = sample(family, 2)
    a, b = discrete(s)
    maps = horizon_maps(s)
    t, nu = s.horizon, s.nu
    np.testing.assert_allclose(maps.a_t, np.linalg.matrix_power(a, t), rtol=1e-12, atol=1e-12)
    impulses = np.eye(t * nu).reshape(t * nu, t, nu)
    g_ref = step_by_step(a, b, np.zeros((t * nu, s.nx)), impulses)[:, -1].T
    np.testing.assert_allclose(maps.g, g_ref, rtol=1e-10, atol=1e-12 * np.abs(g_ref).max())
    np.testing.assert_allclose(control_to_final(a, b, t), g_ref, rtol=1e-10, atol=1e-12 * np.abs(g_ref).max())
    u = np.random.default_rng(3).uniform(-s.u_max, s.u_max, (s.n_agents, t, nu))
    final = step_by_step(a, b, s.starts, u)[:, -1]
    np.testing.assert_allclose(s.starts @ maps.a_t.T + u.reshape(s.n_agents, -1) @ maps.g.T, final,
                               rtol=0, atol=1e-9 * np.abs(final).max())


@pytest.mark.parametrize("family", ["di2d-1", "di2d-10", "pro-1"])
def test_min_energy_transfer_lands_on_the_goal_with_the_least_norm(family):
    s = sample(family, 5)
    a, b = discrete(s)
    maps = horizon_maps(s)
    u = maps.min_energy(s.starts, s.goals)  # (N, T*nu)
    final = step_by_step(a, b, s.starts, u.reshape(s.n_agents, s.horizon, s.nu))[:, -1]
    np.testing.assert_allclose(final, s.goals, rtol=0, atol=1e-9 * np.abs(s.goals).max())
    # the least-norm solution of G u = xT - A^T x0, by numpy's pseudo-inverse of an independently built G
    g = control_to_final(a, b, s.horizon)
    ref = (s.goals - s.starts @ np.linalg.matrix_power(a, s.horizon).T) @ np.linalg.pinv(g).T
    np.testing.assert_allclose(u, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    # moving along G's null space keeps the goal and only adds norm
    null = np.linalg.svd(g)[2][g.shape[0]:]
    bumped = u + 0.1 * np.abs(u).max() * np.random.default_rng(0).normal(size=(s.n_agents, len(null))) @ null
    np.testing.assert_allclose(bumped @ g.T, u @ g.T, atol=1e-9 * np.abs(s.goals).max())
    assert (np.linalg.norm(bumped, axis=1) > np.linalg.norm(u, axis=1)).all()


def test_free_pro_stays_on_its_orbit():
    s = sample("pro-1", 3)
    a, b = discrete(s)
    states = rollout(a, b, s.starts, np.zeros((1, s.horizon, 3)))
    # a PRO is periodic: after one orbit (T steps) the deputy is back where it started
    np.testing.assert_allclose(states[0, -1], s.starts[0], atol=1e-9 * np.abs(s.starts).max())


def test_any_drift_free_state_returns_after_one_orbit():
    # vy = -2 n x cancels the secular along-track term; the cross-track motion is a harmonic of period 2 pi / n
    n, steps = 0.001131, 64
    s = _scenario(CWH(mean_motion=n), 2 * np.pi / (n * steps), steps)
    rng = np.random.default_rng(11)
    x0 = rng.uniform(-50, 50, (5, 6)) * np.array([1, 1, 1, n, n, n])
    x0[:, 4] = -2 * n * x0[:, 0]
    states = rollout(*discrete(s), x0, np.zeros((5, steps, 3)))
    np.testing.assert_allclose(states[:, -1], x0, atol=1e-9 * np.abs(x0).max())


def test_a_drifting_state_slides_along_track_by_the_secular_term():
    # one orbit of Phi(t) from x0: y gains -(6 pi / n)(2 n x0 + vy0), everything else returns
    n, steps = 0.001131, 50
    s = _scenario(CWH(mean_motion=n), 2 * np.pi / (n * steps), steps)
    x0 = np.array([[10.0, -5.0, 3.0, 0.002, -0.01, 0.001]])
    end = rollout(*discrete(s), x0, np.zeros((1, steps, 3)))[0, -1]
    expected = x0[0].copy()
    expected[1] += -(6 * np.pi / n) * (2 * n * x0[0, 0] + x0[0, 4])
    np.testing.assert_allclose(end, expected, rtol=1e-9, atol=1e-9)


def test_unforced_cwh_motion_conserves_the_jacobi_integral():
    n = 0.001131
    s = _scenario(CWH(mean_motion=n), 30.0, 200)
    x0 = np.array([[20.0, -35.0, 8.0, 0.01, 0.03, -0.02]])
    states = rollout(*discrete(s), x0, np.zeros((1, 200, 3)))
    c = _jacobi(states[0], n)
    scale = 0.5 * (x0[0, 3:] ** 2).sum()  # the kinetic term, the largest of the three
    assert np.abs(c - c[0]).max() <= 1e-10 * scale
    # thrust does work: the same integral changes under a burn
    burned = rollout(*discrete(s), x0, np.full((1, 200, 3), 1e-4))
    assert np.abs(_jacobi(burned[0, -1], n) - c[0]) > 1e-3 * np.abs(c[0])


def test_unforced_double_integrator_keeps_its_velocity(di3d):
    a, b = discrete(di3d)
    x0 = np.array([[0.0, 0.0, 0.0, 0.1, -0.2, 0.3]])
    states = rollout(a, b, x0, np.zeros((1, di3d.horizon, 3)))
    np.testing.assert_allclose(states[0, :, 3:], np.tile(x0[0, 3:], (di3d.horizon + 1, 1)), atol=1e-15)


def test_a_control_held_over_k_steps_is_one_step_of_k_dt():
    # Why a coarse plan is an exact fine plan: ZOH over k steps of dt equals one step of k * dt.
    s = sample("pro-1", 0)
    k = 5
    coarse = s.model_copy(update={"horizon": s.horizon // k, "dt": s.dt * k})
    u = np.random.default_rng(0).uniform(-s.u_max, s.u_max, (1, coarse.horizon, s.nu))
    x_coarse = rollout(*discrete(coarse), s.starts, u)
    x_fine = rollout(*discrete(s), s.starts, np.repeat(u, k, axis=1))
    np.testing.assert_allclose(x_fine[:, ::k], x_coarse, rtol=1e-9, atol=1e-9 * np.abs(x_coarse).max())
