"""The general (set-transformer) models through `planner.guesses`: model choice, the finished plan, the domain.

The models here are throw-away ones with random weights, built in a fixture (torch is needed to build them,
not to serve them); their cards carry the real class domains. Equivariance is a property of the architecture,
so random weights test it as well as trained ones.
"""

from __future__ import annotations

import shutil
from functools import lru_cache

import numpy as np
import pytest

from planner import evaluate, guess, load_scenario, sample
from planner.guesses import (
    DEFAULT_MODEL_DIR,
    candidate_order,
    choose_model,
    interpolation,
    model_infos,
    network_guess,
    rank,
)
from planner.learning import setmodel
from planner.learning.distribution import sample_class
from planner.learning.setdomain import class_domain, class_violation
from planner.refiner.finish import finish
from tests.cases import at_rest, in_length_unit

KNOTS = {"di2d": 20, "di3d": 20, "cwh": 50}
HEAD_GAIN = 0.1  # the random head's output layer scaled down: candidates near the minimum-energy transfer
FAMILY_MODELS = ("di2d-1", "di2d-10-100k")  # shipped family models copied beside the general ones

DOMAIN_SEEDS = 400  # draws per class domain: the same count ranges as the full domain, the shape ranges a little
# narrower (so stricter), in a fifth of the time


@lru_cache
def domain(name: str) -> dict:
    return class_domain(name, DOMAIN_SEEDS)


def _general_model(out_dir, name: str, dim: int, seed: int) -> None:
    """A random-weight general model of class `name` with its class's domain, written as settrain writes one."""
    torch = pytest.importorskip("torch")
    from planner.learning.settrain import build_torch

    torch.manual_seed(seed)
    n_agent, n_obstacle = 5 * dim + setmodel.N_GLOBAL, dim + 1 + setmodel.N_GLOBAL
    net = build_torch(n_agent, n_obstacle, dim, 32, 4, 2, 4, KNOTS[name])
    state = {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}
    state["head.2.weight"] *= HEAD_GAIN
    state["head.2.bias"] *= HEAD_GAIN
    card = {"name": f"{name}-general", "family": name, "class": name, "role": "general",
            "architecture": {"type": setmodel.ARCHITECTURE, "hidden": 32, "heads": 4, "layers": 2, "candidates": 4,
                             "knots": KNOTS[name], "nu": dim, "agent_features": n_agent, "obstacle_features": n_obstacle,
                             "global_features": setmodel.N_GLOBAL},
            "domain": domain(name)}
    setmodel.save(out_dir / card["name"], state, card)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A model directory with a general model per class and two shipped family models."""
    root = tmp_path_factory.mktemp("models")
    _general_model(root, "di2d", 2, seed=0)
    _general_model(root, "di3d", 3, seed=1)
    _general_model(root, "cwh", 3, seed=2)
    for name in FAMILY_MODELS:
        shutil.copytree(DEFAULT_MODEL_DIR / name, root / name)
    return root


@pytest.fixture(scope="module")
def di2d(models):
    return setmodel.load(models / "di2d-general")


def lanes(n_rows: int = 4, n_cols: int = 3, d: float = 0.3) -> dict:
    """n_rows x n_cols agents on a grid 2 d apart, each moving 6 d along x, rest to rest: parallel lanes, so the
    minimum-energy transfers keep every pair 2 d apart. T = 15, dt = 0.5; u_max about ten times what a straight
    rest-to-rest crossing of the swarm's extent needs."""
    ends = [((2 * d * i, 2 * d * j), (2 * d * i + 6 * d, 2 * d * j)) for i in range(n_rows) for j in range(n_cols)]
    side = 2 * d * n_rows + 6 * d
    return {"dt": 0.5, "horizon": 15, "u_max": 10 * side / (15 * 0.5) ** 2, "agent_radius": d / 3,
            "clearance": d / 3, "agents": at_rest(*ends)}


def coasting(d: float = 0.3) -> dict:
    """Twelve agents on a grid 2 d apart coasting 0.3 d along x at constant velocity: the straight line is an exact
    rollout of zero controls, feasible with no fuel, the optimum."""
    dt, horizon = 0.5, 15
    v = 0.3 * d / (dt * horizon)
    agents = [{"start": [2 * d * i, 2 * d * j, v, 0.0], "goal": [2 * d * i + 0.3 * d, 2 * d * j, v, 0.0]}
              for i in range(4) for j in range(3)]
    return {**lanes(d=d), "agents": agents}


