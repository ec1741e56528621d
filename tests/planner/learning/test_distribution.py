"""The general models' training distribution: seeded draws, valid and within the documented ranges, the paper's
families inside each class's domain, and the documentation's table of the ranges made from the module.

    python -m tests.planner.learning.test_distribution   # rewrite that table in docs/learned-guesses.md
"""

from __future__ import annotations

import functools
import math
import re
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from planner.families import PRO_AGENT_RADIUS, PRO_AXES, PRO_CLEARANCE, PRO_U_MAX, pro_state, sample
from planner.learning import distribution as dist
from planner.learning.distribution import CLASSES, sample_class
from planner.learning.setdomain import class_domain, class_violation
from planner.scenario import Limits, Scenario
from tests.cases import scenario_dict

SEEDS = range(120)
DOCS = Path(__file__).resolve().parents[3] / "docs" / "learned-guesses.md"
TABLE = re.compile(r"(<!-- distribution-table -->\n)(.*?)(<!-- /distribution-table -->)", re.S)
REL = 1e-9  # the scenario's numbers went through a scale, a shift and JSON


def _draws(name: str) -> list[Scenario]:
    return [sample_class(name, s) for s in SEEDS]


def _min_distance(points: np.ndarray) -> float:
    if len(points) < 2:
        return math.inf
    gaps = np.linalg.norm(points[:, None] - points[None], axis=-1)
    return float(gaps[~np.eye(len(points), dtype=bool)].min())


def _within(value: float, low: float, high: float) -> bool:
    return low * (1 - REL) <= value <= high * (1 + REL)


# ---------- determinism ----------


@pytest.mark.parametrize("name", CLASSES)
def test_the_same_class_and_seed_give_the_same_scenario(name):
    for seed in (0, 7, 12345):
        assert sample_class(name, seed).model_dump_json() == sample_class(name, seed).model_dump_json()
    assert len({sample_class(name, s).model_dump_json() for s in range(10)}) == 10  # and seeds differ


def test_an_unknown_class_is_refused_by_name():
    with pytest.raises(ValueError, match=r"class: unknown 'di4d'; choose one of di2d, di3d, cwh"):
        sample_class("di4d", 0)


# ---------- every draw valid ----------


@pytest.mark.parametrize("name", CLASSES)
def test_every_draw_keeps_starts_goals_and_obstacles_apart(name):
    for s in _draws(name):
        again = Scenario.model_validate_json(s.model_dump_json(), context={"limits": Limits.unlimited()})
        assert again == s  # valid, and the JSON holds all of it
        d, sep = s.dim, s.agent_separation
        assert _min_distance(s.starts[:, :d]) >= sep * (1 - REL)
        assert _min_distance(s.goals[:, :d]) >= sep * (1 - REL)
        ends = np.concatenate([s.starts[:, :d], s.goals[:, :d]])
        for centre, need in zip(s.obstacle_centers, s.obstacle_separation, strict=True):
            assert np.linalg.norm(ends - centre, axis=1).min() >= need * (1 - REL)


@pytest.mark.parametrize("name", ["di2d", "di3d"])
def test_double_integrator_draws_lie_within_the_documented_ranges(name):
    dim = 2 if name == "di2d" else 3
    seen_obstacles, seen_rest, seen_moving = set(), False, False
    for s in _draws(name):
        n, t = s.n_agents, s.horizon
        d = s.agent_separation
        assert s.dynamics.model == "double_integrator" and s.dim == dim
        assert dist.DI_AGENTS[dim][0] <= n <= dist.DI_AGENTS[dim][1]
        assert dist.DI_HORIZON[0] <= t <= dist.DI_HORIZON[1]
        assert s.agent_radius == pytest.approx(d * dist.RADIUS_SHARE) and s.clearance == pytest.approx(s.agent_radius)
        assert _within(d, *dist.SCALE) and _within(s.dt, *dist.TIME_UNIT)
        # the region's side, in d, from the density range (and never below DI_MIN_SIDE)
        side_lo = max(dist.DI_MIN_SIDE, (n / dist.DI_DENSITY[1]) ** (1 / dim))
        side_hi = max(dist.DI_MIN_SIDE, (n / dist.DI_DENSITY[0]) ** (1 / dim))
        starts = s.starts[:, :dim] / d
        assert np.ptp(starts, axis=0).max() <= side_hi * (1 + REL)  # uniform in the region
        assert np.abs(starts).max() <= (dist.OFFSET + side_hi) * (1 + REL)  # the region translated by <= OFFSET d
        goals = s.goals[:, :dim] / d
        assert np.ptp(goals, axis=0).max() <= 1.2 * side_hi * (1 + REL)  # in the region, or on the 0.6 side ring
        # u_max = f side / (T dt)^2 with f in DI_REACH
        f_side = s.u_max * s.dt**2 * t**2 / d
        assert _within(f_side, dist.DI_REACH[0] * side_lo, dist.DI_REACH[1] * side_hi)
        speeds = np.abs(np.concatenate([s.starts[:, dim:], s.goals[:, dim:]])) * s.dt / d
        assert speeds.max() <= dist.DI_SPEED * side_hi / t * (1 + REL)
        seen_rest |= speeds.max() == 0
        seen_moving |= speeds.max() > 0
        assert s.n_obstacles <= dist.MAX_OBSTACLES
        seen_obstacles.add(s.n_obstacles)
        for r in s.obstacle_radii / d:
            assert _within(r, *dist.OBSTACLE_RADIUS)
    assert seen_obstacles == set(range(dist.MAX_OBSTACLES + 1)) and seen_rest and seen_moving


