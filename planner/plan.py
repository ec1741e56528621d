"""A plan: states and controls for every agent of a scenario, with JSON round-tripping."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from planner.scenario import DEFAULT_LIMITS, Limits, Scenario, load_scenario


@dataclass
class Plan:
    """states: (N, T+1, nx); controls: (N, T, nu). `solver` holds the producer's report, if any."""

    scenario: Scenario
    states: np.ndarray
    controls: np.ndarray
    solver: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        s = self.scenario
        self.states = np.asarray(self.states, dtype=float)
        self.controls = np.asarray(self.controls, dtype=float)
        want_x = (s.n_agents, s.horizon + 1, s.nx)
        want_u = (s.n_agents, s.horizon, s.nu)
        if self.states.shape != want_x:
            raise ValueError(f"states: expected shape {want_x} [agent][t=0..T][state], got {self.states.shape}")
        if self.controls.shape != want_u:
            raise ValueError(f"controls: expected shape {want_u} [agent][t=0..T-1][axis], got {self.controls.shape}")
        if not (np.isfinite(self.states).all() and np.isfinite(self.controls).all()):
            raise ValueError("states/controls: all numbers must be finite")

    def to_dict(self) -> dict[str, Any]:
        from planner.metrics import evaluate

        return {
            "scenario": self.scenario.model_dump(mode="json"),
            "states": self.states.tolist(),
            "controls": self.controls.tolist(),
            "metrics": evaluate(self.scenario, self.states, self.controls).to_dict(),
            "solver": self.solver,
            **self.extra,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], limits: Limits = DEFAULT_LIMITS) -> Plan:
        """The plan of a document as `to_dict` writes it; its scenario validated within `limits`."""
        if not isinstance(data, dict):
            raise ValueError("plan: expected a JSON object with scenario, states and controls")
        for key in ("scenario", "states", "controls"):
            if key not in data:
                raise ValueError(f"{key}: missing from plan")
        scenario = load_scenario(data["scenario"], limits)
        try:
            states = np.asarray(data["states"], dtype=float)
            controls = np.asarray(data["controls"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"states/controls: not rectangular arrays of numbers ({exc})") from exc
        return cls(scenario, states, controls, solver=data.get("solver"))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()))