def mixed() -> dict:
    """Six 2-D agents with start and goal velocities and two obstacles: no symmetry for a network to exploit."""
    rng = np.random.default_rng(3)
    d = 0.3
    starts = rng.permutation([[x, y] for x in (0.0, 0.7, 1.4) for y in (0.0, 0.8)])
    goals = starts[::-1] + [0.5, 0.6]
    agents = [{"start": [*p, *rng.uniform(-0.05, 0.05, 2)], "goal": [*g, *rng.uniform(-0.05, 0.05, 2)]}
              for p, g in zip(starts, goals, strict=True)]
    return {"dt": 0.4, "horizon": 12, "u_max": 0.5, "agent_radius": d / 3, "clearance": d / 3, "agents": agents,
            "obstacles": [{"center": [0.9, 1.6], "radius": 0.1}, {"center": [2.4, 0.2], "radius": 0.15}]}


def _double_integrator_rollout(s, controls: np.ndarray) -> np.ndarray:
    """Closed form, one step at a time: p' = p + v dt + u dt^2 / 2, v' = v + u dt."""
    d, dt = s.dim, s.dt
    x = [s.starts]
    for t in range(s.horizon):
        p, v, u = x[-1][:, :d], x[-1][:, d:], controls[:, t]
        x.append(np.concatenate([p + v * dt + u * dt**2 / 2, v + u * dt], axis=1))
    return np.stack(x, axis=1)


def test_a_12_agent_swarm_no_family_model_serves_gets_the_general_models_exact_plan(models):
    s = load_scenario(lanes())
    assert s.n_agents == 12 and class_violation(domain("di2d"), s) is None
    line = evaluate(s, *interpolation(s))
    assert not line.feasible  # a straight line from rest at constant speed breaks the dynamics
    g = guess(s, models)
    assert (g.source, g.family, g.model, g.reason, g.message) == ("mlp", "di2d", "di2d-general", "", "")
    assert g.metrics.feasible and rank(g.metrics) < rank(line)
    scale = np.abs(s.goals).max()
    np.testing.assert_allclose(g.states, _double_integrator_rollout(s, g.controls), rtol=0, atol=1e-12 * scale)
    np.testing.assert_array_equal(g.states[:, 0], s.starts)
    np.testing.assert_array_equal(g.states[:, -1], s.goals)
    assert np.abs(g.controls).max() <= s.u_max
    assert g.metrics == evaluate(s, g.states, g.controls)


def test_a_family_model_keeps_priority_and_a_scenario_outside_its_domain_gets_the_general_model(models):
    s = sample("di2d-10", 1)
    assert choose_model(s, models)[0].name == "di2d-10-100k"
    doc = s.model_dump(mode="json")
    for agent in doc["agents"]:
        for end in ("start", "goal"):
            agent[end][:2] = [agent[end][0] + 5.0, agent[end][1] + 5.0]
    moved = load_scenario(doc)
    m, why = choose_model(moved, models)
    assert (m.name, why) == ("di2d-general", "")
    assert network_guess(moved, models).model == "di2d-general"


def test_a_named_general_model_serves_its_class_and_refuses_another(models):
    s = load_scenario(lanes())
    assert choose_model(s, models, "di2d-general")[0].name == "di2d-general"
    g = guess(s, models, model="di3d-general")
    assert (g.source, g.model) == ("interpolation", None)
    assert g.reason == ("outside the di3d-general model's domain: dynamics double_integrator in 2-D, the model's are "
                        "double_integrator in 3-D")


def test_a_3d_swarm_gets_the_di3d_model(models):
    s = sample_class("di3d", 17)
    assert s.dim == 3 and class_violation(domain("di3d"), s) is None
    m, why = choose_model(s, models)
    assert (m.name, why) == ("di3d-general", "")
    net = network_guess(s, models)
    assert (net.source, net.family, net.model) == ("mlp", "di3d", "di3d-general")
    np.testing.assert_allclose(net.states, _double_integrator_rollout(s, net.controls), rtol=0,
                               atol=1e-12 * np.abs(s.goals).max())


def test_a_coasting_swarm_gets_the_exact_straight_line_over_the_general_model(models):
    s = load_scenario(coasting())
    assert class_violation(domain("di2d"), s) is None
    net = network_guess(s, models)
    assert net.model == "di2d-general" and net.metrics.fuel > 0
    g = guess(s, models)
    assert (g.source, g.model) == ("interpolation", None)
    assert g.metrics.feasible and g.metrics.fuel == pytest.approx(0.0, abs=1e-15)
    assert g.reason.startswith("the straight line beats the network's guess by the exact metrics: feasible, fuel "
                               f"{g.metrics.fuel:.4g} against ") and g.reason.endswith(" (di2d-general)")


def test_a_cwh_swarm_gets_the_cwh_model_and_its_plan_meets_the_cwh_dynamics(models):
    s = sample_class("cwh", 5)
    assert class_violation(domain("cwh"), s) is None
    assert choose_model(s, models)[0].name == "cwh-general"
    net = network_guess(s, models)
    assert (net.source, net.family, net.model) == ("mlp", "cwh", "cwh-general")
    rel = net.metrics.relative_violations
    assert rel.dynamics < 1e-11 and rel.boundary == 0 and rel.control == 0


