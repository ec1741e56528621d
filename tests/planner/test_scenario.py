"""Validation names the field and the reason; scenarios round-trip through JSON."""

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

from planner import Limits, Scenario, load_scenario
from planner.scenario import describe_errors
from tests.cases import at_rest, scenario_dict

BASE = scenario_dict()


def errors_of(data, **kw):
    with pytest.raises(ValidationError) as info:
        load_scenario(data, **kw)
    return {".".join(map(str, e["loc"])): e["msg"] for e in info.value.errors()}


with_ = scenario_dict


def test_valid_scenario_derives_shapes():
    s = load_scenario(BASE)
    assert (s.nx, s.nu, s.n_agents) == (4, 2, 2)
    assert s.starts.shape == (2, 4) and s.agent_separation == pytest.approx(0.15)


def test_derived_quantities_follow_the_fields(di3d):
    assert (di3d.dim, di3d.nx, di3d.nu, di3d.n_agents, di3d.n_obstacles) == (3, 6, 3, 2, 1)
    assert di3d.duration == pytest.approx(0.5 * 12)
    assert di3d.agent_separation == pytest.approx(2 * 0.05 + 0.05)
    np.testing.assert_allclose(di3d.obstacle_separation, [0.05 + 0.1 + 0.05])
    np.testing.assert_array_equal(di3d.goals[:, :3], [[1, 1, 1], [0, 1, 1]])
    np.testing.assert_array_equal(di3d.obstacle_centers, [[0.5, -0.5, 0.5]])
    empty = load_scenario(BASE)
    assert empty.obstacle_centers.shape == (0, 2) and empty.obstacle_radii.shape == (0,)


def test_cwh_scenarios_are_three_dimensional(single_cwh):
    assert (single_cwh.dim, single_cwh.nx) == (3, 6)
    assert single_cwh.dynamics.mean_motion == pytest.approx(0.001131)
    errs = errors_of(with_(dynamics={"model": "cwh"}))  # 2-D states under 3-D dynamics
    assert "expected 6" in errs["agents.0.start"] and "got 4" in errs["agents.0.start"]


def test_wrong_vector_length_names_agent_and_field():
    errs = errors_of(with_(agents=[{"start": [0, 0, 0], "goal": [1, 1, 0, 0]}]))
    assert "agents.0.start" in errs and "expected 4" in errs["agents.0.start"]
    errs = errors_of(with_(agents=[{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0, 0]}]))
    assert "got 5" in errs["agents.0.goal"] and "position then velocity" in errs["agents.0.goal"]


def test_non_finite_numbers_rejected():
    errs = errors_of(with_(agents=[{"start": [0, math.nan, 0, 0], "goal": [1, 1, 0, 0]}]))
    assert any(k.startswith("agents.0.start") for k in errs)
    errs = errors_of(with_(dt=math.inf))
    assert "dt" in errs
    assert "obstacles.0.radius" in errors_of(with_(obstacles=[{"center": [3, 3], "radius": math.inf}]))


@pytest.mark.parametrize("field,value", [("dt", 0), ("dt", -1), ("u_max", 0), ("agent_radius", -0.1), ("clearance", -1)])
def test_non_positive_or_negative_parameters_rejected(field, value):
    assert field in errors_of(with_(**{field: value}))


def test_horizon_must_be_at_least_one_step():
    assert "greater than or equal to 1" in errors_of(with_(horizon=0))["horizon"]


def test_negative_obstacle_radius_names_the_obstacle():
    errs = errors_of(with_(obstacles=[{"center": [3, 3], "radius": 0.1}, {"center": [5, 5], "radius": -0.1}]))
    assert list(errs) == ["obstacles.1.radius"] and "greater than or equal to 0" in errs["obstacles.1.radius"]


def test_non_positive_mean_motion_rejected():
    errs = errors_of(with_(dynamics={"model": "cwh", "mean_motion": 0.0}))
    assert "dynamics.cwh.mean_motion" in errs


def test_no_agents_rejected():
    assert "at least 1" in errors_of(with_(agents=[]))["agents"]


def test_limits_on_agents_and_horizon():
    errs = errors_of(BASE, limits=Limits(max_agents=1))
    assert "limit" in errs["agents"]
    errs = errors_of(with_(horizon=Limits().max_horizon + 1))
    assert "limit" in errs["horizon"]


def test_limit_errors_state_the_count_and_the_limit():
    assert errors_of(BASE, limits=Limits(max_agents=1))["agents"] == "Value error, 2 agents exceed the limit of 1"
    assert errors_of(BASE, limits=Limits(max_horizon=9))["horizon"] == "Value error, horizon 10 exceeds the limit of 9 steps"
    obstacles = [{"center": [3, 3], "radius": 0.1}, {"center": [5, 5], "radius": 0.1}]
    msg = errors_of(with_(obstacles=obstacles), limits=Limits(max_obstacles=1))["obstacles"]
    assert msg == "Value error, 2 obstacles exceed the limit of 1"


