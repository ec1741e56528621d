"""Scenarios with known answers for the refiner's tests."""

import pytest

from planner import Scenario, load_scenario, sample


@pytest.fixture
def one_agent():
    """Factory: one 2-D double-integrator agent from rest at the origin to `goal` (a state), T = 10, dt = 1,
    u_max = 0.1; further scenario fields (obstacles) as keywords."""

    def make(goal, **kw) -> Scenario:
        return load_scenario({"dynamics": {"model": "double_integrator", "dim": 2}, "dt": 1.0, "horizon": 10,
                              "u_max": 0.1, "agent_radius": 0.1, "clearance": 0.1,
                              "agents": [{"start": [0.0] * 4, "goal": goal}], **kw})

    return make


@pytest.fixture
def pro10_four() -> Scenario:
    """The first four agents of pro-10 seed 1: a long horizon (T = 100), so the coarse stage runs, and cheap."""
    full = sample("pro-10", 1).model_dump()
    return Scenario.model_validate({**full, "agents": full["agents"][:4]})
