"""Scenarios shared by the service tests."""

import numpy as np

from planner.families import sample
from planner.scenario import load_scenario


def small(seed: int = 1) -> dict:
    return sample("di2d-1", seed).model_dump(mode="json")


def heavy() -> dict:
    """24 agents swapping through the centre: many seconds of refinement, whatever the refiner's tuning."""
    n = 24
    ang = 2 * np.pi * np.arange(n) / n
    agents = [{"start": [np.cos(a), np.sin(a), 0, 0], "goal": [-np.cos(a), -np.sin(a), 0, 0]} for a in ang]
    return load_scenario({"horizon": 60, "dt": 0.5, "u_max": 0.5, "agent_radius": 0.05, "clearance": 0.05,
                          "agents": agents}).model_dump(mode="json")