def test_cwh_draws_are_pro_to_pro_transfers_over_one_orbit_within_the_documented_ranges():
    seen = set()
    for s in _draws("cwh"):
        n_mean = s.dynamics.mean_motion
        n = s.n_agents
        assert s.dynamics.model == "cwh" and s.n_obstacles == 0
        assert dist.CWH_AGENTS[0] <= n <= dist.CWH_AGENTS[1] and dist.CWH_HORIZON[0] <= s.horizon <= dist.CWH_HORIZON[1]
        assert n_mean * s.dt * s.horizon == pytest.approx(2 * math.pi)
        assert s.agent_radius == PRO_AGENT_RADIUS and s.clearance == PRO_CLEARANCE
        assert _within(s.u_max / PRO_U_MAX, *dist.CWH_THRUST)
        ends = np.concatenate([s.starts, s.goals])
        # a PRO state is x = a/2 sin(phi), y = a cos(phi): recover (a, phi), then the whole state must match
        axes = np.hypot(2 * ends[:, 0], ends[:, 1])
        phases = np.arctan2(2 * ends[:, 0], ends[:, 1])
        np.testing.assert_allclose(ends, pro_state(axes, phases, n_mean), atol=1e-9 * axes.max())
        size = math.sqrt(max(n, dist.CWH_DENSE_FROM) / 10)  # fewer deputies keep pro-10's (and pro-1's) orbits
        low = PRO_AXES[0] * dist.CWH_SPREAD[0] * size
        high = PRO_AXES[1] * dist.CWH_SPREAD[1] * size
        assert _within(axes.min(), low, high) and _within(axes.max(), low, high)
        assert axes.max() / axes.min() <= PRO_AXES[1] / PRO_AXES[0] * (1 + REL)  # one draw's axes: [a, 3a]
        seen.add(n)
    assert min(seen) == 1 and max(seen) >= 10


# ---------- the paper's families inside the domains ----------


@functools.lru_cache
def _domain(name: str) -> dict:
    """The domain a card of class `name` records (the default draws of `class_domain`)."""
    return class_domain(name)


@pytest.mark.parametrize(("family", "name"), [("di2d-1", "di2d"), ("di2d-10", "di2d"), ("pro-1", "cwh"),
                                               ("pro-10", "cwh")])
def test_the_paper_families_lie_inside_their_class_domain(splits, family, name):
    """The committed test splits (tests/data), on which the report measures the general models too."""
    limits = {"context": {"limits": Limits.unlimited()}}
    scenarios = [Scenario.model_validate_json(str(text), **limits) for text in splits[family]["scenario_json"]]
    assert len(scenarios) >= 30
    outside = {i: why for i, s in enumerate(scenarios) if (why := class_violation(_domain(name), s))}
    assert outside == {}


def test_a_scenario_of_another_dynamics_or_size_is_outside_the_domain():
    domain = _domain("di2d")
    assert class_violation(domain, sample("pro-10", 0)).startswith("dynamics cwh in 3-D")
    assert class_violation(domain, sample_class("di3d", 0)).startswith("dynamics double_integrator in 3-D")
    crowd = scenario_dict(agents=[{"start": [float(i), 0, 0, 0], "goal": [float(i), 1, 0, 0]} for i in range(60)])
    crowd = Scenario.model_validate(crowd, context={"limits": Limits.unlimited()})
    assert class_violation(domain, crowd) == f"n_agents 60 outside [1, {domain['n_agents'][1]}]"


