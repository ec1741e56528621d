"""Initial iterates: the learned guess, its fallback, the straight line and the minimum-energy transfer."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from planner import Guess, evaluate, guess, load_scenario, sample
from planner.guesses import (
    candidate_order,
    controls_from_states,
    find_model,
    interpolation,
    is_general,
    load_models,
    min_energy,
    model_infos,
    network_guess,
    rank,
    single_thread,
)
from planner.learning.distribution import sample_class
from planner.learning.features import features
from planner.learning.setdomain import class_violation
from planner.refiner.finish import finish
from tests.cases import exact_rollout, lstsq_controls

DEFAULT_MODELS = {"di2d-1": "di2d-1", "di2d-10": "di2d-10-100k", "pro-1": "pro-1", "pro-10": "pro-10-joint"}


@pytest.fixture
def learned(sampled):
    return sampled, guess(sampled)


def _finished_network_plan(s, name=None):
    return _finished_network_plan_in(s, None, name)


def _finished_network_plan_in(s, model_dir, name=None):
    """The served model's plan for s, finished exactly, computed here from the model's own controls (with one
    BLAS thread, as `guess` computes it: the same sums in the same order)."""
    m = find_model(s, model_dir, name)
    with single_thread():
        _, controls = m.predict(features(s)[None])
        states, controls = finish(s, controls[0])
    states[:, -1] = s.goals
    return states, controls


def test_every_shipped_family_is_served_by_its_default_network(sampled, family):
    assert find_model(sampled).name == DEFAULT_MODELS[family]


def test_the_guess_is_the_better_of_the_finished_network_plan_and_the_straight_line(learned, family):
    s, g = learned
    states, controls = _finished_network_plan(s)
    network, line = evaluate(s, states, controls), evaluate(s, *interpolation(s))
    assert g.states.shape == (s.n_agents, s.horizon + 1, s.nx) and g.controls.shape == (s.n_agents, s.horizon, s.nu)
    assert isinstance(g, Guess) and g.latency_ms >= 0
    if rank(network) <= rank(line):
        assert (g.source, g.family, g.model, g.reason, g.message) == ("mlp", family, DEFAULT_MODELS[family], "", "")
        np.testing.assert_array_equal(g.states, states)
        np.testing.assert_array_equal(g.controls, controls)
    else:
        _assert_is_interpolation(s, g)
        assert g.reason.startswith("the straight line beats the network's guess by the exact metrics: ")
    assert rank(g.metrics) == min(rank(network), rank(line))


def test_a_networks_guess_meets_the_boundary_states_the_dynamics_and_u_max(learned):
    s, g = learned
    if g.source != "mlp":
        return
    np.testing.assert_array_equal(g.states[:, 0], s.starts)
    np.testing.assert_array_equal(g.states[:, -1], s.goals)
    rel = g.metrics.relative_violations
    assert rel.boundary == 0 and rel.dynamics < 1e-11  # an exact rollout, landed on the goal
    assert np.abs(g.controls).max() <= s.u_max


def test_guess_controls_are_the_least_squares_fit_of_the_dynamics(learned):
    s, g = learned
    np.testing.assert_allclose(g.controls, lstsq_controls(s, g.states), rtol=0, atol=1e-11 * s.u_max)


def test_guess_metrics_are_the_metrics_of_its_plan(learned):
    s, g = learned
    assert g.metrics == evaluate(s, g.states, g.controls)  # the same plan, the same numbers
    assert g.to_dict()["metrics"] == g.metrics.to_dict()
    assert set(g.to_dict()) == {"source", "family", "model", "latency_ms", "metrics", "message", "reason"}


def _finished_candidates(s, m):
    """A general model's candidate plans for s, each finished exactly (x(T) pinned to the goal), in the model's
    order, and the index of the first by `candidate_order`."""
    states, controls = m.candidates(s)
    plans = []
    for c in controls:
        plan_states, plan_controls = finish(s, c)
        plan_states[:, -1] = s.goals
        plans.append((plan_states, plan_controls))
    return plans, candidate_order(s, states, controls)[0]


def test_every_shipped_model_gives_its_finished_plan_or_the_better_line_when_named():
    # a family model on its family's sampler, a general model on its class's training distribution
    infos = model_infos()
    assert {i.role for i in infos} >= {"default", "baseline"}
    loaded = {m.name: m for m in load_models()}
    for info in infos:
        m = loaded[info.name]
        s = sample_class(info.card["class"], 2) if is_general(m) else sample(info.family, 2)
        g = guess(s, model=info.name)
        if is_general(m):
            assert class_violation(m.domain, s) is None, info.name
            plans, first = _finished_candidates(s, m)
            network = network_guess(s, model=info.name)
            assert any(np.array_equal(network.states, p[0]) and np.array_equal(network.controls, p[1])
                       for p in plans), info.name
            assert rank(network.metrics) <= rank(evaluate(s, *plans[first])), info.name
            states, controls = network.states, network.controls
        else:
            states, controls = _finished_network_plan(s, info.name)
        if g.source == "mlp":
            assert (g.family, g.model) == (info.family, info.name)
            np.testing.assert_array_equal(g.states, states)
            np.testing.assert_array_equal(g.controls, controls)
            assert g.metrics.relative_violations.dynamics < 1e-11
        else:
            _assert_is_interpolation(s, g)
            assert rank(evaluate(s, *interpolation(s))) < rank(evaluate(s, states, controls)), info.name
        assert g.metrics == evaluate(s, g.states, g.controls)


def test_model_infos_list_one_default_model_per_shipped_family():
    infos = model_infos()
    defaults = {i.family: i.name for i in infos if i.role == "default"}
    assert defaults == DEFAULT_MODELS
    for info in infos:
        assert info.family == info.card["family"]
        if info.role == "general":  # its signature: its class and the ranges of its domain
            dom = info.card["domain"]
            assert info.family == info.card["class"] and info.signature["class"] == info.card["class"]
            assert all(info.signature[k] == dom[k] for k in ("dynamics", "dim", "n_agents", "horizon", "n_obstacles"))
        else:
            assert info.signature == info.card["signature"]
    assert {i.name for i in infos} == {m.name for m in load_models()}


def test_load_models_puts_each_familys_default_first_and_caches():
    models = load_models()
    assert load_models() is models
    first = {}
    for m in models:
        first.setdefault(m.family, m)
    general = {m.family: "general" for m in models if is_general(m)}  # one per class
    assert {f: m.card.get("role") for f, m in first.items()} == {**dict.fromkeys(DEFAULT_MODELS, "default"), **general}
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


def _assert_general_answer(s, g, m):
    """g, the guess for s from the shipped models, is general model m's: inside m's domain (by its card) m's
    finished plan where it is at least as good as the straight line by `rank`, else the line saying so; outside,
    the line with m's domain violation as the reason."""
    why = class_violation(m.domain, s)
    if why is not None:
        _assert_is_interpolation(s, g)
        assert g.reason == f"outside the {m.name} model's domain: {why}"
        return
    net = network_guess(s)
    assert (net.source, net.family, net.model) == ("mlp", m.model_class, m.name)
    if rank(net.metrics) <= rank(evaluate(s, *interpolation(s))):
        assert (g.source, g.family, g.model, g.reason) == ("mlp", m.model_class, m.name, "")
        np.testing.assert_array_equal(g.states, net.states)
        np.testing.assert_array_equal(g.controls, net.controls)
    else:
        _assert_is_interpolation(s, g)
        assert g.reason.startswith("the straight line beats the network's guess by the exact metrics: ")
        assert g.reason.endswith(f" ({m.name})")


