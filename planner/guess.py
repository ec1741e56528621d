"""Initial iterates for the refiner: the straight-line (cold) start."""

from __future__ import annotations

import numpy as np

from planner.dynamics import discrete
from planner.scenario import Scenario


def interpolation(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Straight-line start: states (N, T+1, nx) interpolated linearly from start to goal,
    controls (N, T, nu) the least-squares fit of the dynamics to those states."""
    t = np.linspace(0.0, 1.0, scenario.horizon + 1)[None, :, None]
    states = scenario.starts[:, None, :] * (1 - t) + scenario.goals[:, None, :] * t
    return states, controls_from_states(scenario, states)


def controls_from_states(scenario: Scenario, states: np.ndarray) -> np.ndarray:
    """Least-squares controls (N, T, nu) for states (N, T+1, nx): argmin |x(t+1) - A x(t) - B u|."""
    a, b = discrete(scenario)
    rhs = states[:, 1:] - states[:, :-1] @ a.T  # (N, T, nx)
    sol, *_ = np.linalg.lstsq(b, rhs.reshape(-1, scenario.nx).T, rcond=None)
    return sol.T.reshape(scenario.n_agents, scenario.horizon, scenario.nu)
