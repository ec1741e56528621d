"""Validation names the field and the reason."""

import math

import pytest
from pydantic import ValidationError

from planner.families import FAMILIES, pro_state, sample
from planner.scenario import Limits, load_scenario

BASE = {
    "dynamics": {"model": "double_integrator", "dim": 2},
    "dt": 1.0,
    "horizon": 10,
    "u_max": 0.1,
    "agent_radius": 0.05,
    "clearance": 0.05,
    "agents": [{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0]}, {"start": [0.5, 0, 0, 0], "goal": [0, 1, 0, 0]}],
    "obstacles": [],
}


def errors_of(data, **kw):
    with pytest.raises(ValidationError) as info:
        load_scenario(data, **kw)
    return {".".join(map(str, e["loc"])): e["msg"] for e in info.value.errors()}


def with_(**changes):
    return {**BASE, **changes}


def test_valid_scenario_derives_shapes():
    s = load_scenario(BASE)
    assert (s.nx, s.nu, s.n_agents) == (4, 2, 2)
    assert s.starts.shape == (2, 4) and s.agent_separation == pytest.approx(0.15)


def test_wrong_vector_length_names_agent_and_field():
    errs = errors_of(with_(agents=[{"start": [0, 0, 0], "goal": [1, 1, 0, 0]}]))
    assert "agents.0.start" in errs and "expected 4" in errs["agents.0.start"]


def test_non_finite_numbers_rejected():
    errs = errors_of(with_(agents=[{"start": [0, math.nan, 0, 0], "goal": [1, 1, 0, 0]}]))
    assert any(k.startswith("agents.0.start") for k in errs)
    errs = errors_of(with_(dt=math.inf))
    assert "dt" in errs


@pytest.mark.parametrize("field,value", [("dt", 0), ("dt", -1), ("u_max", 0), ("agent_radius", -0.1), ("clearance", -1)])
def test_non_positive_or_negative_parameters_rejected(field, value):
    assert field in errors_of(with_(**{field: value}))


def test_limits_on_agents_and_horizon():
    errs = errors_of(BASE, limits=Limits(max_agents=1))
    assert "limit" in errs["agents"]
    errs = errors_of(with_(horizon=500))
    assert "limit" in errs["horizon"]


def test_overlapping_starts_and_obstacles_rejected():
    close = [{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0]}, {"start": [0.1, 0, 0, 0], "goal": [0, 1, 0, 0]}]
    errs = errors_of(with_(agents=close))
    assert "agents.1.start" in errs and "agent 0" in errs["agents.1.start"]
    errs = errors_of(with_(obstacles=[{"center": [1.0, 1.05], "radius": 0.1}]))
    assert "agents.0.goal" in errs and "obstacle 0" in errs["agents.0.goal"]
    errs = errors_of(with_(obstacles=[{"center": [1.0], "radius": 0.1}]))
    assert "obstacles.0.center" in errs


def test_unknown_fields_and_models_rejected():
    assert "not permitted" in errors_of(with_(speed=3))["speed"]
    errs = errors_of(with_(dynamics={"model": "warp"}))
    assert any(k.startswith("dynamics") for k in errs)


def test_families_are_seeded_and_valid():
    for family in FAMILIES:
        a, b = sample(family, 7).model_dump(), sample(family, 7).model_dump()
        assert a == b
        assert sample(family, 8).model_dump() != a


def test_pro_states_satisfy_energy_matching_and_concentric_conditions():
    n = 0.001131
    x = pro_state(40.0, 1.2, n)
    assert x[4] == pytest.approx(-2 * n * x[0])  # Eq. 10
    assert x[3] == pytest.approx(n * x[1] / 2)  # Eq. 11
    s = sample("pro-10", 2)
    assert s.dt * s.horizon * n == pytest.approx(2 * math.pi)