def test_a_scenario_no_family_model_covers_falls_back_to_the_straight_line(single_di, di3d, single_cwh,
                                                                         family_model_dir):
    for s in (single_di, di3d, single_cwh):
        g = guess(s, family_model_dir)
        _assert_is_interpolation(s, g)
        assert g.reason.startswith("no model for ") and "no model covers this scenario" in g.message


@pytest.mark.parametrize("scenario, name", [("single_di", "di2d"), ("di3d", "di3d"), ("single_cwh", "cwh")])
def test_a_scenario_no_family_model_covers_gets_its_classs_general_model(request, shipped_general, scenario, name):
    m = shipped_general(name)
    s = request.getfixturevalue(scenario)
    _assert_general_answer(s, guess(s), m)


def _another_grid():
    return sample("di2d-10", 0).model_copy(update={"horizon": 12})


def test_a_family_scenario_on_another_grid_is_not_covered_by_a_family_model(family_model_dir):
    s = _another_grid()
    g = guess(s, family_model_dir)
    _assert_is_interpolation(s, g)
    assert g.reason == "no model for horizon 12 (2-D double integrator models for 10 agents: horizon 10)"


def _swarm(n, u_max=0.1):
    """n agents in a row, each moving 1 up, rest to rest (T = 10, dt = 1)."""
    return load_scenario({"u_max": u_max,
                          "agents": [{"start": [0.3 * i, 0, 0, 0], "goal": [0.3 * i, 1, 0, 0]} for i in range(n)]})


