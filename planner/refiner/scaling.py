"""Non-dimensionalization: one set of settings serves unit-square and tens-of-metres scenarios alike."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.metrics import state_scale
from planner.scenario import Scenario


@dataclass
class Scaling:
    """Positions by L, velocities by V, controls by u_ref = min(u_max, V/dt), the acceleration that changes
    the velocity by V in one step (so a meaningful burn is w of order one)."""

    state: np.ndarray  # (nx,)
    length: float
    u_ref: float
    w_max: float  # u_max / u_ref >= 1

    @classmethod
    def of(cls, scenario: Scenario) -> Scaling:
        s = state_scale(scenario)
        u_ref = min(scenario.u_max, float(s[-1]) / scenario.dt)
        return cls(state=s, length=float(s[0]), u_ref=u_ref, w_max=scenario.u_max / u_ref)
