"""The training distribution of the general guess models: one seeded sampler per dynamics class.

A general model serves any swarm of its class within a domain, so its training scenarios are drawn from a
distribution over everything a user may vary. Every quantity is drawn dimensionless and then given a random
scale, place and time unit, because the model sees only dimensionless inputs (`planner.learning.setmodel`):

- lengths in units of the required agent separation d = 2 agent_radius + clearance, with agent_radius =
  clearance = d/3 (the paper's ratio in all four families);
- time in units of dt for the double integrator, of 1/n (n the mean motion) for CWH;
- accelerations in units of d/dt^2 (CWH: n^2 d).

Double integrator, 2-D and 3-D (`di2d`, `di3d`):
    agents        1..50 (2-D) or 1..30 (3-D), log-uniform: as many small swarms as large ones per decade
    horizon       8..20 steps, uniform
    density       agents per d^2 (d^3) log-uniform in DI_DENSITY: the region's side is (N / density)^(1/dim),
                  at least DI_MIN_SIDE; swarm-2d and di2d-10 sit at 0.225 in 2-D
    starts        uniform in the region, pairwise at least d apart (sequential placement, `planner.swarms`)
    goals         uniform in the region (probability 1 - P_RING), or on a ring or sphere of radius 0.6 side about
                  its centre in a random order of the agents (P_RING; di2d-10's circle), pairwise clear
    velocities    at rest (probability P_REST), else start and goal velocities uniform per axis within
                  DI_SPEED side / (T dt)
    u_max         f side / (T dt)^2 with f log-uniform in DI_REACH: 4 would just reach the side at rest to rest
                  in a straight line, swarm-2d and the paper's di2d families have 10
    obstacles     none (probability P_NO_OBSTACLES), else 1..3 spheres of radius in OBSTACLE_RADIUS d, centres
                  uniform in the region and at least their required distance from every start and goal
CWH (`cwh`), the paper's PRO-to-PRO transfer over one orbit, generalized:
    deputies      1..20, log-uniform
    horizon       50..100 steps over one orbit (dt = 2 pi / (n T)), uniform
    orbits        PROs (`planner.families.pro_state`) with semi-major axes in [a, 3 a] and random phases, starts
                  and goals pairwise clear; a = s 25 m sqrt(max(N, 10) / 10) with s log-uniform in CWH_SPREAD
                  (pro-1 and pro-10: 1)
    u_max         0.01 m/s^2 times a factor log-uniform in CWH_THRUST (pro-10: 1)
    sizes         agent_radius = clearance = 5 m (d = 15 m), the paper's
    no obstacles

The double integrator's scenarios are then scaled: d log-uniform in SCALE, dt log-uniform in TIME_UNIT, and
the whole swarm translated by up to OFFSET d per axis; the refiner's plans scale with them exactly. The paper's
di2d-1 and di2d-10 scenarios lie inside the 2-D distribution's ranges, pro-1 and pro-10 inside CWH's.
`sample_class(name, seed)` draws one scenario; the same pair always gives the same one.
"""

from __future__ import annotations

import math

import numpy as np

from planner.families import PRO_AGENT_RADIUS, PRO_AXES, PRO_CLEARANCE, PRO_U_MAX, pro_state
from planner.scenario import DEFAULT_MEAN_MOTION, Limits, Scenario
from planner.swarms import place_apart

CLASSES = ("di2d", "di3d", "cwh")
DI_AGENTS = {2: (1, 50), 3: (1, 30)}  # the 3-D class stops lower: its plans cost more to make and to learn
DI_HORIZON = (8, 20)
DI_DENSITY = (0.05, 0.3)  # agents per d^dim; 0.3 is about as dense as placement at d apart still fills fast
DI_MIN_SIDE = 2.0  # d: a single agent still gets a region it can cross
P_RING = 0.25
P_REST = 0.7
DI_SPEED = 0.1
DI_REACH = (7.0, 20.0)
P_NO_OBSTACLES = 0.5
MAX_OBSTACLES = 3
OBSTACLE_RADIUS = (0.2, 1.0)  # d; di2d-1's obstacle has 1/3
RADIUS_SHARE = 1 / 3  # agent_radius = clearance = RADIUS_SHARE d
SCALE = (0.05, 20.0)
TIME_UNIT = (0.2, 5.0)
OFFSET = 50.0
CWH_AGENTS = (1, 20)
CWH_HORIZON = (50, 100)
CWH_SPREAD = (0.8, 1.25)
CWH_THRUST = (0.7, 1.5)
CWH_DENSE_FROM = 10  # fewer deputies keep pro-10's orbit sizes (pro-1's too), more spread out at its density


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _agent_count(rng: np.random.Generator, low: int, high: int) -> int:
    return min(high, int(math.floor(_log_uniform(rng, low, high + 1))))