@pytest.mark.parametrize("n", [8, 12])
def test_a_swarm_of_a_size_no_family_model_takes_gets_the_line_and_says_so(n, family_model_dir):
    s = _swarm(n)
    g = guess(s, family_model_dir)
    _assert_is_interpolation(s, g)
    assert g.reason == f"no model for {n} agents (2-D double integrator models: 1 agent or 10 agents)"


def _moved(s, shift=0.0, scale=1.0):
    """s with every position scaled about the origin by scale, then shifted by shift on every axis."""
    doc = s.model_dump(mode="json")
    for agent in doc["agents"]:
        for end in ("start", "goal"):
            state = np.array(agent[end])
            state[: s.dim] = state[: s.dim] * scale + shift
            state[s.dim :] *= scale
            agent[end] = state.tolist()
    return load_scenario(doc)


@pytest.mark.parametrize("shift, scale", [(5.0, 1.0), (0.0, 2.0)])
def test_di2d_10_translated_or_scaled_leaves_the_family_models_domain_and_gets_the_line(shift, scale,
                                                                                      family_model_dir):
    s = _moved(sample("di2d-10", 0), shift, scale)
    g = guess(s, family_model_dir)
    _assert_is_interpolation(s, g)
    starts = s.starts[:, 0]
    want = f"starts outside the model's domain: x in [{starts.min():.3g}, {starts.max():.3g}] beyond ["
    assert g.reason.startswith(want) and g.reason.endswith("] (di2d-10-100k)")


def _another_u_max():
    return sample("di2d-10", 1).model_copy(update={"u_max": 0.2})


def test_another_u_max_leaves_the_family_models_domain(family_model_dir):
    s = _another_u_max()
    g = guess(s, family_model_dir)
    _assert_is_interpolation(s, g)
    assert g.reason == "u_max 0.2 outside [0.1, 0.1] (di2d-10-100k)"


def _scaled(s, k):
    """s with every length scaled by k: positions, velocities, radii, clearance and u_max."""
    doc = _moved(s, 0.0, k).model_dump(mode="json")
    return load_scenario({**doc, **{key: doc[key] * k for key in ("u_max", "agent_radius", "clearance")}})


GENERAL_DI2D = {  # scenarios no family model serves, inside the di2d general model's domain (dimensionless: any
    # place and any length unit is inside)
    "another-grid": _another_grid,
    "8-agents": lambda: _swarm(8, u_max=0.2),
    "12-agents": lambda: _swarm(12, u_max=0.2),  # u_max 0.2: the default 0.1 is short of the reach range at 12
    "translated": lambda: _moved(sample("di2d-10", 0), 5.0),
    "scaled": lambda: _scaled(sample("di2d-10", 0), 2.0),
    "another-u_max": _another_u_max,
}


@pytest.mark.parametrize("case", GENERAL_DI2D)
def test_a_scenario_no_family_model_serves_inside_the_di2d_domain_gets_the_di2d_general_model(case, shipped_general):
    m = shipped_general("di2d")
    s = GENERAL_DI2D[case]()
    assert class_violation(m.domain, s) is None
    _assert_general_answer(s, guess(s), m)


