"""Initial iterates: the learned guess, its fallback, the straight line and the minimum-energy transfer."""

import numpy as np
import pytest

from planner import Guess, evaluate, guess, load_scenario, sample
from planner.guesses import controls_from_states, interpolation, load_models, min_energy, model_infos, single_thread
from tests.cases import exact_rollout, lstsq_controls

DEFAULT_MODELS = {"di2d-1": "di2d-1", "di2d-10": "di2d-10-100k", "pro-1": "pro-1", "pro-10": "pro-10-joint"}


@pytest.fixture
def learned(sampled):
    return sampled, guess(sampled)


def test_every_shipped_family_gets_its_default_network(learned, family):
    s, g = learned
    assert isinstance(g, Guess)
    assert (g.source, g.family, g.model) == ("mlp", family, DEFAULT_MODELS[family])
    assert g.states.shape == (s.n_agents, s.horizon + 1, s.nx) and g.controls.shape == (s.n_agents, s.horizon, s.nu)
    assert g.latency_ms >= 0 and g.message == ""


def test_the_guess_is_pinned_to_the_boundary_states(learned):
    s, g = learned
    np.testing.assert_array_equal(g.states[:, 0], s.starts)
    np.testing.assert_array_equal(g.states[:, -1], s.goals)
    assert g.metrics.violations.boundary == 0.0


def test_guess_controls_are_the_least_squares_fit_of_the_dynamics(learned):
    s, g = learned
    np.testing.assert_allclose(g.controls, lstsq_controls(s, g.states), rtol=0, atol=1e-12 * s.u_max)


def test_default_networks_predict_plans_that_obey_the_dynamics(learned):
    # the shipped default models end in a dynamics layer: their states are a rollout of their controls
    _, g = learned
    assert g.metrics.relative_violations.dynamics < 1e-9


def test_guess_metrics_are_the_metrics_of_its_plan(learned):
    s, g = learned
    assert g.metrics == evaluate(s, g.states, g.controls)  # the same plan, the same numbers
    assert g.to_dict()["metrics"] == g.metrics.to_dict()
    assert set(g.to_dict()) == {"source", "family", "model", "latency_ms", "metrics", "message"}


def test_every_shipped_model_gives_a_pinned_least_squares_guess_when_named():
    infos = model_infos()
    assert {i.role for i in infos} >= {"default", "baseline"}
    for info in infos:
        s = sample(info.family, 2)
        g = guess(s, model=info.name)
        assert (g.source, g.family, g.model) == ("mlp", info.family, info.name)
        np.testing.assert_array_equal(g.states[:, 0], s.starts)
        np.testing.assert_array_equal(g.states[:, -1], s.goals)
        np.testing.assert_allclose(g.controls, lstsq_controls(s, g.states), rtol=0, atol=1e-12 * s.u_max)
        assert g.metrics == evaluate(s, g.states, g.controls)


def test_model_infos_list_one_default_model_per_shipped_family():
    infos = model_infos()
    defaults = {i.family: i.name for i in infos if i.role == "default"}
    assert defaults == DEFAULT_MODELS
    for info in infos:
        assert info.signature == info.card["signature"] and info.family == info.card["family"]
    assert {i.name for i in infos} == {m.name for m in load_models()}


def test_load_models_puts_each_familys_default_first_and_caches():
    models = load_models()
    assert load_models() is models
    first = {}
    for m in models:
        first.setdefault(m.family, m)
    assert {f: m.card.get("role") for f, m in first.items()} == dict.fromkeys(DEFAULT_MODELS, "default")
    assert [m.name for m in load_models(reload=True)] == [m.name for m in models]


def test_single_thread_limits_blas_to_one_thread():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    with single_thread():
        blas = [p for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]
        assert blas and all(p["num_threads"] == 1 for p in blas)


def _assert_is_interpolation(s, g):
    assert (g.source, g.family, g.model) == ("interpolation", None, None)
    states, controls = interpolation(s)
    np.testing.assert_array_equal(g.states, states)
    np.testing.assert_array_equal(g.controls, controls)
    assert g.metrics == evaluate(s, states, controls)


