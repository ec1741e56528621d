"""Scenarios shared by the service tests."""

import numpy as np

from planner.families import sample
from planner.scenario import load_scenario


def small(seed: int = 1) -> dict:
    return sample("di2d-1", seed).model_dump(mode="json")


def heavy() -> dict:
    """32 agents swapping through the centre: many seconds of refinement (17 s on the development machine on
    2026-12-15; the 24 of before took 4.5 s by then, shorter than a 5 s long-poll), whatever the tuning."""
    n = 32
    ang = 2 * np.pi * np.arange(n) / n
    agents = [{"start": [np.cos(a), np.sin(a), 0, 0], "goal": [-np.cos(a), -np.sin(a), 0, 0]} for a in ang]
    return load_scenario({"horizon": 60, "dt": 0.5, "u_max": 0.5, "agent_radius": 0.05, "clearance": 0.05,
                          "agents": agents}).model_dump(mode="json")