def test_an_in_domain_di2d_10_scenario_gets_the_networks_guess():
    s = sample("di2d-10", 1)
    g = guess(s)
    assert (g.source, g.model, g.reason) == ("mlp", "di2d-10-100k", "")
    assert rank(g.metrics) <= rank(evaluate(s, *interpolation(s)))


def test_a_network_guess_worse_than_the_line_by_the_exact_metrics_gives_the_line():
    # di2d-10 seed 0 lies in the domain, but the network's plan brings a pair closer than the straight line does
    s = sample("di2d-10", 0)
    assert find_model(s).name == "di2d-10-100k"
    network = evaluate(s, *_finished_network_plan(s))
    line = evaluate(s, *interpolation(s))
    assert not network.feasible and not line.feasible
    assert line.relative_violations.max() < network.relative_violations.max()
    net = network_guess(s)  # the network's plan itself, uncompared
    assert (net.source, net.model) == ("mlp", "di2d-10-100k") and net.metrics == network
    g = guess(s)
    _assert_is_interpolation(s, g)
    assert g.reason == ("the straight line beats the network's guess by the exact metrics: largest relative violation "
                        f"{line.relative_violations.collision:.3g} (collision) against largest relative violation "
                        f"{network.relative_violations.collision:.3g} (collision) (di2d-10-100k)")


def _widened_copy(tmp_path, name, **boxes):
    """A copy of a shipped model whose card's domain boxes are replaced by the given {box: (low, high)}."""
    src = Path(find_model(sample("di2d-1", 0), name=name).path)
    dst = tmp_path / name
    shutil.copytree(src, dst)
    card = json.loads((dst / "card.json").read_text())
    for box, (low, high) in boxes.items():
        card["domain"][box] = {"low": list(low), "high": list(high)}
    (dst / "card.json").write_text(json.dumps(card))
    return tmp_path


def test_a_coasting_transfer_gets_the_exact_straight_line_over_any_network(tmp_path):
    # at constant velocity the straight line is an exact rollout of zero controls: feasible with zero fuel, the
    # optimum; a network trained on rest-to-rest transfers (its domain widened here to admit the velocities)
    # cannot beat it
    wide = {"start_velocity": ((-1, -1), (1, 1)), "goal_velocity": ((-1, -1), (1, 1))}
    models = _widened_copy(tmp_path, "di2d-1", **wide)
    s = load_scenario({"agents": [{"start": [0, 0, 0.1, 0.1], "goal": [1, 1, 0.1, 0.1]}],
                       "agent_radius": 0.1, "clearance": 0.1, "obstacles": [{"center": [0.9, 0.1], "radius": 0.1}]})
    assert find_model(s, models).name == "di2d-1"
    g = guess(s, model_dir=models)
    _assert_is_interpolation(s, g)
    assert g.metrics.feasible and g.metrics.fuel == pytest.approx(0.0, abs=1e-15)
    network_fuel = evaluate(s, *_finished_network_plan_in(s, models)).fuel
    assert network_fuel > 0.1  # it brakes and burns again
    assert g.reason == ("the straight line beats the network's guess by the exact metrics: "
                        f"feasible, fuel {g.metrics.fuel:.4g} against feasible, fuel {network_fuel:.4g} (di2d-1)")


def test_a_named_model_that_does_not_match_falls_back_and_says_so():
    s = sample("di2d-10", 1)
    g = guess(s, model="pro-1")
    _assert_is_interpolation(s, g)
    assert "no model named 'pro-1' matches" in g.message
    assert g.reason == "no model for the 2-D double integrator (models: CWH)"
    assert guess(s, model="nonesuch").reason == "no model named 'nonesuch'"


def test_an_empty_model_directory_falls_back(tmp_path):
    s = sample("di2d-1", 0)
    g = guess(s, model_dir=tmp_path)
    _assert_is_interpolation(s, g)
    assert g.reason == "no model for the 2-D double integrator"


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

