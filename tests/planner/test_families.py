"""The paper's families: seeded determinism and each family's documented construction."""

import itertools
import math

import numpy as np
import pytest

from planner import FAMILIES, sample
from planner.dynamics import discrete, rollout
from planner.families import pro_state

SEEDS = range(6)


def _min_pair_distance(points: np.ndarray) -> float:
    return min(np.linalg.norm(p - q) for p, q in itertools.combinations(points, 2))


def test_the_four_paper_families_are_offered():
    assert set(FAMILIES) == {"di2d-1", "di2d-10", "pro-1", "pro-10"}


def test_families_are_seeded_and_valid():
    for family in FAMILIES:
        a, b = sample(family, 7).model_dump(), sample(family, 7).model_dump()
        assert a == b
        assert sample(family, 8).model_dump() != a


def test_distinct_seeds_give_distinct_scenarios(family):
    dumps = [sample(family, s).model_dump_json() for s in SEEDS]
    assert len(set(dumps)) == len(dumps)


def test_unknown_family_names_the_choices():
    with pytest.raises(ValueError, match=r"family: unknown 'di3d-2'; choose one of di2d-1, di2d-10, pro-1, pro-10"):
        sample("di3d-2", 0)


@pytest.mark.parametrize("seed", SEEDS)
def test_di2d_1_goes_corner_to_corner_past_an_obstacle_clear_of_both_ends(seed):
    s = sample("di2d-1", seed)
    assert (s.n_agents, s.n_obstacles, s.horizon, s.dt, s.u_max) == (1, 1, 10, 1.0, 0.1)
    np.testing.assert_array_equal(s.starts[0], [0, 0, 0, 0])
    np.testing.assert_array_equal(s.goals[0], [1, 1, 0, 0])
    center = s.obstacle_centers[0]
    assert ((0 <= center) & (center <= 1)).all()
    need = s.agent_radius + s.obstacle_radii[0] + s.clearance
    assert min(np.linalg.norm(center), np.linalg.norm(center - [1, 1])) >= need


@pytest.mark.parametrize("seed", SEEDS)
def test_di2d_10_moves_clear_starts_onto_a_circle_rest_to_rest(seed):
    s = sample("di2d-10", seed)
    assert (s.n_agents, s.n_obstacles, s.horizon) == (10, 0, 10)
    starts = s.starts[:, :2]
    assert ((0 <= starts) & (starts <= 1)).all()
    assert _min_pair_distance(starts) >= s.agent_separation
    # goals: evenly spaced on the circle of radius 0.6 about the square's centre, agent k at angle 2 pi k / 10
    angles = 2 * np.pi * np.arange(10) / 10
    np.testing.assert_allclose(s.goals[:, :2], 0.5 + 0.6 * np.stack([np.cos(angles), np.sin(angles)], 1), atol=1e-15)
    assert not s.starts[:, 2:].any() and not s.goals[:, 2:].any()


@pytest.mark.parametrize("family", ["pro-1", "pro-10"])
@pytest.mark.parametrize("seed", SEEDS[:3])
def test_pro_boundary_states_are_passive_relative_orbits(family, seed):
    s = sample(family, seed)
    n = s.dynamics.mean_motion
    assert s.horizon * s.dt * n == pytest.approx(2 * math.pi)  # the horizon is one orbit
    for states in (s.starts, s.goals):
        x, y, z, vx, vy, vz = states.T
        np.testing.assert_allclose(vy, -2 * n * x, rtol=1e-12, atol=1e-15)  # no along-track drift
        np.testing.assert_allclose(vx, n * y / 2, rtol=1e-12, atol=1e-15)  # centred on the chief
        assert not z.any() and not vz.any()  # in the orbital plane
        semi_major = np.sqrt(y**2 + 4 * x**2)  # the ellipse x = a/2 sin, y = a cos
        assert ((25 <= semi_major) & (semi_major <= 75)).all()
        if s.n_agents > 1:
            assert _min_pair_distance(states[:, :3]) >= s.agent_separation


@pytest.mark.parametrize("family", ["pro-1", "pro-10"])
def test_pro_boundary_states_return_to_themselves_after_one_unforced_orbit(family):
    s = sample(family, 4)
    a, b = discrete(s)
    for states in (s.starts, s.goals):
        end = rollout(a, b, states, np.zeros((s.n_agents, s.horizon, 3)))[:, -1]
        np.testing.assert_allclose(end, states, rtol=0, atol=1e-9 * np.abs(states).max())


def test_pro_states_satisfy_energy_matching_and_concentric_conditions():
    n = 0.001131
    x = pro_state(40.0, 1.2, n)
    assert x[4] == pytest.approx(-2 * n * x[0])  # Eq. 10
    assert x[3] == pytest.approx(n * x[1] / 2)  # Eq. 11
    s = sample("pro-10", 2)
    assert s.dt * s.horizon * n == pytest.approx(2 * math.pi)


@pytest.mark.parametrize("phi", [0.0, 1.0, math.pi / 2, 4.0])
def test_pro_state_velocity_is_the_rate_of_its_position_along_the_orbit(phi):
    # the phase advances at the mean motion, so v = n d(position)/d(phi), by a central difference
    a, n, h = 50.0, 0.001131, 1e-6
    x = pro_state(a, phi, n)
    dpos = (pro_state(a, phi + h, n)[:3] - pro_state(a, phi - h, n)[:3]) / (2 * h)
    np.testing.assert_allclose(x[3:], n * dpos, rtol=1e-7, atol=1e-12)
    assert np.hypot(2 * x[0], x[1]) == pytest.approx(a)  # on the 2:1 ellipse of semi-major axis a