def _di_boundary(rng: np.random.Generator, n: int, dim: int, side: float, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals (N, 2 dim) in units of d and dt: positions pairwise at least 1 apart."""
    def box(count: int) -> np.ndarray:
        return np.concatenate([rng.uniform(0, side, (count, dim)), np.zeros((count, dim))], axis=1)

    starts = place_apart(box, n, dim, 1.0, "starts")
    if rng.uniform() < P_RING and n > 1:
        directions = rng.normal(size=(n, dim)) if dim == 3 else None
        if dim == 2:
            angles = 2 * np.pi * np.arange(n) / n + rng.uniform(0, 2 * np.pi)
            directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        goals = np.concatenate([side / 2 + 0.6 * side * directions[rng.permutation(n)], np.zeros((n, dim))], axis=1)
        if min(np.linalg.norm(goals[i, :dim] - goals[j, :dim]) for i in range(n) for j in range(i)) < 1.0:
            goals = place_apart(box, n, dim, 1.0, "goals")
    else:
        goals = place_apart(box, n, dim, 1.0, "goals")
    if rng.uniform() >= P_REST:
        speed = DI_SPEED * side / horizon
        starts[:, dim:] = rng.uniform(-speed, speed, (n, dim))
        goals[:, dim:] = rng.uniform(-speed, speed, (n, dim))
    return starts, goals


def _di_obstacles(rng: np.random.Generator, dim: int, side: float, ends: np.ndarray) -> list[dict]:
    if rng.uniform() < P_NO_OBSTACLES:
        return []
    obstacles = []
    for _ in range(int(rng.integers(1, MAX_OBSTACLES + 1))):
        radius = rng.uniform(*OBSTACLE_RADIUS)
        need = radius + 2 * RADIUS_SHARE
        for _attempt in range(1000):
            center = rng.uniform(0, side, dim)
            if np.linalg.norm(ends - center, axis=1).min() >= need:
                obstacles.append({"center": center, "radius": radius})
                break
    return obstacles


def double_integrator(rng: np.random.Generator, dim: int) -> Scenario:
    """One scenario of the `di2d` (dim 2) or `di3d` (dim 3) class."""
    n = _agent_count(rng, *DI_AGENTS[dim])
    horizon = int(rng.integers(DI_HORIZON[0], DI_HORIZON[1] + 1))
    side = max(DI_MIN_SIDE, (n / _log_uniform(rng, *DI_DENSITY)) ** (1 / dim))
    starts, goals = _di_boundary(rng, n, dim, side, horizon)
    u_max = _log_uniform(rng, *DI_REACH) * side / horizon**2
    obstacles = _di_obstacles(rng, dim, side, np.concatenate([starts[:, :dim], goals[:, :dim]]))
    d, dt = _log_uniform(rng, *SCALE), _log_uniform(rng, *TIME_UNIT)
    offset = rng.uniform(-OFFSET, OFFSET, dim)
    scale = np.concatenate([np.full(dim, d), np.full(dim, d / dt)])
    shift = np.concatenate([offset, np.zeros(dim)]) * scale

    def state(x: np.ndarray) -> list[float]:
        return (x * scale + shift).tolist()

    return Scenario.model_validate(
        {
            "dynamics": {"model": "double_integrator", "dim": dim},
            "dt": dt,
            "horizon": horizon,
            "u_max": u_max * d / dt**2,
            "agent_radius": RADIUS_SHARE * d,
            "clearance": RADIUS_SHARE * d,
            "agents": [{"start": state(s), "goal": state(g)} for s, g in zip(starts, goals, strict=True)],
            "obstacles": [{"center": ((o["center"] + offset) * d).tolist(), "radius": o["radius"] * d}
                          for o in obstacles],
        },
        context={"limits": Limits.unlimited()},
    )


def cwh(rng: np.random.Generator) -> Scenario:
    """One scenario of the `cwh` class."""
    n_agents = _agent_count(rng, *CWH_AGENTS)
    horizon = int(rng.integers(CWH_HORIZON[0], CWH_HORIZON[1] + 1))
    low = PRO_AXES[0] * _log_uniform(rng, *CWH_SPREAD) * math.sqrt(max(n_agents, CWH_DENSE_FROM) / 10)
    high = low * PRO_AXES[1] / PRO_AXES[0]
    mean_motion = DEFAULT_MEAN_MOTION

    def draw(count: int) -> np.ndarray:
        return pro_state(rng.uniform(low, high, count), rng.uniform(0, 2 * np.pi, count), mean_motion)

    need = 2 * PRO_AGENT_RADIUS + PRO_CLEARANCE
    starts = place_apart(draw, n_agents, 3, need, "starts")
    goals = place_apart(draw, n_agents, 3, need, "goals")
    return Scenario.model_validate(
        {
            "dynamics": {"model": "cwh", "mean_motion": mean_motion},
            "dt": 2 * np.pi / (mean_motion * horizon),
            "horizon": horizon,
            "u_max": PRO_U_MAX * _log_uniform(rng, *CWH_THRUST),
            "agent_radius": PRO_AGENT_RADIUS,
            "clearance": PRO_CLEARANCE,
            "agents": [{"start": s.tolist(), "goal": g.tolist()} for s, g in zip(starts, goals, strict=True)],
        },
        context={"limits": Limits.unlimited()},
    )


def sample_class(name: str, seed: int) -> Scenario:
    """The training scenario of dynamics class `name` (one of CLASSES) drawn with `seed`."""
    if name not in CLASSES:
        raise ValueError(f"class: unknown {name!r}; choose one of {', '.join(CLASSES)}")
    rng = np.random.default_rng(seed)
    if name == "cwh":
        return cwh(rng)
    return double_integrator(rng, 2 if name == "di2d" else 3)