def test_limits_at_their_bound_are_accepted():
    s = load_scenario(BASE, limits=Limits(max_agents=2, max_horizon=10, max_obstacles=0))
    assert (s.n_agents, s.horizon) == (2, 10)
    assert Scenario.model_validate(BASE, context={"limits": Limits(max_agents=2)}).n_agents == 2
    with pytest.raises(ValidationError):
        Scenario.model_validate(BASE, context={"limits": Limits(max_agents=1)})


def test_overlapping_starts_and_obstacles_rejected():
    close = [{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0]}, {"start": [0.1, 0, 0, 0], "goal": [0, 1, 0, 0]}]
    errs = errors_of(with_(agents=close))
    assert "agents.1.start" in errs and "agent 0" in errs["agents.1.start"]
    errs = errors_of(with_(obstacles=[{"center": [1.0, 1.05], "radius": 0.1}]))
    assert "agents.0.goal" in errs and "obstacle 0" in errs["agents.0.goal"]
    errs = errors_of(with_(obstacles=[{"center": [1.0], "radius": 0.1}]))
    assert "obstacles.0.center" in errs


def test_overlapping_goals_name_the_distance_and_the_requirement():
    errs = errors_of(with_(agents=at_rest(((0, 0), (1, 1)), ((0.5, 0), (1.1, 1)))))
    msg = errs["agents.1.goal"]
    assert "0.1 from agent 0" in msg and "required 0.15" in msg and "2*agent_radius + clearance" in msg


def test_agents_exactly_at_the_required_distance_are_accepted():
    s = load_scenario(with_(agents=at_rest(((0, 0), (1, 1)), ((0.15, 0), (1, 0.85)))))
    assert np.linalg.norm(s.starts[1, :2] - s.starts[0, :2]) == pytest.approx(s.agent_separation)


def test_unknown_fields_and_models_rejected():
    assert "not permitted" in errors_of(with_(speed=3))["speed"]
    errs = errors_of(with_(dynamics={"model": "warp"}))
    assert any(k.startswith("dynamics") for k in errs)
    assert errors_of(with_(dynamics={"model": "double_integrator", "dim": 4}))["dynamics.double_integrator.dim"] == (
        "Input should be 2 or 3")
    assert "not permitted" in errors_of(with_(agents=[{"start": [0] * 4, "goal": [1, 1, 0, 0], "mass": 3}]))["agents.0.mass"]


def test_describe_errors_gives_one_dotted_field_and_reason_per_error():
    with pytest.raises(ValidationError) as info:
        load_scenario(with_(horizon=0, clearance=-1))
    assert describe_errors(info.value) == ("horizon: Input should be greater than or equal to 1; "
                                           "clearance: Input should be greater than or equal to 0")


def test_scenarios_are_immutable():
    s = load_scenario(BASE)
    with pytest.raises(ValidationError):
        s.dt = 2.0


def test_json_round_trip_gives_the_same_scenario(sampled):
    text = sampled.model_dump_json()
    for again in (load_scenario(text), load_scenario(text.encode()), load_scenario(json.loads(text))):
        assert again.model_dump() == sampled.model_dump()
        np.testing.assert_array_equal(again.starts, sampled.starts)
        np.testing.assert_array_equal(again.goals, sampled.goals)
        np.testing.assert_array_equal(again.obstacle_centers, sampled.obstacle_centers)


def test_load_scenario_reads_a_file_document_and_a_dict(tmp_path, di3d):
    path = tmp_path / "scenario.json"
    path.write_text(di3d.model_dump_json(indent=2))
    for again in (load_scenario(path.read_text()), load_scenario(path.read_bytes()),
                  load_scenario(di3d.model_dump(mode="json"))):
        assert again.model_dump() == di3d.model_dump()


def test_equal_scenarios_compare_equal(di3d):
    assert load_scenario(di3d.model_dump_json()) == di3d
    _ = di3d.starts, di3d.goals  # cached arrays do not take part
    assert di3d == load_scenario(di3d.model_dump_json())
    moved = di3d.model_dump()
    moved["agents"][0]["goal"][0] += 0.01
    assert load_scenario(moved) != di3d


def test_malformed_json_is_a_validation_error():
    with pytest.raises(ValidationError) as info:
        load_scenario('{"agents": [')
    assert info.value.errors()[0]["type"] == "json_invalid"


def test_the_schema_example_is_a_valid_scenario():
    (example,) = Scenario.model_json_schema()["examples"]
    s = load_scenario(example)
    assert (s.n_agents, s.n_obstacles, s.dim) == (1, 1, 2)


def test_defaults_fill_in_a_minimal_document():
    s = load_scenario({"agents": at_rest(((0, 0), (1, 1)))})
    assert s.dynamics.model == "double_integrator" and s.dim == 2
    assert (s.dt, s.horizon, s.u_max, s.n_obstacles) == (1.0, 10, 0.1, 0)
