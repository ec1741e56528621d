"""Fuel and constraint violations of any plan, in raw and relative units.

`feasible` means every relative violation is at most FEASIBILITY_TOL: dynamics and boundary errors
relative to the state scale (position scale L, velocity scale V), collision and obstacle shortfalls
relative to the required distance, control excess relative to u_max.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from planner.dynamics import discrete
from planner.proximity import lengths, min_pair_distance
from planner.scenario import Scenario

FEASIBILITY_TOL = 1e-6


def state_scale(scenario: Scenario) -> np.ndarray:
    """(nx,) characteristic magnitudes: L for positions, V for velocities."""
    d = scenario.dim
    pos = np.concatenate([scenario.starts[:, :d], scenario.goals[:, :d]])
    vel = np.concatenate([scenario.starts[:, d:], scenario.goals[:, d:]])
    travel = np.linalg.norm(scenario.goals[:, :d] - scenario.starts[:, :d], axis=1).max()
    length = max(travel, np.abs(pos).max(), scenario.agent_separation, 1e-12)
    speed = max(length / scenario.duration, np.abs(vel).max())
    return np.concatenate([np.full(d, length), np.full(d, speed)])


@dataclass
class Violations:
    """Each >= 0, and 0 when satisfied."""

    dynamics: float
    control: float
    boundary: float
    collision: float
    obstacle: float

    def max(self) -> float:
        return max(self.dynamics, self.control, self.boundary, self.collision, self.obstacle)


@dataclass
class Metrics:
    fuel: float
    fuel_per_agent: list[float]
    violations: Violations
    relative_violations: Violations
    feasible: bool
    min_agent_distance: float | None
    min_obstacle_distance: float | None

    def to_dict(self) -> dict:
        return asdict(self)


def pair_distances(positions: np.ndarray) -> np.ndarray:
    """positions (N, T+1, d) -> (N, N, T+1) center distances; the diagonal is +inf."""
    diff = positions[:, None] - positions[None, :]
    dist = lengths(diff)
    n = positions.shape[0]
    dist[np.arange(n), np.arange(n)] = np.inf
    return dist


def obstacle_distances(scenario: Scenario, positions: np.ndarray) -> np.ndarray:
    """positions (N, T+1, d) -> (N, M, T+1) distances from agents to obstacle centers."""
    diff = positions[:, None] - scenario.obstacle_centers[None, :, None, :]
    return lengths(diff)


def dynamics_residual(scenario: Scenario, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """|x(t+1) - A x(t) - B u(t)| (N, T, nx) of states (N, T+1, nx) and controls (N, T, nu), exact dynamics."""
    a, b = discrete(scenario)
    return np.abs(states[:, 1:] - states[:, :-1] @ a.T - controls @ b.T)


def evaluate(scenario: Scenario, states: np.ndarray, controls: np.ndarray, tol: float = FEASIBILITY_TOL) -> Metrics:
    """Metrics of states (N, T+1, nx) and controls (N, T, nu)."""
    d = scenario.dim
    scale = state_scale(scenario)

    fuel_per_agent = (np.abs(controls).sum(axis=(1, 2)) * scenario.dt).tolist()
    residual = dynamics_residual(scenario, states, controls)
    boundary = np.abs(np.concatenate([states[:, 0] - scenario.starts, states[:, -1] - scenario.goals]))
    excess = np.maximum(np.abs(controls) - scenario.u_max, 0.0)

    pos = states[:, :, :d]
    min_agent = None
    collision = 0.0
    if scenario.n_agents > 1:
        min_agent = min_pair_distance(pos)
        collision = max(scenario.agent_separation - min_agent, 0.0)
    min_obs = None
    obstacle = rel_obstacle = 0.0
    if scenario.n_obstacles:
        dist = obstacle_distances(scenario, pos)
        min_obs = float(dist.min())
        shortfall = np.maximum(scenario.obstacle_separation[None, :, None] - dist, 0.0)
        obstacle = float(shortfall.max())
        rel_obstacle = float((shortfall / np.maximum(scenario.obstacle_separation, 1e-12)[None, :, None]).max())

    raw = Violations(
        dynamics=float(residual.max(initial=0.0)),
        control=float(excess.max(initial=0.0)),
        boundary=float(boundary.max(initial=0.0)),
        collision=collision,
        obstacle=obstacle,
    )
    rel = Violations(
        dynamics=float((residual / scale).max(initial=0.0)),
        control=raw.control / scenario.u_max,
        boundary=float((boundary / scale).max(initial=0.0)),
        collision=collision / max(scenario.agent_separation, 1e-12),
        obstacle=rel_obstacle,
    )
    return Metrics(
        fuel=float(sum(fuel_per_agent)),
        fuel_per_agent=fuel_per_agent,
        violations=raw,
        relative_violations=rel,
        feasible=rel.max() <= tol,
        min_agent_distance=min_agent,
        min_obstacle_distance=min_obs,
    )


def plan_rank(metrics: Metrics) -> tuple[bool, float, float]:
    """The order of plans by their exact metrics, best first: feasible before infeasible; among feasible plans
    the least fuel (their violations are all within tolerance: noise); among infeasible ones the least largest
    relative violation (dynamics, boundary, control, collision, obstacle, each relative as above), then the
    least fuel. The guesses and the refiner's choice of its plan both go by it."""
    if metrics.feasible:
        return (False, 0.0, metrics.fuel)
    return (True, metrics.relative_violations.max(), metrics.fuel)