# ---------- the documented table ----------


def _g(x: float) -> str:
    return f"{x:g}"


def _range(pair: tuple) -> str:
    return f"{_g(pair[0])}..{_g(pair[1])}"


def _pct(p: float) -> str:
    return f"{_g(100 * p)} %"


def distribution_table() -> str:
    """The ranges of `planner.learning.distribution`, as the markdown table of docs/learned-guesses.md."""
    share = Fraction(dist.RADIUS_SHARE).limit_denominator(12)
    d_cwh = 2 * PRO_AGENT_RADIUS + PRO_CLEARANCE
    rows = [
        ("agents N", _range(dist.DI_AGENTS[2]), _range(dist.DI_AGENTS[3]), _range(dist.CWH_AGENTS),
         "log-uniform"),
        ("horizon T (steps)", _range(dist.DI_HORIZON), _range(dist.DI_HORIZON), _range(dist.CWH_HORIZON),
         "uniform"),
        ("density (agents per d^dim)", _range(dist.DI_DENSITY), _range(dist.DI_DENSITY), "-",
         f"log-uniform; the region's side is (N / density)^(1/dim) d, at least {_g(dist.DI_MIN_SIDE)} d"),
        ("goals on a ring (sphere)", _pct(dist.P_RING), _pct(dist.P_RING), "-",
         "radius 0.6 side about the region's centre, agents in random order; else uniform in the region"),
        ("at rest", _pct(dist.P_REST), _pct(dist.P_REST), "-",
         f"else start and goal velocities uniform per axis within {_g(dist.DI_SPEED)} side / (T dt)"),
        ("reach f, u_max = f side / (T dt)^2", _range(dist.DI_REACH), _range(dist.DI_REACH), "-", "log-uniform"),
        ("obstacles", f"none ({_pct(dist.P_NO_OBSTACLES)}) or 1..{dist.MAX_OBSTACLES}",
         f"none ({_pct(dist.P_NO_OBSTACLES)}) or 1..{dist.MAX_OBSTACLES}", "none",
         "centres uniform in the region, clear of every start and goal"),
        ("obstacle radius (d)", _range(dist.OBSTACLE_RADIUS), _range(dist.OBSTACLE_RADIUS), "-", "uniform"),
        ("separation d = 2 agent_radius + clearance", _range(dist.SCALE), _range(dist.SCALE), f"{_g(d_cwh)} m",
         f"log-uniform (double integrator); agent_radius = clearance = {share} d in every class"),
        ("time unit dt", _range(dist.TIME_UNIT), _range(dist.TIME_UNIT), "2 pi / (n T): one orbit",
         "log-uniform (double integrator)"),
        ("translation (d per axis)", f"+-{_g(dist.OFFSET)}", f"+-{_g(dist.OFFSET)}", "-", "uniform"),
        ("PRO semi-major axes", "-", "-",
         f"[a, {_g(PRO_AXES[1] / PRO_AXES[0])} a], a = s {_g(PRO_AXES[0])} m sqrt(max(N, {dist.CWH_DENSE_FROM}) / 10), "
         f"s in {_range(dist.CWH_SPREAD)}", "s log-uniform; axes and phases uniform"),
        ("u_max (CWH)", "-", "-", f"{_g(PRO_U_MAX)} m/s^2 times {_range(dist.CWH_THRUST)}", "log-uniform"),
    ]
    lines = ["| quantity | `di2d` | `di3d` | `cwh` | how drawn |", "|---|---|---|---|---|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def test_the_documented_table_of_ranges_is_the_modules():
    found = TABLE.search(DOCS.read_text())
    assert found, "docs/learned-guesses.md: no <!-- distribution-table --> markers"
    assert found.group(2) == distribution_table(), "run python -m tests.planner.learning.test_distribution"


if __name__ == "__main__":
    text = DOCS.read_text()
    if not TABLE.search(text):
        sys.exit(f"{DOCS}: no <!-- distribution-table --> markers")
    DOCS.write_text(TABLE.sub(lambda m: m.group(1) + distribution_table() + m.group(3), text))