def _reason(models, s) -> str:
    g = guess(s, models)
    assert (g.source, g.family, g.model) == ("interpolation", None, None)
    np.testing.assert_array_equal(g.states, interpolation(s)[0])
    return g.reason


def test_a_swarm_of_60_agents_in_2d_gets_the_line_and_the_agent_count_as_the_reason(models):
    ends = [((0.4 * (i % 10), 0.4 * (i // 10)), (0.4 * (i % 10) + 1.0, 0.4 * (i // 10))) for i in range(60)]
    s = load_scenario({"dt": 1.0, "horizon": 12, "u_max": 0.2, "agent_radius": 0.1, "clearance": 0.1,
                       "agents": at_rest(*ends)})
    low, high = domain("di2d")["n_agents"]
    assert _reason(models, s) == f"outside the di2d-general model's domain: n_agents 60 outside [{low}, {high}]"


def test_a_2d_scenario_with_4_obstacles_gets_the_line_and_the_obstacle_count_as_the_reason(models):
    doc = lanes()
    doc["obstacles"] = [{"center": [10.0 + k, 10.0], "radius": 0.1} for k in range(4)]
    low, high = domain("di2d")["n_obstacles"]
    reason = _reason(models, load_scenario(doc))
    assert reason == f"outside the di2d-general model's domain: n_obstacles 4 outside [{low}, {high}]"


def test_a_shape_outside_the_domain_is_named_in_the_reason(models):
    doc = lanes()
    doc["u_max"] *= 1000  # full thrust would cross the swarm thousands of times over: far beyond the reach range
    assert _reason(models, load_scenario(doc)).startswith("outside the di2d-general model's domain: "
                                                          "log(u_max dt^2 T^2 / extent) ")


@pytest.mark.parametrize("source", [lanes, coasting, mixed, 3, 11, 29, 40])
def test_the_guess_is_never_worse_than_the_line_and_is_one_of_the_two_plans(models, source):
    s = sample_class("di2d", source) if isinstance(source, int) else load_scenario(source())
    net = network_guess(s, models)
    line_states, line_controls = interpolation(s)
    line = evaluate(s, line_states, line_controls)
    g = guess(s, models)
    assert rank(g.metrics) <= rank(line) and rank(g.metrics) == min(rank(net.metrics), rank(line))
    want = (net.states, net.controls) if g.source == "mlp" else (line_states, line_controls)
    np.testing.assert_array_equal(g.states, want[0])
    np.testing.assert_array_equal(g.controls, want[1])


def test_candidate_order_puts_clear_plans_first_then_the_least_fuel():
    s = load_scenario({"dt": 1.0, "horizon": 2, "u_max": 1.0, "agent_radius": 0.1, "clearance": 0.1,
                       "agents": at_rest(((0, 0), (0, 1)), ((1, 0), (1, 1)))})
    states = np.zeros((3, 2, 3, 4))
    states[:, 0, :, 1] = states[:, 1, :, 1] = [0.0, 0.5, 1.0]
    states[:, 1, :, 0] = 1.0
    states[0, 1, 1, 0] = 0.2  # candidate 0: agent 1 swings within 0.2 of agent 0 (0.3 required)
    controls = np.zeros((3, 2, 2, 2))
    controls[1] = 0.4  # clear, fuel 3.2
    controls[2] = 0.1  # clear, fuel 0.8
    controls[2, 0, 0, 0] = 5.0  # beyond u_max: counts as u_max (1.0), so candidate 2 still burns less than 1
    assert list(candidate_order(s, states, controls)) == [2, 1, 0]


@pytest.mark.parametrize("source", [mixed, 40])
def test_the_general_plan_is_a_finished_candidate_at_least_as_good_as_the_cheap_orders_first(models, di2d, source):
    s = sample_class("di2d", source) if isinstance(source, int) else load_scenario(source())
    states, controls = di2d.candidates(s)
    finished = []
    for c in controls:
        plan_states, plan_controls = finish(s, c)
        plan_states[:, -1] = s.goals
        finished.append((plan_states, plan_controls, evaluate(s, plan_states, plan_controls)))
    net = network_guess(s, models)
    assert any(np.array_equal(net.controls, f[1]) and np.array_equal(net.states, f[0]) for f in finished)
    assert rank(net.metrics) <= rank(finished[candidate_order(s, states, controls)[0]][2])


def _candidates(model, doc: dict):
    return model.candidates(load_scenario(doc))


def _positions(states: np.ndarray, dim: int = 2) -> np.ndarray:
    return states[..., :dim]


def test_permuting_the_agents_or_the_obstacles_permutes_the_candidates(di2d):
    doc = mixed()
    order = [4, 0, 5, 2, 1, 3]
    states, controls = _candidates(di2d, doc)
    permuted = {**doc, "agents": [doc["agents"][i] for i in order], "obstacles": doc["obstacles"][::-1]}
    p_states, p_controls = _candidates(di2d, permuted)
    assert np.ptp(controls, axis=0).max() > 1e-3 * doc["u_max"]  # the candidates differ: a real test of each
    np.testing.assert_allclose(p_states, states[:, order], rtol=0, atol=1e-6)
    np.testing.assert_allclose(p_controls, controls[:, order], rtol=0, atol=1e-6 * doc["u_max"])


def test_translating_a_double_integrator_scenario_translates_the_candidates(di2d):
    doc = mixed()
    shift = np.array([37.0, -12.5])
    moved = {**doc, "agents": [{end: [*(np.array(a[end][:2]) + shift), *a[end][2:]] for end in ("start", "goal")}
                               for a in doc["agents"]],
             "obstacles": [{"center": list(np.array(o["center"]) + shift), "radius": o["radius"]}
                           for o in doc["obstacles"]]}
    states, controls = _candidates(di2d, doc)
    m_states, m_controls = _candidates(di2d, moved)
    np.testing.assert_allclose(_positions(m_states), _positions(states) + shift, rtol=0, atol=1e-6)
    np.testing.assert_allclose(m_states[..., 2:], states[..., 2:], rtol=0, atol=1e-6)
    np.testing.assert_allclose(m_controls, controls, rtol=0, atol=1e-6 * doc["u_max"])


@pytest.mark.parametrize("k", [0.01, 30.0])
def test_scaling_lengths_scales_the_positions_and_controls(di2d, k):
    doc = mixed()
    states, controls = _candidates(di2d, doc)
    k_states, k_controls = _candidates(di2d, in_length_unit(doc, k))
    np.testing.assert_allclose(k_states, states * k, rtol=0, atol=1e-6 * k)
    np.testing.assert_allclose(k_controls, controls * k, rtol=0, atol=1e-6 * k * doc["u_max"])


@pytest.mark.parametrize("k", [0.2, 7.0])
def test_scaling_time_keeps_the_positions(di2d, k):
    doc = mixed()
    slow = {**doc, "dt": doc["dt"] * k, "u_max": doc["u_max"] / k**2,
            "agents": [{end: [*a[end][:2], *(np.array(a[end][2:]) / k)] for end in ("start", "goal")}
                       for a in doc["agents"]]}
    states, controls = _candidates(di2d, doc)
    k_states, k_controls = _candidates(di2d, slow)
    np.testing.assert_allclose(_positions(k_states), _positions(states), rtol=0, atol=1e-6)
    np.testing.assert_allclose(k_states[..., 2:], states[..., 2:] / k, rtol=0, atol=1e-6 / k)
    np.testing.assert_allclose(k_controls, controls / k**2, rtol=0, atol=1e-6 * doc["u_max"] / k**2)


def test_model_infos_list_the_general_models_with_their_domains_ranges(models):
    infos = {i.name: i for i in model_infos(models)}
    assert set(infos) == {"di2d-general", "di3d-general", "cwh-general", *FAMILY_MODELS}
    assert infos["cwh-general"].signature["orbits"] == domain("cwh")["orbits"]
    dom = domain("di3d")
    info = infos["di3d-general"]
    assert (info.family, info.role) == ("di3d", "general")
    assert info.signature == {"dynamics": "double_integrator", "dim": 3, "class": "di3d",
                              "n_agents": dom["n_agents"], "horizon": dom["horizon"],
                              "n_obstacles": dom["n_obstacles"]}
    assert infos["di2d-1"].signature == infos["di2d-1"].card["signature"]


@pytest.fixture(scope="module")
def anyio_backend():
    return "asyncio"


@pytest.mark.anyio
async def test_the_service_lists_the_general_models_and_serves_their_guess(models, tmp_path):
    from tests.service.conftest import Running, make_settings

    async with Running(make_settings(tmp_path, model_dir=str(models))) as client:
        listed = (await client.get("/v1/models")).json()
        answer = await client.post("/v1/guess", json={"scenario": lanes()})
    general = next(m for m in listed["models"] if m["name"] == "di2d-general")
    assert general["role"] == "general" and general["signature"]["n_agents"] == domain("di2d")["n_agents"]
    assert answer.status_code == 200
    g = answer.json()["guess"]
    assert (g["source"], g["family"], g["model"], g["reason"]) == ("mlp", "di2d", "di2d-general", "")
    want = guess(load_scenario(lanes()), models)
    np.testing.assert_allclose(g["states"], want.states, rtol=0, atol=1e-12)
