"""The domain of a general model: the ranges of its class's training distribution, in the network's own terms.

A general model sees only dimensionless inputs (`planner.learning.setmodel`), so its domain bounds those rather
than raw positions: any place, scale or time unit is inside, and a scenario is outside when its shape is one the
distribution never drew. `class_domain(name)` records, over DOMAIN_SEEDS draws of
`planner.learning.distribution.sample_class` (seeds from DOMAIN_SEED0, apart from the training seeds):

    dynamics, dim     the class's
    n_agents, horizon, n_obstacles     integer ranges
    size              log(R / d): the swarm's extent in required separations
    reach             log(u_max dt^2 T^2 / R): full thrust over the horizon, in R
    speed             the largest |v| T dt / R of a start or goal velocity
    spread            the largest |p - c| / R of a start or goal position
    obstacle          (radius + agent_radius + clearance) / R of the obstacles
    orbits            n T dt / (2 pi) (CWH)

Continuous ranges are widened by DOMAIN_MARGIN of their width. `class_violation(domain, scenario)` says in one
line where a scenario leaves the domain, or None.
"""

from __future__ import annotations

import math

import numpy as np

from planner.learning.distribution import CLASSES, sample_class
from planner.learning.setmodel import Frame, reach
from planner.scenario import CWH, Scenario

DOMAIN_SEEDS = 2000
DOMAIN_SEED0 = 2_000_000_000  # far above any training seed
DOMAIN_MARGIN = 0.02
RTOL = 1e-9
INTEGERS = ("n_agents", "horizon", "n_obstacles")
RANGES = ("size", "reach", "speed", "spread", "obstacle", "orbits")
TEXT = {"size": "log(extent / separation)", "reach": "log(u_max dt^2 T^2 / extent)",
        "speed": "boundary speed (|v| T dt / extent)", "spread": "position spread (|p - centre| / extent)",
        "obstacle": "obstacle size ((radius + agent_radius + clearance) / extent)",
        "orbits": "orbits over the horizon (n T dt / 2 pi)"}


def shape_of(scenario: Scenario) -> dict:
    """The dimensionless quantities a domain bounds, each as a (K,) array (empty where the scenario has none)."""
    frame = Frame.of(scenario)
    d = scenario.dim
    ends = np.concatenate([scenario.starts, scenario.goals])
    speeds = np.linalg.norm(ends[:, d:], axis=1) * scenario.duration / frame.length
    spread = np.linalg.norm(ends[:, :d] - frame.centre, axis=1) / frame.length
    obstacle = (scenario.obstacle_radii + scenario.agent_radius + scenario.clearance) / frame.length
    orbits = (scenario.dynamics.mean_motion * scenario.duration / (2 * math.pi)
              if isinstance(scenario.dynamics, CWH) else None)
    return {"size": np.array([math.log(frame.length / frame.separation)]),
            "reach": np.array([math.log(reach(scenario, frame))]), "speed": speeds, "spread": spread,
            "obstacle": obstacle, "orbits": np.array([orbits]) if orbits is not None else np.zeros(0)}


def class_domain(name: str, seeds: int = DOMAIN_SEEDS) -> dict:
    """The domain of class `name`'s distribution over `seeds` draws."""
    if name not in CLASSES:
        raise ValueError(f"class: unknown {name!r}; choose one of {', '.join(CLASSES)}")
    scenarios = [sample_class(name, DOMAIN_SEED0 + k) for k in range(seeds)]
    shapes = [shape_of(s) for s in scenarios]
    out: dict = {
        "source": f"planner.learning.distribution.sample_class({name!r}, seed) for seeds {DOMAIN_SEED0}.."
                  f"{DOMAIN_SEED0 + seeds - 1} (planner.learning.setdomain)",
        "margin": DOMAIN_MARGIN, "dynamics": scenarios[0].dynamics.model, "dim": scenarios[0].dim,
    }
    for key in INTEGERS:
        values = [getattr(s, key) for s in scenarios]
        out[key] = [int(min(values)), int(max(values))]
    for key in RANGES:
        values = np.concatenate([s[key] for s in shapes])
        if not len(values):
            out[key] = None
            continue
        lo, hi = float(values.min()), float(values.max())
        pad = DOMAIN_MARGIN * max(hi - lo, abs(hi), 1e-12) if key != "orbits" else RTOL * abs(hi)
        out[key] = [lo - pad if key != "speed" else 0.0, hi + pad]
    return out


def _outside(value: float, bounds: list[float]) -> bool:
    lo, hi = bounds
    tol = RTOL * max(abs(lo), abs(hi), 1.0)
    return not lo - tol <= value <= hi + tol


def class_violation(domain: dict, scenario: Scenario) -> str | None:
    """Where scenario leaves domain, in one line, or None when it lies inside."""
    if scenario.dynamics.model != domain["dynamics"] or scenario.dim != domain["dim"]:
        return f"dynamics {scenario.dynamics.model} in {scenario.dim}-D, the model's are {domain['dynamics']} " \
               f"in {domain['dim']}-D"
    for key in INTEGERS:
        value = getattr(scenario, key)
        if not domain[key][0] <= value <= domain[key][1]:
            return f"{key} {value} outside [{domain[key][0]}, {domain[key][1]}]"
    for key, values in shape_of(scenario).items():
        bounds = domain.get(key)
        if bounds is None or not len(values):
            continue
        for v in (float(values.min()), float(values.max())):
            if _outside(v, bounds):
                return f"{TEXT[key]} {v:.3g} outside [{bounds[0]:.3g}, {bounds[1]:.3g}]"
    return None
