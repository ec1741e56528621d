"""Scenario families of any size: swarms at fixed densities, placed one agent at a time.

- `swarm-2d`: 2-D double integrator, rest to rest, starts and goals uniform in a square of side sqrt(N/10) and
  pairwise clear (agent_radius 0.05, clearance 0.05: required distance 0.15), u_max 0.1 sqrt(N/10), T = 10,
  dt = 1. At N = 10 it is di2d-10's unit square and u_max; its density stays that, 10 agents per unit area.
- `swarm-3d`: the same in 3-D: a cube of side (N/10)^(1/3), 10 agents per unit volume, u_max 0.1 times the side.
- `pro`: pro-10 (CWH, PRO to PRO over one orbit, T = 100) with semi-major axes in [25, 75] sqrt(N/10) m, so
  the agents per area of the orbital plane stay pro-10's.

Placement is sequential: each start (then each goal) is drawn until it is clear of those already placed,
looked up in a grid of cells as wide as the required distance, so N agents cost O(N) draws and lookups where
drawing all N at once until every pair is clear never ends beyond a few tens of agents. When the region is
full, placement stops with an error instead of drawing forever.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from numbers import Integral

import numpy as np

from planner.families import PRO_AGENT_RADIUS, PRO_AXES, PRO_CLEARANCE, pro_scenario, pro_state
from planner.scenario import DEFAULT_MEAN_MOTION, Limits, Scenario

SWARM_DENSITY = 10  # agents per unit area (2-D) or volume (3-D): di2d-10's ten agents in the unit square
SWARM_U_MAX = 0.1  # u_max per unit of the region's side: di2d-10's u_max in its unit square
SWARM_AGENT_RADIUS, SWARM_CLEARANCE = 0.05, 0.05  # di2d-10's: required distance 0.15
SWARM_HORIZON, SWARM_DT = 10, 1.0  # di2d-10's
PRO_AGENTS = 10  # the paper's pro-10, whose density `pro` keeps
MAX_MISSES = 10_000  # draws in a row that may fail for one agent before the region counts as full: at the
#                      families' densities a draw fails far less than half the time
DRAW_BATCH = 64  # candidates drawn per call to the generator (one call per candidate is slower), used in order

Draw = Callable[[int], np.ndarray]  # count -> (count, nx) candidate states, positions first


def place_apart(draw: Draw, n: int, dim: int, distance: float, what: str = "agents") -> np.ndarray:
    """(n, nx) states from `draw`, each drawn until its position (its first `dim` components) is at least
    `distance` > 0 from those of every state placed before it. ValueError naming `what` when MAX_MISSES draws
    in a row fail: the region cannot hold n such points."""
    rows: list[np.ndarray] = []
    points: list[list[float]] = []
    cells: dict[tuple[int, ...], list[int]] = {}  # grid cell of side `distance` -> the points placed in it
    near = [np.array(offset) for offset in itertools.product((-1, 0, 1), repeat=dim)]  # a clash lies in these

    def clear(point: list[float], cell: np.ndarray) -> bool:
        return all(math.dist(point, points[k]) >= distance for offset in near for k in cells.get(tuple(cell + offset), ()))

    misses = 0
    while len(rows) < n:
        batch = draw(DRAW_BATCH)
        for row, cell in zip(batch, np.floor(batch[:, :dim] / distance).astype(np.int64), strict=True):
            point = row[:dim].tolist()
            if not clear(point, cell):
                misses += 1
                if misses >= MAX_MISSES:
                    raise ValueError(f"{what}: placed {len(rows)} of {n}, then {MAX_MISSES} draws in a row came "
                                     f"within {distance:g} of one already placed: the region cannot hold {n}")
                continue
            misses = 0
            cells.setdefault(tuple(cell.tolist()), []).append(len(points))
            points.append(point)
            rows.append(row)
            if len(rows) == n:
                break
    return np.array(rows)


def _at_rest(rng: np.random.Generator, side: float, dim: int) -> Draw:
    def draw(count: int) -> np.ndarray:
        return np.concatenate([rng.uniform(0, side, (count, dim)), np.zeros((count, dim))], axis=1)

    return draw


def _swarm(rng: np.random.Generator, n_agents: int, dim: int) -> Scenario:
    side = (n_agents / SWARM_DENSITY) ** (1 / dim)
    need = 2 * SWARM_AGENT_RADIUS + SWARM_CLEARANCE
    draw = _at_rest(rng, side, dim)
    starts = place_apart(draw, n_agents, dim, need, "starts")
    goals = place_apart(draw, n_agents, dim, need, "goals")
    return Scenario.model_validate(
        {
            "dynamics": {"model": "double_integrator", "dim": dim},
            "dt": SWARM_DT,
            "horizon": SWARM_HORIZON,
            "u_max": SWARM_U_MAX * side,
            "agent_radius": SWARM_AGENT_RADIUS,
            "clearance": SWARM_CLEARANCE,
            "agents": [{"start": s.tolist(), "goal": g.tolist()} for s, g in zip(starts, goals, strict=True)],
        },
        context={"limits": Limits.unlimited()},
    )


def swarm_2d(rng: np.random.Generator, n_agents: int) -> Scenario:
    """N agents, rest to rest, between random pairwise-clear starts and goals in a square of side sqrt(N/10)."""
    return _swarm(rng, n_agents, 2)


def swarm_3d(rng: np.random.Generator, n_agents: int) -> Scenario:
    """The 3-D swarm-2d: a cube of side (N/10)^(1/3), u_max 0.1 times the side."""
    return _swarm(rng, n_agents, 3)


def pro_swarm(rng: np.random.Generator, n_agents: int) -> Scenario:
    """N deputies, PRO to PRO over one orbit, semi-major axes in [25, 75] sqrt(N/10) m, pairwise clear."""
    low, high = np.multiply(PRO_AXES, math.sqrt(n_agents / PRO_AGENTS))

    def draw(count: int) -> np.ndarray:
        return pro_state(rng.uniform(low, high, count), rng.uniform(0, 2 * np.pi, count), DEFAULT_MEAN_MOTION)

    need = 2 * PRO_AGENT_RADIUS + PRO_CLEARANCE
    starts = place_apart(draw, n_agents, 3, need, "starts")
    goals = place_apart(draw, n_agents, 3, need, "goals")
    return pro_scenario(starts, goals, Limits.unlimited())


SWARM_FAMILIES: dict[str, Callable[[np.random.Generator, int], Scenario]] = {
    "swarm-2d": swarm_2d,
    "swarm-3d": swarm_3d,
    "pro": pro_swarm,
}


def sample_swarm(family: str, n_agents: int, seed: int) -> Scenario:
    """The scenario of `n_agents` agents of `family` (one of SWARM_FAMILIES) drawn with `seed`; the same triple
    always gives the same scenario. Any size: the scenario is built without the default `Limits` (pass its
    JSON to `load_scenario` with limits that admit it)."""
    if family not in SWARM_FAMILIES:
        raise ValueError(f"family: unknown {family!r}; choose one of {', '.join(SWARM_FAMILIES)}")
    if isinstance(n_agents, bool) or not isinstance(n_agents, Integral) or n_agents < 1:
        raise ValueError(f"n_agents: expected a whole number of at least 1, got {n_agents!r}")
    return SWARM_FAMILIES[family](np.random.default_rng(seed), int(n_agents))
