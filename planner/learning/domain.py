"""A model's domain: the ranges of its training distribution, and the check that a scenario lies inside them.

A network maps raw positions and velocities to a plan; outside the ranges it was trained on (another place,
another scale, another u_max or required distance) its output is an extrapolation with no guarantee. Each
card therefore records `domain`, derived from the family's sampler in `planner.families` (the sampler that
made the training data): the range of every scalar (u_max, agent radius + clearance, agent separation,
obstacle radius, dt, mean motion, horizon, agent and obstacle counts) and the per-axis bounding box of the
start positions and velocities, goal positions and velocities and obstacle centres, over DOMAIN_SEEDS
draws. Boxes are widened by DOMAIN_MARGIN of their extent: the draws approach the edges of the sampler's
support without reaching them.

`family_domain(family)` derives a domain; `planner.learning.card` records it in new cards (`model_card`) and
the shipped ones (`annotate_domains`); `domain_violation(domain, scenario)` says, in one line, where a scenario
leaves it (None when it does not).
"""

from __future__ import annotations

import numpy as np

from planner.families import FAMILIES, sample
from planner.scenario import CWH, Scenario

DOMAIN_SEEDS = 1000  # draws per family: enough for the boxes' edges to sit within a fraction of the margin
DOMAIN_MARGIN = 0.02  # boxes widened by this fraction of their largest extent on every side
SCALAR_RTOL = 1e-9  # relative tolerance on the scalar ranges: a value written back from JSON still matches
GRID = ("n_agents", "n_obstacles", "horizon", "dt")  # checked first: the signature's ranges
SCALARS = ("u_max", "agent_radius_plus_clearance", "agent_separation", "obstacle_radius")
BOXES = ("start_position", "start_velocity", "goal_position", "goal_velocity", "obstacle_center")
BOX_TEXT = {"start_position": "starts", "start_velocity": "start velocities", "goal_position": "goals",
            "goal_velocity": "goal velocities", "obstacle_center": "obstacle centres"}
SCALAR_TEXT = {"u_max": "u_max", "agent_radius_plus_clearance": "agent_radius + clearance",
               "agent_separation": "agent separation (2 agent_radius + clearance)",
               "obstacle_radius": "obstacle radius"}


def scenario_quantities(s: Scenario) -> dict:
    """The quantities a domain bounds: scalars as (K,) arrays (empty where the scenario has none), boxes as
    (K, dim) points (K = 0 where it has none)."""
    d = s.dim
    return {
        "u_max": np.array([s.u_max]),
        "agent_radius_plus_clearance": np.array([s.agent_radius + s.clearance]),
        "agent_separation": np.array([s.agent_separation]),
        "obstacle_radius": s.obstacle_radii,
        "start_position": s.starts[:, :d], "start_velocity": s.starts[:, d:],
        "goal_position": s.goals[:, :d], "goal_velocity": s.goals[:, d:],
        "obstacle_center": s.obstacle_centers.reshape(-1, d),
    }


def _box(points: np.ndarray, floor: float) -> dict | None:
    """The bounding box of points (K, dim) widened by DOMAIN_MARGIN of max(its largest extent, floor)."""
    if not len(points):
        return None
    low, high = points.min(axis=0), points.max(axis=0)
    pad = DOMAIN_MARGIN * max(float((high - low).max()), floor)
    return {"low": (low - pad).tolist(), "high": (high + pad).tolist()}


def domain_of(scenarios: list[Scenario], source: str) -> dict:
    """The domain spanned by scenarios (all of one signature's dynamics). Every box is widened by at least the
    margin of the scenarios' extent (largest spread of the start and goal positions; for velocities that
    extent over the duration): a fixed start point or a rest-to-rest family's zero velocities still admit
    departures that are negligible at the family's scale."""
    first = scenarios[0]
    q = [scenario_quantities(s) for s in scenarios]
    stack = {k: np.concatenate([x[k] for x in q]) for k in q[0]}
    extent = float(np.ptp(np.concatenate([stack["start_position"], stack["goal_position"]]), axis=0).max())
    speed = extent / min(s.duration for s in scenarios)
    ints = {k: [int(min(getattr(s, k) for s in scenarios)), int(max(getattr(s, k) for s in scenarios))]
            for k in ("n_agents", "n_obstacles", "horizon")}
    return {
        "source": source,
        "margin": DOMAIN_MARGIN,
        "dynamics": first.dynamics.model,
        "dim": first.dim,
        **ints,
        "dt": [float(min(s.dt for s in scenarios)), float(max(s.dt for s in scenarios))],
        "mean_motion": ([float(first.dynamics.mean_motion)] * 2 if isinstance(first.dynamics, CWH) else None),
        **{k: [float(stack[k].min()), float(stack[k].max())] if len(stack[k]) else None for k in SCALARS},
        **{k: _box(stack[k], speed if k.endswith("velocity") else extent) for k in BOXES},
    }


def family_domain(family: str, seeds: int = DOMAIN_SEEDS) -> dict:
    """The domain of a family's sampler (`planner.families`), over seeds 0..seeds-1."""
    if family not in FAMILIES:
        raise ValueError(f"family: unknown {family!r}; choose one of {', '.join(FAMILIES)}")
    source = f"planner.families.sample({family!r}, seed) for seeds 0..{seeds - 1} (planner.learning.domain)"
    return domain_of([sample(family, k) for k in range(seeds)], source)


def _fmt(v: float) -> str:
    return f"{v:.3g}"


def _range(lo: float, hi: float) -> str:
    return f"[{_fmt(lo)}, {_fmt(hi)}]"


def _outside(value: float, bounds: list[float]) -> bool:
    lo, hi = bounds
    tol = SCALAR_RTOL * max(abs(lo), abs(hi))
    return not lo - tol <= value <= hi + tol


def _scalar_violation(domain: dict, name: str, values: np.ndarray) -> str | None:
    bounds = domain.get(name)
    if bounds is None or not len(values):
        return None
    lo, hi = float(values.min()), float(values.max())
    if _outside(lo, bounds) or _outside(hi, bounds):
        got = _fmt(lo) if lo == hi else _range(lo, hi)
        return f"{SCALAR_TEXT[name]} {got} outside {_range(*bounds)}"
    return None


def _box_violation(domain: dict, name: str, points: np.ndarray) -> str | None:
    box = domain.get(name)
    if box is None or not len(points):
        return None
    axes = "xyz" if name.endswith(("position", "center")) else ("vx", "vy", "vz")
    low, high = points.min(axis=0), points.max(axis=0)
    for k, (lo, hi) in enumerate(zip(box["low"], box["high"], strict=True)):
        if low[k] < lo or high[k] > hi:
            return (f"{BOX_TEXT[name]} outside the model's domain: {axes[k]} in {_range(low[k], high[k])} "
                    f"beyond {_range(lo, hi)}")
    return None


def domain_violation(domain: dict | None, scenario: Scenario) -> str | None:
    """Where scenario leaves domain, in one line (the first quantity out of range), or None when it lies
    inside. A card without a domain (trained before domains were recorded) bounds nothing beyond its
    signature."""
    if not domain:
        return None
    for name in GRID:
        if (bounds := domain.get(name)) is not None and _outside(float(getattr(scenario, name)), bounds):
            return f"{name} {_fmt(getattr(scenario, name))} outside {_range(*bounds)}"
    q = scenario_quantities(scenario)
    for name in SCALARS:
        if why := _scalar_violation(domain, name, q[name]):
            return why
    for name in BOXES:
        if why := _box_violation(domain, name, q[name]):
            return why
    return None