def test_a_scenario_no_model_covers_falls_back_to_the_straight_line(single_di, di3d, single_cwh):
    for s in (single_di, di3d, single_cwh):
        g = guess(s)
        _assert_is_interpolation(s, g)
        assert "no model covers this scenario" in g.message


def test_a_family_scenario_on_another_grid_is_not_covered():
    s = sample("di2d-10", 0).model_copy(update={"horizon": 12})
    _assert_is_interpolation(s, guess(s))


def test_a_named_model_that_does_not_match_falls_back_and_says_so():
    s = sample("di2d-10", 1)
    g = guess(s, model="pro-1")
    _assert_is_interpolation(s, g)
    assert "no model named 'pro-1' matches" in g.message


def test_an_empty_model_directory_falls_back(tmp_path):
    s = sample("di2d-1", 0)
    _assert_is_interpolation(s, guess(s, model_dir=tmp_path))


def test_interpolation_runs_straight_from_start_to_goal_at_constant_pace(sampled):
    states, controls = interpolation(sampled)
    t = sampled.horizon
    np.testing.assert_array_equal(states[:, 0], sampled.starts)
    np.testing.assert_allclose(states[:, -1], sampled.goals, rtol=0, atol=1e-15 * np.abs(sampled.goals).max())
    for k in range(t + 1):
        np.testing.assert_allclose(states[:, k], sampled.starts + k / t * (sampled.goals - sampled.starts),
                                   rtol=1e-12, atol=1e-12 * np.abs(sampled.goals).max())
    np.testing.assert_allclose(controls, lstsq_controls(sampled, states), rtol=0, atol=1e-12 * sampled.u_max)


def test_controls_from_states_recovers_the_controls_of_an_exact_rollout(di3d):
    u = np.random.default_rng(0).uniform(-di3d.u_max, di3d.u_max, (di3d.n_agents, di3d.horizon, di3d.nu))
    states = exact_rollout(di3d, u)
    np.testing.assert_allclose(controls_from_states(di3d, states), u, rtol=0, atol=1e-12)


def test_min_energy_start_is_the_least_norm_transfer_of_the_double_integrator():
    # Closed form per axis, dt = 1: p(T) = sum_k (T - k - 1/2) u_k and v(T) = sum_k u_k, so the least-norm controls
    # are u_k = alpha (T - k - 1/2) + beta, with (alpha, beta) fixed by the two terminal conditions.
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


def test_min_energy_with_initial_velocity_matches_the_closed_form():
    # per axis, any dt: p(T) - p0 - v0 T dt = dt^2 sum_k lever_k u_k and v(T) - v0 = dt sum_k u_k, two rows R;
    # the least-norm u solving R u = r is R^T (R R^T)^-1 r
    dt, t = 0.5, 8
    s = load_scenario({"dt": dt, "horizon": t, "u_max": 1.0,
                       "agents": [{"start": [0, 0, 0.2, -0.1], "goal": [1, 0.5, 0, 0.3]}]})
    _, controls = min_energy(s)
    rows = np.vstack([dt**2 * (t - np.arange(t) - 0.5), dt * np.ones(t)])
    for axis in range(2):
        p0, v0, pt, vt = s.starts[0, axis], s.starts[0, 2 + axis], s.goals[0, axis], s.goals[0, 2 + axis]
        rhs = [pt - p0 - v0 * t * dt, vt - v0]
        np.testing.assert_allclose(controls[0, :, axis], rows.T @ np.linalg.solve(rows @ rows.T, rhs), rtol=0, atol=1e-12)


def test_min_energy_obeys_the_cwh_dynamics_and_reaches_the_goal(single_cwh):
    states, controls = min_energy(single_cwh)
    m = evaluate(single_cwh, states, controls)
    assert m.relative_violations.dynamics < 1e-12 and m.relative_violations.boundary < 1e-12


def test_min_energy_reaches_every_goal_of_a_swarm(head_on_swap):
    states, controls = min_energy(head_on_swap)
    m = evaluate(head_on_swap, states, controls)
    assert m.relative_violations.dynamics < 1e-12 and m.relative_violations.boundary < 1e-12
    # the swap is symmetric: the two least-norm transfers are mirror images about x = 1/2
    np.testing.assert_allclose(states[1, :, 0], 1 - states[0, :, 0], atol=1e-12)

