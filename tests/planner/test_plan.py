"""Plans round-trip through JSON; malformed plans give a precise error."""

import json

import numpy as np
import pytest
from pydantic import ValidationError

from planner import evaluate, guess
from planner.guesses import min_energy
from planner.plan import Plan


@pytest.fixture
def plan(di3d) -> Plan:
    states, controls = min_energy(di3d)
    return Plan(di3d, states, controls, solver={"status": "converged", "iterations": 3})


def _through_json(data: dict) -> dict:
    return json.loads(json.dumps(data))


def test_a_plan_round_trips_through_json_exactly(plan):
    again = Plan.from_dict(_through_json(plan.to_dict()))
    assert again.scenario.model_dump() == plan.scenario.model_dump()
    np.testing.assert_array_equal(again.states, plan.states)  # JSON floats are repr-exact
    np.testing.assert_array_equal(again.controls, plan.controls)
    assert again.solver == {"status": "converged", "iterations": 3}


def test_a_learned_guess_round_trips_for_every_family(sampled):
    g = guess(sampled)
    again = Plan.from_dict(_through_json(Plan(sampled, g.states, g.controls).to_dict()))
    np.testing.assert_array_equal(again.states, g.states)
    np.testing.assert_array_equal(again.controls, g.controls)
    assert again.solver is None


def test_plan_json_carries_the_metrics_of_its_states_and_controls(plan):
    data = plan.to_dict()
    assert set(data) == {"scenario", "states", "controls", "metrics", "solver"}
    assert data["metrics"] == evaluate(plan.scenario, plan.states, plan.controls).to_dict()
    assert data["metrics"]["feasible"] is evaluate(plan.scenario, plan.states, plan.controls).feasible


def test_extra_fields_are_written_alongside(plan):
    plan.extra["guess"] = {"source": "mlp"}
    assert plan.to_dict()["guess"] == {"source": "mlp"}


def test_save_writes_a_document_from_dict_reads_back(plan, tmp_path):
    path = tmp_path / "plan.json"
    plan.save(path)
    again = Plan.from_dict(json.loads(path.read_text()))
    np.testing.assert_array_equal(again.states, plan.states)


def test_plan_arrays_are_stored_as_floats(di3d):
    states, controls = min_energy(di3d)
    p = Plan(di3d, states.tolist(), controls.astype(np.float32))
    assert p.states.dtype == np.float64 and p.controls.dtype == np.float64


@pytest.mark.parametrize("data,message", [
    ([1, 2], "plan: expected a JSON object with scenario, states and controls"),
    ({"states": [], "controls": []}, "scenario: missing from plan"),
    ({"scenario": {}, "controls": []}, "states: missing from plan"),
    ({"scenario": {}, "states": []}, "controls: missing from plan"),
])
def test_incomplete_plan_documents_name_what_is_missing(data, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        Plan.from_dict(data)


def test_wrong_state_shape_states_the_expected_shape(plan):
    data = _through_json(plan.to_dict())
    data["states"] = [agent[:-1] for agent in data["states"]]
    with pytest.raises(ValueError, match=r"states: expected shape \(2, 13, 6\) \[agent\]\[t=0..T\]\[state\], got \(2, 12, 6\)"):
        Plan.from_dict(data)


def test_wrong_control_shape_states_the_expected_shape(plan):
    data = _through_json(plan.to_dict())
    data["controls"] = [[step[:2] for step in agent] for agent in data["controls"]]
    with pytest.raises(ValueError, match=r"controls: expected shape \(2, 12, 3\) .*got \(2, 12, 2\)"):
        Plan.from_dict(data)


def test_ragged_or_non_numeric_arrays_are_rejected(plan):
    data = _through_json(plan.to_dict())
    data["states"][0][3] = [1.0, 2.0]
    with pytest.raises(ValueError, match="states/controls: not rectangular arrays of numbers"):
        Plan.from_dict(data)
    data = _through_json(plan.to_dict())
    data["controls"][1][0][0] = "fast"
    with pytest.raises(ValueError, match="states/controls: not rectangular arrays of numbers"):
        Plan.from_dict(data)


def test_non_finite_numbers_are_rejected(plan):
    states = plan.states.copy()
    states[0, 4, 1] = np.nan
    with pytest.raises(ValueError, match="states/controls: all numbers must be finite"):
        Plan(plan.scenario, states, plan.controls)


def test_an_invalid_scenario_in_a_plan_names_its_field(plan):
    data = _through_json(plan.to_dict())
    data["scenario"]["dt"] = -1
    with pytest.raises(ValidationError) as info:
        Plan.from_dict(data)
    assert [e["loc"] for e in info.value.errors()] == [("dt",)]
