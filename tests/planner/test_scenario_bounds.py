"""The scenario's physical and numerical bounds and its strict types: input that would overflow or break the
refiner is refused at validation, naming the field; everything inside the bounds refines without an error."""

from __future__ import annotations

import json
import math

import pytest
from pydantic import ValidationError

from planner import RefinerSettings, Scenario, SolverStatus, load_scenario, refine
from planner.scenario import MAX_MAGNITUDE, MAX_MEAN_MOTION, MAX_PHASE_PER_STEP, MIN_POSITIVE, STATE_SIZES
from tests.cases import in_length_unit, small

CORNER_ITERATIONS = 5  # enough to show the refiner runs; the answer's quality is not the point


def _errors(data: dict, as_json: bool = False) -> dict[str, str]:
    """Field path (dotted) -> reason of every validation error of `data`."""
    with pytest.raises(ValidationError) as info:
        load_scenario(json.dumps(data) if as_json else data)
    return {".".join(str(p) for p in e["loc"]): e["msg"] for e in info.value.errors()}


def _cwh(mean_motion: float, dt: float) -> dict:
    return {**small(), "dynamics": {"model": "cwh", "mean_motion": mean_motion}, "dt": dt,
            "agents": [{"start": [0.0] * 6, "goal": [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]}], "obstacles": []}


@pytest.mark.parametrize("changes,field", [
    ({"dt": 1e308}, "dt"),
    ({"dt": 5e-324}, "dt"),
    ({"u_max": 1e308}, "u_max"),
    ({"u_max": 5e-324}, "u_max"),
    ({"agent_radius": 1e308}, "agent_radius"),
    ({"clearance": 1e308}, "clearance"),
    ({"agents": [{"start": [1e308, 0, 0, 0], "goal": [1, 1, 0, 0]}]}, "agents.0.start.0"),
    ({"agents": [{"start": [0, 0, 0, 0], "goal": [1, 1, -1e308, 0]}]}, "agents.0.goal.2"),
    ({"obstacles": [{"center": [0.5, 1e308], "radius": 0.1}]}, "obstacles.0.center.1"),
    ({"obstacles": [{"center": [0.5, 0.5], "radius": 1e308}]}, "obstacles.0.radius"),
], ids=["dt-huge", "dt-subnormal", "u_max-huge", "u_max-subnormal", "agent_radius", "clearance", "start", "goal",
        "center", "radius"])
def test_numbers_beyond_the_bounds_are_refused_naming_the_field(changes, field):
    assert field in _errors({**small(), **changes}, as_json=True)


def test_a_mean_motion_that_would_overflow_is_refused():
    errs = _errors(_cwh(2e154, 1.0), as_json=True)
    assert "less than or equal to 1" in errs["dynamics.cwh.mean_motion"]
    load_scenario(_cwh(MAX_MEAN_MOTION, 1.0))  # the bound itself is a scenario


def test_more_than_one_orbit_per_step_is_refused_at_dt():
    n = 1e-3
    errs = _errors(_cwh(n, 1.01 * MAX_PHASE_PER_STEP / n))
    assert "more than one orbit" in errs["dt"]
    assert load_scenario(_cwh(n, 0.99 * MAX_PHASE_PER_STEP / n)).dt * n < MAX_PHASE_PER_STEP


def test_strict_types_refuse_strings_and_booleans_for_numbers():
    errs = _errors({**small(), "dt": True, "horizon": "10"}, as_json=True)
    assert set(errs) == {"dt", "horizon"}
    assert "dynamics.double_integrator.dim" in _errors(
        {**small(), "dynamics": {"model": "double_integrator", "dim": "2"}}, as_json=True)
    assert "u_max" in _errors({**small(), "u_max": "0.1"})  # a Python dict too


def test_json_integers_are_numbers():
    s = load_scenario(json.dumps({**small(), "dt": 2, "u_max": 1, "agent_radius": 0, "clearance": 0}))
    assert (s.dt, s.u_max, s.agent_radius) == (2.0, 1.0, 0.0) and isinstance(s.dt, float)


def test_the_schema_declares_the_bounds():
    schema = Scenario.model_json_schema()
    props, defs = schema["properties"], schema["$defs"]
    assert (props["dt"]["minimum"], props["dt"]["maximum"]) == (MIN_POSITIVE, MAX_MAGNITUDE)
    assert props["agent_radius"]["maximum"] == MAX_MAGNITUDE
    start = defs["Agent"]["properties"]["start"]
    assert (start["minItems"], start["maxItems"]) == STATE_SIZES
    assert start["items"]["maximum"] == MAX_MAGNITUDE and start["items"]["minimum"] == -MAX_MAGNITUDE
    assert defs["CWH"]["properties"]["mean_motion"]["maximum"] == MAX_MEAN_MOTION


EDGE = (MIN_POSITIVE, MAX_MAGNITUDE)
LENGTH_EDGE = (1e-8, 1e8)  # the lengths of di2d-1 (of order one) in these units stay inside MAX_MAGNITUDE
CORNERS = [(length, dt, u) for length in LENGTH_EDGE for dt in EDGE for u in EDGE]


@pytest.mark.parametrize("length,dt,u_max", CORNERS)
def test_every_corner_of_the_bounds_refines_without_a_numerical_error(length, dt, u_max):
    """The refiner scales each scenario to order one, so the extremes the bounds allow are planning problems
    (perhaps infeasible ones), never a solver failure."""
    scenario = load_scenario({**in_length_unit(small(), length), "dt": dt, "u_max": u_max})
    result = refine(scenario, settings=RefinerSettings(max_iterations=CORNER_ITERATIONS))
    assert result.status != SolverStatus.ERROR, result.message
    assert all(math.isfinite(v) for v in (result.metrics.fuel, result.metrics.violations.max()))


def test_the_fastest_orbit_at_one_orbit_per_step_refines_without_a_numerical_error():
    scenario = load_scenario({**_cwh(MAX_MEAN_MOTION, MAX_PHASE_PER_STEP / MAX_MEAN_MOTION), "u_max": 1.0})
    result = refine(scenario, settings=RefinerSettings(max_iterations=CORNER_ITERATIONS))
    assert result.status != SolverStatus.ERROR, result.message
