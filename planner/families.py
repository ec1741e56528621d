"""The paper's four scenario families (section III) as seeded samplers."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from planner.scenario import DEFAULT_LIMITS, DEFAULT_MEAN_MOTION, Limits, Scenario

PRO_HORIZON = 100  # steps of one orbit (III.C, III.D)
PRO_AXES = (25.0, 75.0)  # m: range of the PROs' semi-major axes (III.C, III.D)
PRO_AGENT_RADIUS, PRO_CLEARANCE = 5.0, 5.0  # m (III.C, III.D)
PRO_U_MAX = 0.01  # m/s^2 per axis (III.C, III.D)


def _pairwise_clear(points: np.ndarray, dist: float) -> bool:
    diff = points[:, None] - points[None, :]
    d = np.linalg.norm(diff, axis=-1) + np.eye(len(points)) * 1e9
    return bool(d.min() >= dist)


def di2d_1(rng: np.random.Generator) -> Scenario:
    """III.A: one agent (0,0) -> (1,1) at rest, one obstacle uniform in the unit square, clear of both ends."""
    radius, agent_radius, clearance = 0.1, 0.1, 0.1
    need = agent_radius + radius + clearance
    ends = np.array([[0.0, 0.0], [1.0, 1.0]])
    while True:
        center = rng.uniform(0, 1, 2)
        if np.linalg.norm(ends - center, axis=1).min() >= need:
            break
    return Scenario.model_validate(
        {
            "dynamics": {"model": "double_integrator", "dim": 2},
            "dt": 1.0,
            "horizon": 10,
            "u_max": 0.1,
            "agent_radius": agent_radius,
            "clearance": clearance,
            "agents": [{"start": [0, 0, 0, 0], "goal": [1, 1, 0, 0]}],
            "obstacles": [{"center": center.tolist(), "radius": radius}],
        }
    )


def di2d_10(rng: np.random.Generator) -> Scenario:
    """III.B: 10 agents from uniform starts in the unit square to a circle of radius 0.6, rest to rest."""
    n, agent_radius, clearance = 10, 0.05, 0.05
    while True:
        starts = rng.uniform(0, 1, (n, 2))
        if _pairwise_clear(starts, 2 * agent_radius + clearance):
            break
    angles = 2 * np.pi * np.arange(n) / n
    goals = 0.5 + 0.6 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    agents = [
        {"start": [*starts[k], 0, 0], "goal": [*goals[k], 0, 0]} for k in range(n)
    ]
    return Scenario.model_validate(
        {
            "dynamics": {"model": "double_integrator", "dim": 2},
            "dt": 1.0,
            "horizon": 10,
            "u_max": 0.1,
            "agent_radius": agent_radius,
            "clearance": clearance,
            "agents": agents,
        }
    )


def pro_state(a: float | np.ndarray, phi: float | np.ndarray, n: float) -> np.ndarray:
    """The state (..., 6) on an x-y passive relative orbit of semi-major axis a and phase phi (paper Eq. 10, 11);
    a and phi broadcast against each other."""
    a, phi = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(phi, dtype=float))
    zero = np.zeros_like(a)
    return np.stack(
        [a / 2 * np.sin(phi), a * np.cos(phi), zero, a * n / 2 * np.cos(phi), -a * n * np.sin(phi), zero], axis=-1
    )


def pro_scenario(starts: np.ndarray, goals: np.ndarray, limits: Limits = DEFAULT_LIMITS) -> Scenario:
    """The PRO-to-PRO scenario over one orbit of T = PRO_HORIZON steps between starts and goals (N, 6)."""
    n = DEFAULT_MEAN_MOTION
    return Scenario.model_validate(
        {
            "dynamics": {"model": "cwh", "mean_motion": n},
            "dt": 2 * np.pi / (n * PRO_HORIZON),
            "horizon": PRO_HORIZON,
            "u_max": PRO_U_MAX,
            "agent_radius": PRO_AGENT_RADIUS,
            "clearance": PRO_CLEARANCE,
            "agents": [{"start": s.tolist(), "goal": g.tolist()} for s, g in zip(starts, goals, strict=True)],
        },
        context={"limits": limits},
    )


def _pro(rng: np.random.Generator, n_agents: int) -> Scenario:
    need = 2 * PRO_AGENT_RADIUS + PRO_CLEARANCE

    def draw() -> np.ndarray:
        return np.array(
            [pro_state(rng.uniform(*PRO_AXES), rng.uniform(0, 2 * np.pi), DEFAULT_MEAN_MOTION) for _ in range(n_agents)]
        )

    while True:
        starts = draw()
        if _pairwise_clear(starts[:, :3], need):
            break
    while True:
        goals = draw()
        if _pairwise_clear(goals[:, :3], need):
            break
    return pro_scenario(starts, goals)


def pro_1(rng: np.random.Generator) -> Scenario:
    """III.C: one deputy, PRO to PRO over one orbit (CWH, T=100)."""
    return _pro(rng, 1)


def pro_10(rng: np.random.Generator) -> Scenario:
    """III.D: ten deputies, PRO to PRO, starts and goals pairwise clear."""
    return _pro(rng, 10)


FAMILIES: dict[str, Callable[[np.random.Generator], Scenario]] = {
    "di2d-1": di2d_1,
    "di2d-10": di2d_10,
    "pro-1": pro_1,
    "pro-10": pro_10,
}


def sample(family: str, seed: int) -> Scenario:
    """The scenario of `family` drawn with `seed`; the same pair always gives the same scenario."""
    if family not in FAMILIES:
        raise ValueError(f"family: unknown {family!r}; choose one of {', '.join(FAMILIES)}")
    return FAMILIES[family](np.random.default_rng(seed))
