"""Families of any size: seeded, at their documented densities, pairwise clear, within the default limits at a
thousand agents, and distributed as the simple one-point-at-a-time rejection sampler they replace."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.stats import ks_2samp

from planner import SWARM_FAMILIES, Limits, load_scenario, sample_swarm
from planner.families import pro_state
from planner.swarms import MAX_MISSES, place_apart

SIZES = (1, 7, 60)


def _closest_pair(points: np.ndarray) -> float:
    return float(cKDTree(points).query(points, k=2)[0][:, 1].min())


def test_the_scalable_families_are_offered():
    assert set(SWARM_FAMILIES) == {"swarm-2d", "swarm-3d", "pro"}


@pytest.mark.parametrize("family", list(SWARM_FAMILIES))
def test_a_family_size_and_seed_always_give_the_same_scenario(family):
    assert sample_swarm(family, 30, 4) == sample_swarm(family, 30, 4)
    assert sample_swarm(family, 30, 4) != sample_swarm(family, 30, 5)
    assert sample_swarm(family, 31, 4).n_agents == 31


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("dim", [2, 3])
def test_double_integrator_swarms_fill_a_region_of_ten_agents_per_unit_rest_to_rest(dim, n):
    s = sample_swarm(f"swarm-{dim}d", n, 2)
    side = (n / 10) ** (1 / dim)
    assert (s.dim, s.n_agents, s.n_obstacles, s.horizon, s.dt) == (dim, n, 0, 10, 1.0)
    assert (s.agent_radius, s.clearance) == (0.05, 0.05) and s.u_max == pytest.approx(0.1 * side)
    for states in (s.starts, s.goals):
        assert ((states[:, :dim] >= 0) & (states[:, :dim] <= side)).all()
        assert not states[:, dim:].any()
        if n > 1:
            assert _closest_pair(states[:, :dim]) >= 0.15


@pytest.mark.parametrize("n", SIZES)
def test_pro_swarms_fly_pro_to_pro_over_one_orbit_on_axes_scaled_to_keep_pro_10s_density(n):
    s = sample_swarm("pro", n, 3)
    mean_motion = s.dynamics.mean_motion
    assert s.horizon == 100 and s.horizon * s.dt * mean_motion == pytest.approx(2 * math.pi)
    assert (s.agent_radius, s.clearance, s.u_max) == (5.0, 5.0, 0.01)
    scale = math.sqrt(n / 10)
    for states in (s.starts, s.goals):
        x, y, z, vx, vy, vz = states.T
        np.testing.assert_allclose(vy, -2 * mean_motion * x, rtol=1e-12, atol=1e-15)  # no along-track drift
        np.testing.assert_allclose(vx, mean_motion * y / 2, rtol=1e-12, atol=1e-15)  # centred on the chief
        assert not z.any() and not vz.any()
        semi_major = np.hypot(2 * x, y)
        assert ((25 * scale * (1 - 1e-12) <= semi_major) & (semi_major <= 75 * scale * (1 + 1e-12))).all()
        if n > 1:
            assert _closest_pair(states[:, :3]) >= s.agent_separation


@pytest.mark.parametrize("family", list(SWARM_FAMILIES))
def test_a_thousand_agents_are_sampled_and_admitted_by_the_default_limits(family):
    s = sample_swarm(family, 1000, 0)
    assert load_scenario(s.model_dump(mode="json")) == s  # within Limits() and every distance rule
    assert Limits().max_agents >= 1000 and Limits().max_horizon >= 1000


def _rejection_square(n: int, rng: np.random.Generator) -> np.ndarray:
    """The benchmark's sampler, one point at a time against every point placed (quadratic, for reference)."""
    side, out = math.sqrt(n / 10), []
    while len(out) < n:
        p = rng.uniform(0, side, 2)
        if all(np.linalg.norm(p - q) > 0.15 for q in out):
            out.append(p)
    return np.array(out)


def test_swarm_2d_starts_are_distributed_as_the_benchmarks_rejection_sampler():
    # nearest-neighbour distances pooled over seeds: a two-sample Kolmogorov-Smirnov test does not tell them apart
    def nearest(points: np.ndarray) -> np.ndarray:
        return cKDTree(points).query(points, k=2)[0][:, 1]

    ours = np.concatenate([nearest(sample_swarm("swarm-2d", 80, seed).starts[:, :2]) for seed in range(15)])
    rng = np.random.default_rng(123)
    theirs = np.concatenate([nearest(_rejection_square(80, rng)) for _ in range(15)])
    assert ks_2samp(ours, theirs).pvalue > 1e-3
    assert np.median(ours) == pytest.approx(np.median(theirs), rel=0.05)


def test_placement_in_a_region_too_small_stops_with_an_error_instead_of_drawing_forever():
    rng = np.random.default_rng(0)

    def unit_square(count: int) -> np.ndarray:
        return rng.uniform(0, 1, (count, 2))

    with pytest.raises(ValueError, match=rf"starts: placed \d of 10, then {MAX_MISSES} draws in a row came within "
                       r"1 of one already placed: the region cannot hold 10"):
        place_apart(unit_square, 10, 2, 1.0, "starts")


def test_placement_keeps_every_pair_clear_and_the_draws_in_order():
    rng = np.random.default_rng(1)
    points = place_apart(lambda count: rng.uniform(0, 3, (count, 3)), 200, 3, 0.2)
    assert points.shape == (200, 3) and _closest_pair(points) >= 0.2
    # the first point is always the first draw
    assert np.array_equal(points[0], np.random.default_rng(1).uniform(0, 3, (1, 3))[0])


@pytest.mark.parametrize("family,n,match", [
    ("swarm-4d", 10, r"family: unknown 'swarm-4d'; choose one of swarm-2d, swarm-3d, pro"),
    ("swarm-2d", 0, r"n_agents: expected a whole number of at least 1, got 0"),
    ("pro", 2.5, r"n_agents: expected a whole number of at least 1, got 2.5"),
])
def test_bad_families_and_sizes_are_refused_by_name(family, n, match):
    with pytest.raises(ValueError, match=match):
        sample_swarm(family, n, 0)


def test_pro_state_of_arrays_is_the_pro_state_of_each_element():
    a, phi = np.array([25.0, 40.0, 75.0]), np.array([0.0, 1.3, 5.0])
    rows = np.array([pro_state(ak, pk, 0.001131) for ak, pk in zip(a, phi, strict=True)])
    np.testing.assert_array_equal(pro_state(a, phi, 0.001131), rows)
    assert pro_state(50.0, 1.0, 0.001131).shape == (6,)
