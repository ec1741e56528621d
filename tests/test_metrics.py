"""Metrics on plans with known answers."""

import numpy as np
import pytest

from planner.dynamics import discrete, rollout
from planner.metrics import evaluate
from planner.scenario import load_scenario

SCEN = load_scenario(
    {
        "dt": 1.0,
        "horizon": 2,
        "u_max": 1.0,
        "agent_radius": 0.1,
        "clearance": 0.0,
        "agents": [{"start": [0, 0, 0, 0], "goal": [1, 0, 0, 0]}],
    }
)


def bang_bang():
    a, b = discrete(SCEN)
    controls = np.array([[[1.0, 0.0], [-1.0, 0.0]]])  # accelerate, then brake: 0.5 + 0.5 m
    return rollout(a, b, SCEN.starts, controls), controls


def test_bang_bang_plan_is_feasible_with_known_fuel():
    states, controls = bang_bang()
    m = evaluate(SCEN, states, controls)
    assert m.feasible
    assert m.fuel == pytest.approx(2.0) and m.fuel_per_agent == [pytest.approx(2.0)]
    assert m.violations.max() < 1e-12


def test_each_violation_is_measured():
    states, controls = bang_bang()
    controls2 = controls * 1.5
    m = evaluate(SCEN, states, controls2)
    assert m.violations.control == pytest.approx(0.5)
    assert m.violations.dynamics == pytest.approx(0.5)  # velocity residual of the first step
    states2 = states.copy()
    states2[0, -1, 0] += 0.25
    m = evaluate(SCEN, states2, controls)
    assert m.violations.boundary == pytest.approx(0.25) and not m.feasible


def test_collision_shortfall_between_agents():
    scen = load_scenario(
        {
            "horizon": 2,
            "agent_radius": 0.1,
            "clearance": 0.1,
            "agents": [{"start": [0, 0, 0, 0], "goal": [0, 0, 0, 0]}, {"start": [1, 0, 0, 0], "goal": [1, 0, 0, 0]}],
        }
    )
    states = np.zeros((2, 3, 4))
    states[1, :, 0] = [1.0, 0.25, 1.0]
    m = evaluate(scen, states, np.zeros((2, 2, 2)))
    assert m.violations.collision == pytest.approx(0.3 - 0.25)
    assert m.min_agent_distance == pytest.approx(0.25)
