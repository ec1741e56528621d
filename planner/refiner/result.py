"""What the refiner returns: its status, the record of each iteration, finished candidate plans, the result."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import StrEnum

import numpy as np

from planner.metrics import Metrics, evaluate
from planner.scenario import Scenario


class SolverStatus(StrEnum):
    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    INFEASIBLE = "infeasible"
    ERROR = "error"


@dataclass
class IterationRecord:
    """One QP solve (or the coarse stage, iteration 0) of a run."""

    iteration: int
    fuel: float
    max_violation: float  # largest slack (non-dimensional), i.e. how far the linearization is from feasible
    step: float  # |z_{k+1} - z_k|_inf, non-dimensional
    osqp_iterations: int
    osqp_status: str


@dataclass
class Candidate:
    """A finished plan and its metrics: states (N, T+1, nx), controls (N, T, nu)."""

    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics

    @classmethod
    def of(cls, scenario: Scenario, states: np.ndarray, controls: np.ndarray) -> Candidate:
        """The plan (states, controls) scored on the scenario."""
        return cls(states, controls, evaluate(scenario, states, controls))

    @property
    def feasible(self) -> bool:
        return self.metrics.feasible


@dataclass
class RefineResult:
    """states: (N, T+1, nx); controls: (N, T, nu); timings in seconds."""

    status: SolverStatus
    states: np.ndarray
    controls: np.ndarray
    metrics: Metrics
    iterations: int
    osqp_iterations: int
    history: list[IterationRecord]
    timings: dict[str, float]
    warm_started: bool
    message: str = ""
    setups: int = 1

    def solver_report(self) -> dict:
        """The JSON-ready solver section of a plan."""
        return {
            "status": self.status.value,
            "iterations": self.iterations,
            "osqp_iterations": self.osqp_iterations,
            "setups": self.setups,
            "solve_ms": self.timings["total_s"] * 1e3,
            "timings_s": self.timings,
            "warm_started": self.warm_started,
            "message": self.message,
            "history": [asdict(h) for h in self.history],
        }
